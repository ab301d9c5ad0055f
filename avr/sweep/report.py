"""A finished sweep's outputs: results.csv (one row per run), summary.md, plots/<metric>.png
(every metric, or those the experiment's `plots` names).

The summary and plots show, for each metric and each axis, the mean over all other axes and
seeds with its standard error, so every axis gets a marginal curve.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from avr.sweep.store import load_results, read_manifest, write_results


def _num(v: str):
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def marginals(rows: List[dict], axis: str, metric: str):
    """[(axis value, mean, sem, count)] of `metric` over runs grouped by `axis`, in value order."""
    groups: Dict[object, list] = {}
    for r in rows:
        groups.setdefault(_num(r[axis]), []).append(float(r[metric]))
    out = []
    for v in sorted(groups, key=lambda x: (isinstance(x, str), str(x)) if isinstance(x, str) else (False, x)):
        xs = np.asarray(groups[v])
        sem = float(xs.std(ddof=1) / np.sqrt(len(xs))) if len(xs) > 1 else 0.0
        out.append((v, float(xs.mean()), sem, len(xs)))
    return out


def write_report(plan, out, metrics: Sequence[str], plots: Optional[Sequence[str]] = None) -> None:
    """results.csv, summary.md (every metric) and plots/<metric>.png (`plots`, default every
    metric)."""
    out = Path(out)
    rows = load_results(plan, out)
    write_results(out, rows)
    man = read_manifest(out) or {}
    secs = [e.get("seconds", 0.0) for e in man.get("chunks", {}).values()]
    axes = list(plan.axis_names) + ["seed"]
    md = [f"# Sweep {plan.spec.name or plan.experiment}", "",
          f"- spec: `{plan.source}`, experiment `{plan.experiment}`",
          f"- runs: {len(plan.runs)} in {len(plan.groups)} group(s) "
          f"(shape-setting axes: {', '.join(plan.static_axes) or 'none'}), "
          f"{len(plan.chunks)} chunks of at most {plan.spec.chunk_size}",
          f"- chunk time (as recorded, compile included in each group's first): "
          f"{sum(secs):.1f} s total",
          f"- axes: " + "; ".join(f"`{k}` {list(v)}" for k, v in plan.axis_values.items()),
          f"- seeds: {list(plan.spec.seed_list())}", ""]
    for metric in metrics:
        md += [f"## {metric}", ""]
        for axis in axes:
            md += [f"| {axis} | mean {metric} | sem | runs |", "|---|---|---|---|"]
            md += [f"| {v} | {m:.6g} | {s:.3g} | {n} |" for v, m, s, n in marginals(rows, axis, metric)]
            md.append("")
    (out / "summary.md").write_text("\n".join(md) + "\n")
    _plots(rows, axes, metrics if plots is None else plots, out / "plots")
    (out / "plan.json").write_text(json.dumps(dict(
        plan_hash=plan.plan_hash, axes={k: list(v) for k, v in plan.axis_values.items()},
        seeds=list(plan.spec.seed_list()), groups=len(plan.groups)), indent=1))


def _plots(rows, axes, metrics, folder: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    folder.mkdir(exist_ok=True)
    for metric in metrics:
        fig, axs = plt.subplots(1, len(axes), figsize=(3.2 * len(axes), 2.8), squeeze=False)
        for ax, axis in zip(axs[0], axes):
            pts = marginals(rows, axis, metric)
            xs = [p[0] for p in pts]
            numeric = all(isinstance(x, (int, float)) for x in xs)
            pos = xs if numeric else list(range(len(xs)))
            ax.errorbar(pos, [p[1] for p in pts], yerr=[p[2] for p in pts], marker="o", ms=3,
                        capsize=2)
            if not numeric:
                ax.set_xticks(pos, [str(x) for x in xs], rotation=30, fontsize=7)
            ax.set_xlabel(axis, fontsize=8)
            ax.set_ylabel(metric, fontsize=8)
            ax.tick_params(labelsize=7)
        fig.suptitle(f"{metric}: mean +- sem over the other axes", fontsize=9)
        fig.tight_layout()
        fig.savefig(folder / f"{metric}.png", dpi=100)
        plt.close(fig)
