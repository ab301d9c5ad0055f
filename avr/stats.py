"""Paired statistics for comparing two methods on the same tests (used by both papers).

Pure NumPy/SciPy, host side; inputs are per-test arrays over the same N tests in the same order.

    mcnemar(success_a, success_b)            -> dict: exact McNemar test on paired 0/1 outcomes
    paired_diff(x_a, x_b, ci=0.95, ...)      -> dict: mean of x_a - x_b with t and bootstrap CIs
    compare(a, b, success="success", ...)    -> dict of the above for named per-test fields

Every result is a plain dict of Python floats/ints, so it goes straight into summary.json.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from scipy import stats as _sps


def _paired(a, b, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired test needs equal lengths: {name_a} has {a.size}, {name_b} has {b.size}")
    if a.size == 0:
        raise ValueError(f"paired test on no tests ({name_a}, {name_b} are empty)")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError(f"paired test on non-finite values ({name_a} or {name_b})")
    return a, b


def mcnemar(success_a, success_b) -> dict:
    """Exact (binomial) McNemar test of H0: P(a right, b wrong) = P(a wrong, b right).

    success_a, success_b: [N] booleans (or 0/1) for the same N tests.
    Returns n, the discordant counts a_only (a right, b wrong) and b_only, the success rates,
    their difference rate_a - rate_b, and the two-sided exact p-value
    min(1, 2 * P[Binom(a_only + b_only, 1/2) <= min(a_only, b_only)]) (p = 1 with no discordant pair).
    """
    a, b = _paired(success_a, success_b, "success_a", "success_b")
    if not np.all((a == 0) | (a == 1)) or not np.all((b == 0) | (b == 1)):
        raise ValueError("mcnemar needs 0/1 (boolean) outcomes")
    a_only = int(np.sum((a == 1) & (b == 0)))
    b_only = int(np.sum((a == 0) & (b == 1)))
    discordant = a_only + b_only
    if discordant == 0:
        p = 1.0
    else:
        p = float(min(1.0, 2.0 * _sps.binom.cdf(min(a_only, b_only), discordant, 0.5)))
    return {
        "n": int(a.size),
        "a_only": a_only,
        "b_only": b_only,
        "rate_a": float(a.mean()),
        "rate_b": float(b.mean()),
        "diff": float(a.mean() - b.mean()),
        "p_value": p,
    }


def paired_diff(x_a, x_b, ci: float = 0.95, n_boot: int = 10000, seed: int = 0) -> dict:
    """Mean paired difference d = x_a - x_b with a Student-t CI and a percentile bootstrap CI.

    x_a, x_b: [N] values for the same N tests. Returns n, mean_a, mean_b, mean_diff, sd_diff,
    t_lo/t_hi (t interval, N - 1 dof), boot_lo/boot_hi (percentile interval of n_boot resampled
    means, fixed seed), and the two-sided paired-t p-value (1.0 when every difference is equal
    and zero, 0.0 when every difference is equal and non-zero).
    """
    a, b = _paired(x_a, x_b, "x_a", "x_b")
    if not 0.0 < ci < 1.0:
        raise ValueError(f"ci must be in (0, 1), got {ci}")
    d = a - b
    n = d.size
    mean = float(d.mean())
    sd = float(d.std(ddof=1)) if n > 1 else 0.0
    alpha = 1.0 - ci
    if n > 1 and sd > 0:
        half = float(_sps.t.ppf(1 - alpha / 2, n - 1)) * sd / np.sqrt(n)
        p = float(2 * _sps.t.sf(abs(mean) / (sd / np.sqrt(n)), n - 1))
    else:
        half = 0.0
        p = 1.0 if mean == 0 else 0.0
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n))  # [n_boot, N]
    boots = d[idx].mean(axis=1)
    lo, hi = np.quantile(boots, [alpha / 2, 1 - alpha / 2])
    return {
        "n": int(n),
        "mean_a": float(a.mean()),
        "mean_b": float(b.mean()),
        "mean_diff": mean,
        "sd_diff": sd,
        "t_lo": mean - half,
        "t_hi": mean + half,
        "boot_lo": float(lo),
        "boot_hi": float(hi),
        "p_value": p,
        "ci": ci,
    }


def compare(a: Mapping[str, Sequence], b: Mapping[str, Sequence], success: str = "success",
            continuous: Sequence[str] = (), ci: float = 0.95, seed: int = 0) -> dict:
    """Paired comparison of two methods given per-test fields: {success: mcnemar, name: paired_diff}.

    a, b: mappings from a field name to its [N] per-test values (same tests, same order).
    """
    out = {}
    for name in (success, *continuous):
        for m, label in ((a, "a"), (b, "b")):
            if name not in m:
                raise KeyError(f"compare: field {name!r} missing from method {label} (has {sorted(m)})")
    out[success] = mcnemar(a[success], b[success])
    for name in continuous:
        out[name] = paired_diff(a[name], b[name], ci=ci, seed=seed)
    return out
