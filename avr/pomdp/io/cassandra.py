"""Cassandra's `.pomdp` text format (pomdp.org "pomdp-file-spec"): reader and canonical writer.

Supported: `discount:`, `values: reward|cost` (cost is negated), `states:`/`actions:`/`observations:`
as a count or a name list (names or 0-based numbers may be used later), every `start` form
(probability vector, one state, `uniform`, `start include:`, `start exclude:`; uniform when absent),
and T/O/R statements in single-entry, row and matrix forms with `*` wildcards and the `identity` /
`uniform` keywords. Later statements override earlier ones entry by entry, `#` starts a comment.
Statements must begin a line (every file in the wild does).

The reader never builds a dense [A, S, S] tensor: transitions are collected as COO triples in
statement order (a wildcard block too large to expand becomes a "clear" of the block plus its
non-zeros), resolved last-writer-wins, and packed into padded successor lists. Observations are
dense [A, S, O] like the model. Rewards R(a, s, s', o) are evaluated only at each (a, s)'s
successor slots, so R(s, a) = sum_{s', o} T(s'|s,a) O(o|s',a) R(s,a,s',o) costs O(A S K O).
"""
from __future__ import annotations

import os
import re

import numpy as np

from avr.pomdp.io.errors import ParseError, float_formatter, format_float
from avr.pomdp.model import ROW_SUM_TOL, ModelError, POMDP, make_pomdp, to_flat

_STATEMENT = re.compile(
    r"^[ \t]*(discount|values|states|actions|observations|start[ \t]+include|start[ \t]+exclude"
    r"|start|T|O|R)[ \t]*:", re.MULTILINE)
_COMMENT = re.compile(r"#[^\n]*")
_NAME = re.compile(r"^[A-Za-z][^\s:#*]*$")

# A wildcard/row/matrix block with more entries than this is stored as a clear of the block plus
# its non-zero entries (so `T: * : * : * 0.0` on 12,545 states costs nothing).
_EXPAND_LIMIT = 1 << 16
# Transition non-zeros allowed in all (each costs ~32 bytes while parsing).
_MAX_NONZEROS = 40_000_000
# Largest dense observation tensor [A, S, O] and reward evaluation grid [A, S, K, O] we build.
_MAX_DENSE = 200_000_000
# Probabilities above 1 by more than this are rejected at the statement (rows are checked later).
_PROB_TOL = ROW_SUM_TOL


class _Cassandra:
    """One parse of one file. Statement i has line self.lines[i]."""

    def __init__(self, path: str, data: bytes):
        self.path = path
        text = data.decode("latin-1")
        # Blank out comments keeping every offset, so positions still map to lines.
        if "#" in text:
            text = _COMMENT.sub(lambda m: " " * len(m.group(0)), text)
        self.text = text
        self.newlines = np.flatnonzero(np.frombuffer(data, np.uint8) == 10)
        self.last_line = int(self.newlines.size + (0 if data.endswith(b"\n") else 1))
        self.discount = None
        self.values = "reward"
        self.names = {}      # kind -> tuple of names (or () when given by count)
        self.sizes = {}      # kind -> count
        self.maps = {}       # kind -> {token: index}
        self.start = None
        self.start_stmt = None

    # ------------------------------------------------------------------ errors and lookups
    def line_at(self, pos: int) -> int:
        return int(np.searchsorted(self.newlines, pos, side="left")) + 1

    def error(self, i: int, message: str, offset: int = 0) -> ParseError:
        line = self.lines[i] if i >= 0 else self.last_line
        if offset > 0 and i >= 0:
            line = self.line_at(self.body_start[i] + offset)
        return ParseError(self.path, line, message)

    def lookup(self, tok: str, kind: str, i: int):
        """'*' -> None (all); a name or a 0-based number -> index; anything else an error."""
        if tok == "*":
            return None
        idx = self.maps[kind].get(tok)
        if idx is None:
            if tok.lstrip("-").isdigit():
                raise self.error(i, f"{kind} number {tok} out of range [0, {self.sizes[kind]})")
            raise self.error(i, f"unknown {kind} {tok!r}")
        return idx

    def one_token(self, part: str, kind: str, i: int):
        toks = part.split()
        if len(toks) != 1:
            raise self.error(i, f"expected one {kind} between ':' separators, got {part.strip()!r}")
        return self.lookup(toks[0], kind, i)

    def numbers(self, toks, count: int, i: int, what: str, prob: bool) -> np.ndarray:
        try:
            arr = np.array(toks, dtype=np.float64)
        except ValueError:
            bad = next(t for t in toks if not _is_float(t))
            off = self.text.find(bad, self.body_start[i], self.body_end[i]) - self.body_start[i]
            raise self.error(i, f"{what}: {bad!r} is not a number", off) from None
        if arr.size != count:
            raise self.error(i, f"{what}: expected {count} numbers, got {arr.size}")
        if not np.isfinite(arr).all():
            raise self.error(i, f"{what}: non-finite value")
        if prob:
            bad = (arr < 0) | (arr > 1.0 + _PROB_TOL)
            if bad.any():
                raise self.error(i, f"{what}: probability {arr[bad][0]!r} outside [0, 1]")
        return arr

    def prob(self, tok: str, i: int, what: str) -> float:
        try:
            p = float(tok)
        except ValueError:
            raise self.error(i, f"{what}: {tok!r} is not a number") from None
        if not (0.0 <= p <= 1.0 + _PROB_TOL):
            raise self.error(i, f"{what}: probability {tok} outside [0, 1]")
        return p

    # ------------------------------------------------------------------ the parse
    def parse(self) -> POMDP:
        text = self.text
        matches = list(_STATEMENT.finditer(text))
        head = text[:matches[0].start()] if matches else text
        if head.strip():
            off = len(head) - len(head.lstrip())
            raise ParseError(self.path, self.line_at(off),
                             f"unexpected text {head.split()[0]!r} before the first statement")
        if not matches:
            raise ParseError(self.path, 1, "no statements (expected 'discount:', 'states:', ...)")
        kws = [m.group(1) for m in matches]
        starts = np.array([m.start(1) for m in matches], dtype=np.int64)
        self.lines = (np.searchsorted(self.newlines, starts, side="left") + 1).tolist()
        self.body_start = [m.end() for m in matches]
        self.body_end = [m.start() for m in matches[1:]] + [len(text)]
        n = len(matches)

        i = 0
        # Preamble: everything up to the first T/O/R.
        while i < n and kws[i] not in ("T", "O", "R"):
            self.preamble(i, kws[i], text[self.body_start[i]:self.body_end[i]])
            i += 1
        for kind, key in (("state", "states"), ("action", "actions"), ("observation",
                                                                        "observations")):
            if kind not in self.sizes:
                line = self.lines[i] if i < n else self.last_line
                raise ParseError(self.path, line, f"missing '{key}:' before the first T/O/R")
        if self.discount is None:
            line = self.lines[i] if i < n else self.last_line
            raise ParseError(self.path, line, "missing 'discount:' before the first T/O/R")

        A, S, O = self.sizes["action"], self.sizes["state"], self.sizes["observation"]
        if A * S * O > _MAX_DENSE:
            raise self.error(i if i < n else -1, f"observation tensor A*S*O = {A * S * O} too large")
        self.obs = np.zeros((A, S, O))
        self.obs_stmt = np.full((A, S), -1, dtype=np.int64)
        self.pend_o = ([], [], [], [], [])
        self.t_single = ([], [], [], [], [])
        self.t_chunks = []
        self.t_clears = []
        self.r_rules = []
        amap, smap, omap = self.maps["action"], self.maps["state"], self.maps["observation"]
        ta, ts, tt, tv, ti = self.t_single
        oa, os_, oo, ov, oi = self.pend_o
        tol1 = 1.0 + _PROB_TOL
        bs, be = self.body_start, self.body_end
        for i in range(i, n):
            kw = kws[i]
            body = text[bs[i]:be[i]]
            parts = body.split(":")
            # Fast paths: single entries naming every index (the bulk of big files).
            if kw == "T":
                if len(parts) == 3:
                    a = amap.get(parts[0].strip())
                    s = smap.get(parts[1].strip())
                    toks = parts[2].split()
                    if a is not None and s is not None and len(toks) == 2:
                        t = smap.get(toks[0])
                        if t is not None:
                            try:
                                p = float(toks[1])
                            except ValueError:
                                p = -1.0
                            if 0.0 <= p <= tol1:
                                ta.append(a); ts.append(s); tt.append(t); tv.append(p); ti.append(i)
                                continue
                self.statement_t(i, parts)
            elif kw == "O":
                if len(parts) == 3:
                    a = amap.get(parts[0].strip())
                    s = smap.get(parts[1].strip())
                    toks = parts[2].split()
                    if a is not None and s is not None and len(toks) == 2:
                        o = omap.get(toks[0])
                        if o is not None:
                            try:
                                p = float(toks[1])
                            except ValueError:
                                p = -1.0
                            if 0.0 <= p <= tol1:
                                oa.append(a); os_.append(s); oo.append(o); ov.append(p); oi.append(i)
                                continue
                self.flush_o()
                self.statement_o(i, parts)
            elif kw == "R":
                self.statement_r(i, parts)
            else:
                raise self.error(i, f"'{kw}:' must come before the T/O/R statements")
        self.flush_o()
        return self.build()

    # ------------------------------------------------------------------ preamble
    def preamble(self, i: int, kw: str, body: str):
        toks = body.split()
        if kw == "discount":
            if len(toks) != 1:
                raise self.error(i, f"discount: expected one number, got {body.strip()!r}")
            try:
                self.discount = float(toks[0])
            except ValueError:
                raise self.error(i, f"discount: {toks[0]!r} is not a number") from None
            if not (0.0 < self.discount <= 1.0):
                raise self.error(i, f"discount: {toks[0]} not in (0, 1]")
        elif kw == "values":
            if len(toks) != 1 or toks[0] not in ("reward", "cost"):
                raise self.error(i, f"values: expected 'reward' or 'cost', got {body.strip()!r}")
            self.values = toks[0]
        elif kw in ("states", "actions", "observations"):
            kind = kw[:-1]
            if kind in self.sizes:
                raise self.error(i, f"'{kw}:' given twice")
            if not toks:
                raise self.error(i, f"{kw}: expected a count or a list of names")
            if len(toks) == 1 and toks[0].isdigit():
                count, names = int(toks[0]), ()
                if count < 1:
                    raise self.error(i, f"{kw}: count must be at least 1")
            else:
                for t in toks:
                    if not _NAME.match(t):
                        raise self.error(i, f"{kw}: bad name {t!r} (names start with a letter)")
                if len(set(toks)) != len(toks):
                    dup = next(t for t in toks if toks.count(t) > 1)
                    raise self.error(i, f"{kw}: name {dup!r} listed twice")
                count, names = len(toks), tuple(toks)
            self.sizes[kind] = count
            self.names[kind] = names
            mapping = {str(k): k for k in range(count)}
            mapping.update({nm: k for k, nm in enumerate(names)})
            self.maps[kind] = mapping
        else:  # start forms
            if "state" not in self.sizes:
                raise self.error(i, f"'{kw}:' before 'states:'")
            if self.start is not None:
                raise self.error(i, "start belief given twice")
            S = self.sizes["state"]
            smap = self.maps["state"]
            if kw == "start":
                if len(toks) == 1 and toks[0] == "uniform":
                    b = np.full(S, 1.0 / S)
                elif len(toks) == 1 and toks[0] in smap and not (S == 1 and "." in toks[0]):
                    b = np.zeros(S)
                    b[smap[toks[0]]] = 1.0
                elif len(toks) == S:
                    b = self.numbers(toks, S, i, "start", prob=True)
                    if abs(b.sum() - 1.0) > ROW_SUM_TOL:
                        raise self.error(i, f"start: probabilities sum to {b.sum():.6g}, not 1")
                elif len(toks) == 1:
                    raise self.error(i, f"start: unknown state {toks[0]!r}")
                else:
                    raise self.error(i, f"start: expected {S} probabilities, got {len(toks)}")
            else:
                if not toks:
                    raise self.error(i, f"{kw.split()[0]} {kw.split()[-1]}: expected state names")
                chosen = np.zeros(S, dtype=bool)
                for t in toks:
                    if t not in smap:
                        raise self.error(i, f"start: unknown state {t!r}")
                    chosen[smap[t]] = True
                if kw.endswith("exclude"):
                    chosen = ~chosen
                if not chosen.any():
                    raise self.error(i, "start exclude: excludes every state")
                b = chosen / chosen.sum()
            self.start = b
            self.start_stmt = i

    # ------------------------------------------------------------------ transitions
    def statement_t(self, i: int, parts):
        S = self.sizes["state"]
        if len(parts) == 3:
            a = self.one_token(parts[0], "action", i)
            s = self.one_token(parts[1], "state", i)
            toks = parts[2].split()
            if len(toks) != 2:
                raise self.error(i, "T: a : s : s' takes one end state and one probability, "
                                    f"got {parts[2].strip()!r}")
            t = self.lookup(toks[0], "state", i)
            p = self.prob(toks[1], i, "T")
            self.t_block(i, a, s, t, "scalar", p)
        elif len(parts) == 2:
            a = self.one_token(parts[0], "action", i)
            toks = parts[1].split()
            if not toks:
                raise self.error(i, "T: a : s needs a start state")
            s = self.lookup(toks[0], "state", i)
            rest = toks[1:]
            if rest == ["uniform"]:
                self.t_block(i, a, s, None, "row", np.full(S, 1.0 / S))
            else:
                row = self.numbers(rest, S, i, "T row", prob=True)
                self.t_block(i, a, s, None, "row", row)
        elif len(parts) == 1:
            toks = parts[0].split()
            if not toks:
                raise self.error(i, "T: needs an action")
            a = self.lookup(toks[0], "action", i)
            rest = toks[1:]
            if rest == ["identity"]:
                self.t_block(i, a, None, None, "identity", None)
            elif rest == ["uniform"]:
                self.t_block(i, a, None, None, "scalar", 1.0 / S)
            else:
                if S * S > _MAX_NONZEROS:
                    raise self.error(i, f"T matrix of {S}x{S} too large")
                mat = self.numbers(rest, S * S, i, "T matrix", prob=True).reshape(S, S)
                self.t_block(i, a, None, None, "matrix", mat)
        else:
            raise self.error(i, f"T: too many ':' separators ({len(parts) - 1})")

    def t_block(self, i, a, s, t, form, vals):
        """Record T entries of statement i over the block a x s x t (None = all)."""
        A, S = self.sizes["action"], self.sizes["state"]
        ai = np.arange(A) if a is None else np.array([a])
        si = np.arange(S) if s is None else np.array([s])
        ti = np.arange(S) if t is None else np.array([t])
        size = ai.size * si.size * ti.size
        big = size > _EXPAND_LIMIT
        if big:
            self.t_clears.append((i, a, s, t))
        if form == "scalar":
            if vals == 0.0 and big:
                return
            if size > _MAX_NONZEROS:
                raise self.error(i, f"T block of {size} non-zeros is too large for a sparse model")
            ga, gs, gt = (g.ravel() for g in np.meshgrid(ai, si, ti, indexing="ij"))
            gv = np.full(ga.size, vals)
        elif form == "identity":
            ga = np.repeat(ai, S)
            gs = np.tile(np.arange(S), ai.size)
            gt = gs
            gv = np.ones(ga.size)
            if not big:  # small: also write the zeros so earlier off-diagonal entries go
                ga, gs, gt = (g.ravel() for g in np.meshgrid(ai, si, ti, indexing="ij"))
                gv = (gs == gt).astype(np.float64)
        elif form == "row":       # vals over t, for every (a, s)
            cols = np.arange(S) if not big else np.flatnonzero(vals)
            if ai.size * si.size * cols.size > _MAX_NONZEROS:
                raise self.error(i, "T block too large for a sparse model")
            ga, gs, gc = (g.ravel() for g in np.meshgrid(ai, si, cols, indexing="ij"))
            gt, gv = gc, vals[gc]
        else:                     # matrix over (s, t), for every a
            rs, cs = np.nonzero(vals) if big else np.nonzero(np.ones_like(vals))
            ga = np.repeat(ai, rs.size)
            gs = np.tile(rs, ai.size)
            gt = np.tile(cs, ai.size)
            gv = np.tile(vals[rs, cs], ai.size)
        self.t_chunks.append((ga, gs, gt, gv, np.full(ga.size, i)))

    def transitions(self):
        """Resolve T entries: last statement wins per (a, s, s'). Returns COO (row, t, p) sorted
        by row = a * S + s, and the last statement touching each row."""
        A, S = self.sizes["action"], self.sizes["state"]
        ta, ts, tt, tv, ti = self.t_single
        cols = [np.array(ta, np.int64), np.array(ts, np.int64), np.array(tt, np.int64),
                np.array(tv, np.float64), np.array(ti, np.int64)]
        if self.t_chunks:
            cols = [np.concatenate([cols[k]] + [np.asarray(ch[k]) for ch in self.t_chunks])
                    for k in range(5)]
        a, s, t, v, order = cols
        for ci, ca, cs, ct in self.t_clears:
            drop = order < ci
            if ca is not None:
                drop &= a == ca
            if cs is not None:
                drop &= s == cs
            if ct is not None:
                drop &= t == ct
            if drop.any():
                keep = ~drop
                a, s, t, v, order = a[keep], s[keep], t[keep], v[keep], order[keep]
        row = a * S + s
        key = row * S + t
        idx = np.lexsort((order, key))
        key_sorted = key[idx]
        last = np.ones(idx.size, dtype=bool)
        last[:-1] = key_sorted[1:] != key_sorted[:-1]
        sel = idx[last]
        row, t, v, order = row[sel], t[sel], v[sel], order[sel]
        row_stmt = np.full(A * S, -1, dtype=np.int64)
        np.maximum.at(row_stmt, row, order)
        nz = v > 0
        return row[nz], t[nz], v[nz], row_stmt

    # ------------------------------------------------------------------ observations
    def flush_o(self):
        oa, os_, oo, ov, oi = self.pend_o
        if not oa:
            return
        S, O = self.sizes["state"], self.sizes["observation"]
        a = np.array(oa, np.int64)
        s = np.array(os_, np.int64)
        key = (a * S + s) * O + np.array(oo, np.int64)
        # Keep the last occurrence of each key (later statements override).
        _, first_rev = np.unique(key[::-1], return_index=True)
        pick = key.size - 1 - first_rev
        self.obs.reshape(-1)[key[pick]] = np.array(ov)[pick]
        stmt = np.array(oi, np.int64)
        np.maximum.at(self.obs_stmt.reshape(-1), (a * S + s)[pick], stmt[pick])
        for lst in self.pend_o:
            lst.clear()

    def statement_o(self, i: int, parts):
        S, O = self.sizes["state"], self.sizes["observation"]
        if len(parts) == 3:
            a = self.one_token(parts[0], "action", i)
            s = self.one_token(parts[1], "state", i)
            toks = parts[2].split()
            if len(toks) != 2:
                raise self.error(i, "O: a : s' : o takes one observation and one probability, "
                                    f"got {parts[2].strip()!r}")
            o = self.lookup(toks[0], "observation", i)
            vals = self.prob(toks[1], i, "O")
        elif len(parts) == 2:
            a = self.one_token(parts[0], "action", i)
            toks = parts[1].split()
            if not toks:
                raise self.error(i, "O: a : s' needs an end state")
            s, o = self.lookup(toks[0], "state", i), None
            vals = (np.full(O, 1.0 / O) if toks[1:] == ["uniform"]
                    else self.numbers(toks[1:], O, i, "O row", prob=True))
        elif len(parts) == 1:
            toks = parts[0].split()
            if not toks:
                raise self.error(i, "O: needs an action")
            a, s, o = self.lookup(toks[0], "action", i), None, None
            rest = toks[1:]
            if rest == ["uniform"]:
                vals = 1.0 / O
            elif rest == ["identity"]:
                if S != O:
                    raise self.error(i, f"O: identity needs as many observations as states "
                                        f"({O} != {S})")
                vals = np.eye(S)
            else:
                vals = self.numbers(rest, S * O, i, "O matrix", prob=True).reshape(S, O)
        else:
            raise self.error(i, f"O: too many ':' separators ({len(parts) - 1})")
        sa = slice(None) if a is None else slice(a, a + 1)
        ss = slice(None) if s is None else slice(s, s + 1)
        so = slice(None) if o is None else slice(o, o + 1)
        self.obs[sa, ss, so] = vals
        self.obs_stmt[sa, ss] = i

    # ------------------------------------------------------------------ rewards
    def statement_r(self, i: int, parts):
        S, O = self.sizes["state"], self.sizes["observation"]
        n = len(parts)
        if n not in (2, 3, 4):
            raise self.error(i, f"R: expected 'R: a : s : s' : o value' (or its row/matrix forms), "
                                f"got {n - 1} ':' separators")
        a = self.one_token(parts[0], "action", i)
        if n == 4:
            s = self.one_token(parts[1], "state", i)
            t = self.one_token(parts[2], "state", i)
            toks = parts[3].split()
            if len(toks) != 2:
                raise self.error(i, f"R: a : s : s' : o takes one observation and one value, "
                                    f"got {parts[3].strip()!r}")
            o = self.lookup(toks[0], "observation", i)
            v = self.numbers(toks[1:], 1, i, "R", prob=False)[0]
            self.r_rules.append((i, a, s, t, o, "scalar", v))
        elif n == 3:
            s = self.one_token(parts[1], "state", i)
            toks = parts[2].split()
            if not toks:
                raise self.error(i, "R: a : s : s' needs an end state")
            t = self.lookup(toks[0], "state", i)
            vec = self.numbers(toks[1:], O, i, "R row", prob=False)
            self.r_rules.append((i, a, s, t, None, "row", vec))
        else:
            toks = parts[1].split()
            if not toks:
                raise self.error(i, "R: a : s needs a start state")
            s = self.lookup(toks[0], "state", i)
            mat = self.numbers(toks[1:], S * O, i, "R matrix", prob=False).reshape(S, O)
            self.r_rules.append((i, a, s, None, None, "matrix", mat))

    def rewards(self, next_state, next_prob, obs):
        """Expected R(a, s) from the rules, evaluated at successor slots. [A, S]"""
        A, S, K = next_prob.shape
        O = self.sizes["observation"]
        rules = self.r_rules
        need_k = any(r[3] is not None or r[5] == "matrix" for r in rules)
        need_o = any(r[4] is not None or r[5] != "scalar" for r in rules)
        kk, oo = (K if need_k else 1), (O if need_o else 1)
        if A * S * kk * oo > _MAX_DENSE:
            raise self.error(rules[0][0], f"reward grid A*S*K*O = {A * S * kk * oo} too large")
        grid = np.zeros((A, S, kk, oo))     # R at (a, s, successor slot, o)
        pend_a, pend_s, pend_v = [], [], []

        def flush():
            if pend_a:
                key = np.array(pend_a, np.int64) * S + np.array(pend_s, np.int64)
                _, first_rev = np.unique(key[::-1], return_index=True)
                pick = key.size - 1 - first_rev
                grid.reshape(A * S, kk * oo)[key[pick]] = np.array(pend_v)[pick][:, None]
                pend_a.clear(); pend_s.clear(); pend_v.clear()

        for i, a, s, t, o, form, val in rules:
            if form == "scalar" and a is not None and s is not None and t is None and o is None:
                pend_a.append(a); pend_s.append(s); pend_v.append(val)
                continue
            flush()
            sa = slice(None) if a is None else slice(a, a + 1)
            ss = slice(None) if s is None else slice(s, s + 1)
            view = grid[sa, ss]                                  # [a, s, kk, oo]
            if form == "matrix":                                 # val [S', O] at each slot
                view[...] = val[next_state[sa, ss]]
                continue
            so = slice(None) if o is None else slice(o, o + 1)
            target = view[..., so]
            value = val if form == "scalar" else val[None, None, None, :]
            if t is None:
                target[...] = value
            else:
                hit = (next_state[sa, ss] == t)[..., None]          # [a, s, K, 1]
                target[...] = np.where(hit, value, target)
        flush()
        p = next_prob.astype(np.float64)
        if need_o:
            o_next = obs[np.arange(A)[:, None, None], next_state]   # [A, S, K, O]
            per_slot = (o_next * grid).sum(-1)                      # [A, S, kk]
        else:
            per_slot = grid[..., 0]
        reward = (p * per_slot).sum(-1) if need_k else per_slot[..., 0] * p.sum(-1)
        return -reward if self.values == "cost" else reward

    # ------------------------------------------------------------------ assembly
    def build(self) -> POMDP:
        A, S = self.sizes["action"], self.sizes["state"]
        row, t, v, row_stmt = self.transitions()
        sums = np.bincount(row, weights=v, minlength=A * S)
        bad = np.flatnonzero(np.abs(sums - 1.0) > ROW_SUM_TOL)
        if bad.size:
            r = int(bad[0])
            where = f"action {self.name('action', r // S)}, state {self.name('state', r % S)}"
            if row_stmt[r] < 0:
                raise self.error(-1, f"no T: entries for {where} (file ends without them)")
            raise self.error(int(row_stmt[r]), f"T: row for {where} sums to {sums[r]:.6g}, not 1")
        counts = np.bincount(row, minlength=A * S)
        k = max(int(counts.max(initial=1)), 1)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(row.size) - first[row]
        next_state = np.broadcast_to((np.arange(A * S) % S)[:, None], (A * S, k)).copy()
        next_prob = np.zeros((A * S, k))
        next_state[row, rank] = t
        next_prob[row, rank] = v
        next_prob /= sums[:, None]
        next_state = next_state.reshape(A, S, k)
        next_prob = next_prob.reshape(A, S, k)

        obs = self.obs
        reach = np.zeros(A * S, dtype=bool)
        reach[(row // S) * S + t] = True
        osum = obs.sum(-1).reshape(-1)
        bad = np.flatnonzero(reach & (np.abs(osum - 1.0) > ROW_SUM_TOL))
        if bad.size:
            r = int(bad[0])
            where = f"action {self.name('action', r // S)}, end state {self.name('state', r % S)}"
            stmt = int(self.obs_stmt.reshape(-1)[r])
            if stmt < 0:
                raise self.error(-1, f"no O: entries for {where}, which a transition reaches")
            raise self.error(stmt, f"O: row for {where} sums to {osum[r]:.6g}, not 1")
        obs = np.where(osum.reshape(A, S, 1) > 0, obs / np.maximum(osum, 1e-300).reshape(A, S, 1),
                       obs)
        reward = self.rewards(next_state, next_prob, obs)
        b0 = self.start if self.start is not None else np.full(S, 1.0 / S)
        try:
            return make_pomdp(
                next_state=next_state, next_prob=next_prob, observation=obs, reward=reward,
                discount=self.discount, initial_belief=b0,
                action_names=self.names["action"], observation_names=self.names["observation"],
                state_names=self.names["state"], source=self.path)
        except ModelError as err:
            msg = str(err)
            if msg.startswith(self.path + ": "):
                msg = msg[len(self.path) + 2:]
            line = self.lines[self.start_stmt] if "initial" in msg and self.start_stmt is not None \
                else self.last_line
            raise ParseError(self.path, line, msg) from None

    def name(self, kind: str, idx: int) -> str:
        names = self.names[kind]
        return repr(names[idx]) if names else str(idx)


def _is_float(tok: str) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def read_pomdp(path) -> POMDP:
    """Read a Cassandra .pomdp file into a POMDP (sparse successor lists). Raises ParseError."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as err:
        raise ParseError(path, 0, f"cannot read: {err.strerror or err}") from None
    return _Cassandra(path, data).parse()


# ---------------------------------------------------------------------------------------------
# Writer

def _names_ok(names, count) -> bool:
    return (len(names) == count and len(set(names)) == count
            and all(isinstance(n, str) and _NAME.match(n) for n in names))


def write_pomdp(model, path) -> None:
    """Write a canonical .pomdp: name lists (when valid), `start:` vector, and single-entry
    T/O/R lines (0-based numbers) for the non-zeros. A MOMDP is written flat via to_flat."""
    m = to_flat(model)
    ns = np.asarray(m.next_state)
    npb = np.asarray(m.next_prob, dtype=np.float64)
    A, S, K = npb.shape
    obs = np.asarray(m.observation, dtype=np.float64)
    O = obs.shape[2]
    out = ["# written by avr.pomdp.io (canonical Cassandra .pomdp)",
           f"discount: {format_float(m.discount) if m.discount != 1 else '1.0'}",
           "values: reward"]
    for key, names, count in (("states", m.state_names, S), ("actions", m.action_names, A),
                              ("observations", m.observation_names, O)):
        out.append(f"{key}: " + (" ".join(names) if _names_ok(names, count) else str(count)))
    out.append("start: " + " ".join(float_formatter(m.initial_belief)))
    out.append("")
    # Transitions: merge duplicate slots (a padded list may repeat a successor) then write.
    a_idx = np.broadcast_to(np.arange(A)[:, None, None], npb.shape).ravel()
    s_idx = np.broadcast_to(np.arange(S)[None, :, None], npb.shape).ravel()
    key = (a_idx * S + s_idx) * S + ns.ravel()
    live = npb.ravel() > 0
    uk, inv = np.unique(key[live], return_inverse=True)
    pv = np.bincount(inv, weights=npb.ravel()[live])
    ta, rest = np.divmod(uk, S * S)
    tsrc, tdst = np.divmod(rest, S)
    out.extend(f"T: {x} : {y} : {z} {p}" for x, y, z, p in
               zip(ta.tolist(), tsrc.tolist(), tdst.tolist(), float_formatter(pv)))
    out.append("")
    oa, osr, oo = np.nonzero(obs)
    out.extend(f"O: {x} : {y} : {z} {p}" for x, y, z, p in
               zip(oa.tolist(), osr.tolist(), oo.tolist(), float_formatter(obs[oa, osr, oo])))
    out.append("")
    rew = np.asarray(m.reward, dtype=np.float64)
    ra, rs = np.nonzero(rew)
    out.extend(f"R: {x} : {y} : * : * {r}" for x, y, r in
               zip(ra.tolist(), rs.tolist(), float_formatter(rew[ra, rs])))
    out.append("")
    with open(path, "w", encoding="latin-1") as fh:
        fh.write("\n".join(out))
