"""Helpers both model readers use: file bytes and format sniffing, number lists, slot packing,
expected rewards over successor slots, and the line of a model-validation error.

Axis letters as in docs/axes.md: A actions, S states, K successor slots, O observations,
P parent configurations (rows) of a table.
"""
from __future__ import annotations

import os
import re

import numpy as np

from avr.pomdp.io.errors import ParseError, is_float

# Bytes looked at to tell the formats apart (an XML prolog, comments and a BOM fit easily).
_SNIFF_BYTES = 1 << 16
_CASSANDRA_KEYWORD = re.compile(
    rb"^[ \t]*(discount|values|states|actions|observations|start|T|O|R)[ \t]*:", re.M)


def read_bytes(path) -> bytes:
    """The whole file, or a ParseError (line 0) naming it."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as err:
        raise ParseError(path, 0, f"cannot read: {err.strerror or err}") from None


def sniff_format(path) -> str:
    """".pomdpx" for an XML document, ".pomdp" for Cassandra statements, by content (as SARSOP
    picks its parser), whatever the extension. Raises ParseError for anything else."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(_SNIFF_BYTES)
    except OSError as err:
        raise ParseError(path, 0, f"cannot read: {err.strerror or err}") from None
    body = head[3:] if head.startswith(b"\xef\xbb\xbf") else head
    stripped = body.lstrip()
    if stripped.startswith(b"<"):
        return ".pomdpx"
    # A Cassandra file: comments, then statements. Comment lines are skipped before deciding.
    text = re.sub(rb"#[^\n]*", b"", body)
    if not _CASSANDRA_KEYWORD.search(text) and len(head) == _SNIFF_BYTES:
        body = read_bytes(path)              # a long comment header: look at everything
        text = re.sub(rb"#[^\n]*", b"", body)
    if _CASSANDRA_KEYWORD.search(text):
        return ".pomdp"
    if not text.strip():
        what = "empty file" if not body.strip() else "only comments"
        raise ParseError(path, 1, f"{what}: no statements (expected Cassandra .pomdp statements "
                                  "such as 'discount:', or POMDPX XML)")
    line = text[:len(text) - len(text.lstrip())].count(b"\n") + 1
    raise ParseError(path, line, "unknown model format: neither POMDPX XML (starts with '<') nor "
                                 "Cassandra .pomdp statements ('discount:', 'states:', ...)")


def parse_floats(tokens):
    """float64 array of the tokens, or (None, first bad token) when one is not a number."""
    try:
        return np.array(tokens, dtype=np.float64), None
    except ValueError:
        return None, next(t for t in tokens if not is_float(t))


def pack_rows(row: np.ndarray, col: np.ndarray, val: np.ndarray, n_rows: int):
    """COO entries (rows in any order) -> padded per-row lists. K = largest row count (>= 1).

    Returns (cols [n_rows, K] int64, vals [n_rows, K] float64, counts [n_rows]); padding has
    value 0 and col -1, entries keep their order within a row (stable)."""
    order = np.argsort(row, kind="stable")
    row, col, val = row[order], col[order], val[order]
    counts = np.bincount(row, minlength=n_rows)
    k = max(int(counts.max(initial=1)), 1)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(row.size) - first[row]
    cols = np.full((n_rows, k), -1, np.int64)
    vals = np.zeros((n_rows, k), np.float64)
    cols[row, rank] = col
    vals[row, rank] = val
    return cols, vals, counts


def compact_slots(prob: np.ndarray, *ids: np.ndarray):
    """Drop slots of probability 0 where every row has fewer live slots than K.

    prob [..., K] and ids (each [..., K]) -> the same with K' = max live count (>= 1); live slots
    first (stable), the rest padding with probability 0."""
    live = prob > 0
    k = max(int(live.sum(-1).max(initial=1)), 1)
    if k >= prob.shape[-1]:
        return (prob,) + ids
    keep = np.argsort(~live, axis=-1, kind="stable")[..., :k]
    return (np.take_along_axis(prob, keep, -1),) + tuple(np.take_along_axis(i, keep, -1)
                                                         for i in ids)


def expected_reward(r_slot: np.ndarray, next_prob: np.ndarray, o_next=None) -> np.ndarray:
    """R(a, s) = sum_k p_k sum_o O(o | s'_k, a) R(a, s, s'_k, o), in float64.

    r_slot [A, S, K|1, O|1]: the reward at each successor slot and observation (axes of size 1
    broadcast: a reward that does not depend on s' or o). next_prob [A, S, K]. o_next
    [A, S, K, O] is O(o | s'_k, a) at the slots; needed only when r_slot has an O axis > 1."""
    p = np.asarray(next_prob, np.float64)
    r = np.asarray(r_slot, np.float64)
    if r.shape[-1] > 1:
        if o_next is None:
            raise ValueError("expected_reward: an observation-dependent reward needs o_next")
        per_slot = np.einsum("askO,askO->ask", np.broadcast_to(r, o_next.shape),
                             np.asarray(o_next, np.float64))
    else:
        per_slot = r[..., 0]                                   # [A, S, K|1]
    if per_slot.shape[-1] == 1:
        return per_slot[..., 0] * p.sum(-1)
    return (p * per_slot).sum(-1)


def model_error_line(err, lines: dict, default: int) -> int:
    """The file line that set the entry a ModelError points at.

    `lines` maps an array name ("transition", "observation", "reward", "initial_belief", ...)
    to an int array of lines over that array's leading axes (0 where no line is known) or to
    one int. The error's index (array axes, None axes dropped as in its `axes`) picks the entry;
    missing or unknown gives `default`."""
    table = lines.get(getattr(err, "array", None))
    if table is None:
        return default
    table = np.asarray(table)
    if table.ndim == 0:
        return int(table) or default
    index = getattr(err, "index", None)
    if index is None:
        return default
    idx = tuple(index)[:table.ndim]
    if len(idx) < table.ndim or any(not 0 <= i < n for i, n in zip(idx, table.shape)):
        return default
    return int(table[idx]) or default


_DISCOUNT_LINE = re.compile(rb"^[ \t]*discount[ \t]*:", re.M)
_DISCOUNT_TAG = re.compile(rb"<Discount[\s>]")


def discount_line(path) -> int:
    """Line of the discount statement (`discount:` or `<Discount>`) of a model file; 0 if none."""
    try:
        data = read_bytes(path)
    except ParseError:
        return 0
    text = re.sub(rb"#[^\n]*", b"", data) if not data.lstrip().startswith(b"<") else data
    m = (_DISCOUNT_TAG if data.lstrip().startswith(b"<") else _DISCOUNT_LINE).search(text)
    return text[:m.start()].count(b"\n") + 1 if m else 0


# Largest magnitude a float32 model array holds (rewards are stored as float32).
FLOAT32_MAX = float(np.finfo(np.float32).max)


def check_reward_range(reward: np.ndarray, index_prefix=()) -> None:
    """Raise ModelError(array="reward") at the first expected reward that is not finite or does
    not fit float32 (it would become inf in the model). reward [A, S] (or [A, X, Y])."""
    from avr.pomdp.model import ModelError
    bad = ~(np.abs(reward) <= FLOAT32_MAX)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        full = idx[:1] + tuple(index_prefix) + idx[1:]
        raise ModelError(f"reward: expected reward {float(reward[idx])!r} at action {idx[0]}, "
                         f"state {idx[1:] if len(idx) > 2 else idx[1]} does not fit float32 "
                         f"(|r| <= {FLOAT32_MAX:.4g})", array="reward", index=full,
                         value=float(reward[idx]))
