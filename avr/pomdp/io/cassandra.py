"""Cassandra's `.pomdp` text format (pomdp.org "pomdp-file-spec"): reader and canonical writer.

Supported: `discount:`, `values: reward|cost` (cost is negated), `states:`/`actions:`/`observations:`
as a count or a name list (names or 0-based numbers may be used later), every `start` form
(probability vector, one state, `uniform`, `start include:`, `start exclude:`; uniform when absent),
and T/O/R statements in single-entry, row and matrix forms with `*` wildcards and the `identity` /
`uniform` keywords. Later statements override earlier ones entry by entry, `#` starts a comment.
Statements must begin a line (every file in the wild does).

Speed: the file is tokenised with NumPy (byte classes -> token start/end arrays), and the
single-entry statements that make up the bulk of big files (`T: a : s : s' p`, `O: a : s' : o p`,
`R: a : s : * : * r`) are decoded as whole columns: indices by vectorised digit/hash lookup,
probabilities by exact vectorised decimal parsing (mantissa / 10^k, correctly rounded). Only the
other statements (wildcards, rows, matrices, keywords) go through per-statement Python.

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

from avr.pomdp.io.common import (check_reward_range, expected_reward, model_error_line, pack_rows,
                                 parse_floats, read_bytes)
from avr.pomdp.io.errors import ParseError, float_formatter, format_float
from avr.pomdp.model import ROW_SUM_TOL, ModelError, POMDP, make_pomdp, to_flat

_NAME = re.compile(r"^[A-Za-z][^\s:#*]*$")
# What the writer emits as names: the STRING token of Cassandra's lexer (as in SARSOP's parser);
# other names are replaced by 0-based numbers.
_LEX_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_\-]*$")
_RESERVED = frozenset({"discount", "values", "states", "actions", "observations", "start",
                       "include", "exclude", "reward", "cost", "identity", "uniform", "T", "O",
                       "R", "E"})
_KEYWORDS = ("discount", "values", "states", "actions", "observations", "start")
_KW_NAMES = dict(enumerate(_KEYWORDS + ("start include", "start exclude")))
_KW_NAMES.update({ord("T"): "T", ord("O"): "O", ord("R"): "R"})

# A wildcard/row/matrix block with more entries than this is stored as a clear of the block plus
# its non-zero entries (so `T: * : * : * 0.0` on 12,545 states costs nothing).
_EXPAND_LIMIT = 1 << 16
# Transition non-zeros allowed in all (each costs ~32 bytes while parsing).
_MAX_NONZEROS = 40_000_000
# Largest dense observation tensor [A, S, O] and reward evaluation grid [A, S, K, O] we build.
_MAX_DENSE = 200_000_000
# Largest count in `states:` / `actions:` / `observations:` (every array is int64-indexed, and
# the dense checks above refuse much less in practice).
_MAX_COUNT = 1 << 31
# Probabilities above 1 by more than this are rejected at the statement (rows are checked later).
_PROB_TOL = ROW_SUM_TOL


# ---------------------------------------------------------------------------------------------
# Vectorised tokeniser

class _Tokens:
    """Whitespace/':'-separated tokens of a byte buffer (comments blanked), as arrays.

    buf [n] uint8 (comments replaced by spaces), start/end [M] byte offsets, line [M] 1-based.
    ':' is always a token of its own.
    """

    def __init__(self, data: bytes):
        b = np.frombuffer(data, np.uint8)
        newlines = np.flatnonzero(b == 10)
        hashes = np.flatnonzero(b == 35)
        if hashes.size:
            # '#' to the end of its line -> spaces (offsets, hence line numbers, are kept).
            stop = np.searchsorted(newlines, hashes)
            if newlines.size:
                stop = np.where(stop < newlines.size,
                                newlines[np.minimum(stop, newlines.size - 1)], b.size)
            else:                                   # one line, no newline: comment to the end
                stop = np.full(hashes.size, b.size)
        if 0 < hashes.size <= 10_000:
            b = b.copy()
            for h, e in zip(hashes.tolist(), stop.tolist()):
                b[h:e] = 32
        elif hashes.size:
            delta = np.zeros(b.size + 1, np.int32)
            np.add.at(delta, hashes, 1)
            np.add.at(delta, stop, -1)
            b = np.where(np.cumsum(delta[:-1]) > 0, np.uint8(32), b)
        self.buf = b
        self.newlines = newlines
        sep = b <= 32
        colon = b == 58
        brk = sep | colon
        word = ~sep
        first = np.empty_like(brk)
        last = np.empty_like(brk)
        if b.size:
            first[0], last[-1] = True, True
            first[1:], last[:-1] = brk[:-1], brk[1:]
        self.start = np.flatnonzero(word & (first | colon))
        self.end = np.flatnonzero(word & (last | colon)) + 1
        self.line = np.searchsorted(newlines, self.start) + 1
        self.length = self.end - self.start
        self.first_byte = b[self.start] if self.start.size else np.zeros(0, np.uint8)
        self.is_colon = self.first_byte == 58

    def text(self, k: int) -> str:
        return self.buf[self.start[k]:self.end[k]].tobytes().decode("latin-1")

    def span(self, lo: int, hi: int) -> str:
        """Text of the bytes [lo, hi)."""
        return self.buf[lo:hi].tobytes().decode("latin-1")

    def matrix(self, ids: np.ndarray, width: int) -> np.ndarray:
        """Bytes of tokens `ids` left-aligned in a [len(ids), width] uint8 array, 0-padded."""
        cols = np.arange(width)
        pos = self.start[ids][:, None] + cols
        mat = self.buf[np.minimum(pos, self.buf.size - 1)]
        return np.where(cols < self.length[ids][:, None], mat, np.uint8(0))


def _is_decimal(tok: str) -> bool:
    """ASCII digits only ('\xb2'.isdigit() is True, but int() refuses it)."""
    return tok.isascii() and tok.isdigit()


class _IndexMap:
    """token -> index of one kind: a declared name, or a number str(k) with 0 <= k < count
    (no dict of `count` entries: `states: 100000000` costs nothing until it is checked)."""

    def __init__(self, names: tuple, count: int):
        self.names = {nm: k for k, nm in enumerate(names)}
        self.count = count

    def get(self, tok: str, default=None):
        k = self.names.get(tok)
        if k is not None:
            return k
        if _is_decimal(tok) and (tok == "0" or tok[0] != "0") and int(tok) < self.count:
            return int(tok)
        return default

    def __contains__(self, tok: str) -> bool:
        return self.get(tok) is not None

    def __getitem__(self, tok: str) -> int:
        k = self.get(tok)
        if k is None:
            raise KeyError(tok)
        return k


def _hash_rows(mat: np.ndarray) -> np.ndarray:
    """FNV-1a-style 64-bit hash of each 0-padded byte row. [M, W] uint8 -> [M] uint64"""
    h = np.full(mat.shape[0], 14695981039346656037, dtype=np.uint64)
    prime = np.uint64(1099511628211)
    with np.errstate(over="ignore"):
        for c in range(mat.shape[1]):
            h = (h ^ mat[:, c].astype(np.uint64)) * prime
    return h


class _Lookup:
    """Vectorised token -> index for one kind (states, actions or observations).

    Digit tokens are 0-based numbers; other tokens are looked up among the declared names by
    hash, then verified byte for byte. '*' gives -1, anything unknown -2."""

    def __init__(self, names: tuple, count: int):
        self.count = count
        self.names = names
        self.table = None
        if names:
            width = max(len(n) for n in names)
            mat = np.zeros((len(names), width), np.uint8)
            for k, n in enumerate(names):
                raw = n.encode("latin-1")
                mat[k, :len(raw)] = np.frombuffer(raw, np.uint8)
            h = _hash_rows(mat)
            order = np.argsort(h)
            if np.unique(h).size == h.size:   # else (never seen) names go through a dict
                self.table = (h[order], order, mat)
            self.dict = {n: k for k, n in enumerate(names)}

    def __call__(self, tok: _Tokens, ids: np.ndarray) -> np.ndarray:
        out = np.full(ids.size, -2, np.int64)
        if not ids.size:
            return out
        length = tok.length[ids]
        fb = tok.first_byte[ids]
        out[(length == 1) & (fb == 42)] = -1
        short = np.flatnonzero(length <= 18)
        if short.size:
            width = int(length[short].max())
            mat = tok.matrix(ids[short], width)
            digit = ((mat >= 48) & (mat <= 57)) | (mat == 0)
            isnum = digit.all(1)
            val = np.zeros(short.size, np.int64)
            for c in range(width):
                val = np.where(c < length[short], val * 10 + (mat[:, c].astype(np.int64) - 48), val)
            num = short[isnum]
            out[num] = np.where(val[isnum] < self.count, val[isnum], -2)
        if not self.names:
            return out
        todo = np.flatnonzero(out == -2)
        if not todo.size:
            return out
        if self.table is not None:
            hashes, order, names_mat = self.table
            width = names_mat.shape[1]
            todo = todo[length[todo] <= width]      # longer tokens are no name: stay -2
            mat = tok.matrix(ids[todo], width)
            h = _hash_rows(mat)
            pos = np.minimum(np.searchsorted(hashes, h), hashes.size - 1)
            cand = order[pos]
            ok = (hashes[pos] == h) & (names_mat[cand] == mat).all(1)
            out[todo[ok]] = cand[ok]
        else:
            for j in todo.tolist():
                out[j] = self.dict.get(tok.text(int(ids[j])), -2)
        return out


def _parse_numbers(tok: _Tokens, ids: np.ndarray):
    """Floats of tokens `ids`. Returns (values [M] float64, bad [M] bool).

    Plain decimals of up to 15 digits are parsed exactly as int mantissa / 10^k (both exact in
    float64, so the quotient is the correctly rounded value, the same as float(text)); anything
    else (exponents, long mantissas) goes through float() one token at a time."""
    vals = np.zeros(ids.size, np.float64)
    bad = np.zeros(ids.size, bool)
    if not ids.size:
        return vals, bad
    length = tok.length[ids]
    short = np.flatnonzero(length <= 17)
    rest = np.flatnonzero(length > 17)
    if short.size:
        width = int(length[short].max())
        mat = tok.matrix(ids[short], width)
        ln = length[short]
        cols = np.arange(width)
        inside = cols < ln[:, None]
        sign = mat[:, 0] == 45
        lead = (mat[:, 0] == 45) | (mat[:, 0] == 43)
        isdig = (mat >= 48) & (mat <= 57)
        isdot = mat == 46
        body = inside & ~(lead[:, None] & (cols == 0))
        ndots = (isdot & body).sum(1)
        ndig = (isdig & body).sum(1)
        simple = ((isdig | isdot) | ~body).all(1) & (ndots <= 1) & (ndig >= 1) & (ndig <= 15)
        dotpos = np.where(ndots == 1, np.argmax(isdot & body, 1), ln)
        mant = np.zeros(short.size, np.int64)
        for c in range(width):
            d = isdig[:, c] & body[:, c]
            mant = np.where(d, mant * 10 + (mat[:, c].astype(np.int64) - 48), mant)
        frac = np.where(ndots == 1, ln - dotpos - 1, 0)
        v = mant / np.power(10.0, frac)
        vals[short] = np.where(sign, -v, v)
        rest = np.concatenate([rest, short[~simple]])
    for j in rest.tolist():
        try:
            vals[j] = float(tok.text(int(ids[j])))
        except ValueError:
            bad[j] = True
    return vals, bad


# ---------------------------------------------------------------------------------------------
# Reader

class _Cassandra:
    """One parse of one file. Statement i has line self.lines[i], keyword self.kw(i), and body
    (the text after its ':') buf[body_start[i]:body_end[i]]."""

    def __init__(self, path: str, data: bytes):
        self.path = path
        self.tok = _Tokens(data)
        self.last_line = int(self.tok.newlines.size + (0 if data.endswith(b"\n") or not data
                                                         else 1))
        self.discount = None
        self.values = "reward"
        self.names = {}      # kind -> tuple of names (or () when given by count)
        self.sizes = {}      # kind -> count
        self.maps = {}       # kind -> {token: index}
        self.start = None
        self.start_stmt = None
        self.discount_stmt = None

    # ------------------------------------------------------------------ errors and lookups
    def line_at(self, pos: int) -> int:
        return int(np.searchsorted(self.tok.newlines, pos, side="left")) + 1

    def body(self, i: int) -> str:
        return self.tok.span(self.body_start[i], self.body_end[i])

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
        if idx is None and _is_decimal(tok) and int(tok) < self.sizes[kind]:
            idx = int(tok)          # "007": the lexer reads an integer
        if idx is None:
            if _is_decimal(tok.lstrip("-")):
                raise self.error(i, f"{kind} number {tok} out of range [0, {self.sizes[kind]})")
            raise self.error(i, f"unknown {kind} {tok!r}")
        return idx

    def one_token(self, part: str, kind: str, i: int):
        toks = part.split()
        if len(toks) != 1:
            raise self.error(i, f"expected one {kind} between ':' separators, got {part.strip()!r}")
        return self.lookup(toks[0], kind, i)

    def numbers(self, toks, count: int, i: int, what: str, prob: bool) -> np.ndarray:
        arr, bad = parse_floats(toks)
        if arr is None:
            body = self.body(i)
            raise self.error(i, f"{what}: {bad!r} is not a number", _token_offset(body, bad))
        if arr.size != count:
            raise self.error(i, f"{what}: expected {count} numbers, got {arr.size}")
        if not np.isfinite(arr).all():
            raise self.error(i, f"{what}: non-finite value")
        if prob:
            bad = (arr < 0) | (arr > 1.0 + _PROB_TOL)
            if bad.any():
                raise self.error(i, f"{what}: probability {float(arr[bad][0])!r} outside [0, 1]")
        return arr

    def prob(self, tok: str, i: int, what: str) -> float:
        try:
            p = float(tok)
        except ValueError:
            raise self.error(i, f"{what}: {tok!r} is not a number") from None
        if not np.isfinite(p):
            raise self.error(i, f"{what}: non-finite value {tok}")
        if not (0.0 <= p <= 1.0 + _PROB_TOL):
            raise self.error(i, f"{what}: probability {tok} outside [0, 1]")
        return p

    # ------------------------------------------------------------------ statements
    def statements(self):
        """Find statement keywords: the first token of a line followed by ':' (or `start
        include|exclude :`). Sets kw_tok, kw_code, lines, body_start/body_end (byte offsets of
        the text after the ':'), body_tok/body_ntok (its first token and token count)."""
        tok = self.tok
        m = tok.start.size
        line_first = np.ones(m, bool)
        line_first[1:] = tok.line[1:] != tok.line[:-1]
        next_colon = np.zeros(m, bool)
        next_colon[:-1] = tok.is_colon[1:]
        next2_colon = np.zeros(m, bool)
        next2_colon[:-2] = tok.is_colon[2:]
        tor = line_first & next_colon & (tok.length == 1) & np.isin(tok.first_byte, (79, 82, 84))
        kw_tok = np.flatnonzero(tor)
        code = tok.first_byte[kw_tok].astype(np.int64)
        colon_tok = kw_tok + 1
        # The other keywords are few: decode them one by one.
        other = np.flatnonzero(line_first & ~tor & (tok.length > 1) & (next_colon | next2_colon))
        extra_tok, extra_code, extra_colon = [], [], []
        for k in other.tolist():
            word = tok.text(k)
            if word not in _KEYWORDS:
                continue
            if next_colon[k]:
                extra_tok.append(k)
                extra_code.append(_KEYWORDS.index(word))
                extra_colon.append(k + 1)
            elif word == "start":
                second = tok.text(k + 1)
                if second in ("include", "exclude"):
                    extra_tok.append(k); extra_colon.append(k + 2)
                    extra_code.append(len(_KEYWORDS) + (second == "exclude"))
        if extra_tok:
            kw_tok = np.concatenate([kw_tok, extra_tok])
            code = np.concatenate([code, extra_code])
            colon_tok = np.concatenate([colon_tok, extra_colon])
            order = np.argsort(kw_tok, kind="stable")
            kw_tok, code, colon_tok = kw_tok[order], code[order], colon_tok[order]
        self.kw_tok = kw_tok.astype(np.int64)
        self.kw_code = code.astype(np.int64)   # ord('T'|'O'|'R') or an index into _KW_NAMES
        self.lines = tok.line[self.kw_tok]
        colon_tok = colon_tok.astype(np.int64)
        self.body_start = tok.end[colon_tok]
        self.body_end = np.append(tok.start[self.kw_tok[1:]], tok.buf.size)
        self.body_tok = colon_tok + 1
        self.body_ntok = np.append(self.kw_tok[1:], m) - self.body_tok

    def kw(self, i: int) -> str:
        return _KW_NAMES[int(self.kw_code[i])]

    def parse(self) -> POMDP:
        tok = self.tok
        self.statements()
        n = int(self.kw_tok.size)
        head_end = int(self.kw_tok[0]) if n else tok.start.size
        if head_end > 0:
            raise ParseError(self.path, int(tok.line[0]),
                             f"unexpected text {tok.text(0)!r} before the first statement")
        if not n:
            raise ParseError(self.path, 1, "no statements (expected 'discount:', 'states:', ...)")
        i = 0
        # Preamble: everything up to the first T/O/R.
        while i < n and self.kw(i) not in ("T", "O", "R"):
            self.preamble(i, self.kw(i), self.body(i))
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
            raise self.error(i if i < n else -1,
                             f"observation tensor A*S*O = {A * S * O} too large")
        self.obs = np.zeros((A, S, O))
        self.obs_stmt = np.full((A, S), -1, dtype=np.int64)
        self.t_chunks = []
        self.t_clears = []
        self.r_rules = []
        look = {kind: _Lookup(self.names[kind], self.sizes[kind])
                for kind in ("action", "state", "observation")}

        # ---- the bulk: single-entry statements decoded as columns
        first_tor = i
        stmt = np.arange(first_tor, n)
        kwb = self.kw_code[first_tor:]
        bt, bn = self.body_tok[first_tor:], self.body_ntok[first_tor:]
        col = tok.is_colon
        mt = tok.start.size

        def pattern(ntok, colons):
            """Statements whose body has `ntok` tokens with ':' exactly at `colons`."""
            ok = bn == ntok
            idx = np.flatnonzero(ok)
            for off in range(ntok):
                pos = np.minimum(bt[idx] + off, mt - 1)
                want = off in colons
                idx = idx[col[pos] == want]
            return idx

        fast = np.zeros(stmt.size, bool)
        tol1 = 1.0 + _PROB_TOL
        self.t_fast = None
        self.o_fast = None
        self.r_fast = None
        for letter, kinds in ((84, ("action", "state", "state")),
                              (79, ("action", "state", "observation"))):
            idx = pattern(6, (1, 3))
            idx = idx[kwb[idx] == letter]
            base = bt[idx]
            a = look[kinds[0]](tok, base)
            s = look[kinds[1]](tok, base + 2)
            t = look[kinds[2]](tok, base + 4)
            p, bad = _parse_numbers(tok, base + 5)
            ok = (a >= 0) & (s >= 0) & (t >= 0) & ~bad & (p >= 0) & (p <= tol1)
            fast[idx[ok]] = True
            cols = (a[ok], s[ok], t[ok], p[ok], stmt[idx[ok]])
            if letter == 84:
                self.t_fast = cols
            else:
                self.o_fast = cols
        idx = pattern(8, (1, 3, 5))
        idx = idx[kwb[idx] == 82]
        base = bt[idx]
        a = look["action"](tok, base)
        s = look["state"](tok, base + 2)
        t = look["state"](tok, base + 4)
        o = look["observation"](tok, base + 6)
        v, bad = _parse_numbers(tok, base + 7)
        ok = (a >= 0) & (s >= 0) & (t == -1) & (o == -1) & ~bad & np.isfinite(v)
        fast[idx[ok]] = True
        self.r_fast = (a[ok], s[ok], v[ok], stmt[idx[ok]])

        # ---- everything else, one statement at a time, in file order
        o_done = 0
        o_stmt = self.o_fast[4]
        for i in stmt[~fast].tolist():
            kw = self.kw(i)
            parts = self.body(i).split(":")
            if kw == "T":
                self.statement_t(i, parts)
            elif kw == "O":
                upto = int(np.searchsorted(o_stmt, i))
                self.apply_o(o_done, upto)
                o_done = upto
                self.statement_o(i, parts)
            elif kw == "R":
                self.statement_r(i, parts)
            else:
                raise self.error(i, f"'{kw}:' must come before the T/O/R statements")
        self.apply_o(o_done, o_stmt.size)
        return self.build()
    # ------------------------------------------------------------------ preamble
    def preamble(self, i: int, kw: str, body: str):
        toks = body.split()
        if kw == "discount":
            if len(toks) != 1:
                raise self.error(i, f"discount: expected one number, got {body.strip()!r}")
            try:
                self.discount = float(toks[0])
                self.discount_stmt = i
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
            if len(toks) == 1 and _is_decimal(toks[0]):
                count, names = int(toks[0]), ()
                if count < 1:
                    raise self.error(i, f"{kw}: count must be at least 1")
                if count > _MAX_COUNT:
                    raise self.error(i, f"{kw}: count {count} is too large (at most {_MAX_COUNT})")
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
            self.maps[kind] = _IndexMap(names, count)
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
        cols = [np.asarray(c, dt) for c, dt in
                zip(self.t_fast, (np.int64, np.int64, np.int64, np.float64, np.int64))]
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
    def apply_o(self, lo: int, hi: int):
        """Write the single-entry O statements lo..hi-1 (in file order) into the tensor."""
        if hi <= lo:
            return
        S, O = self.sizes["state"], self.sizes["observation"]
        a, s, o, p, stmt = (c[lo:hi] for c in self.o_fast)
        key = (a * S + s) * O + o
        # Keep the last occurrence of each key (later statements override).
        _, first_rev = np.unique(key[::-1], return_index=True)
        pick = key.size - 1 - first_rev
        self.obs.reshape(-1)[key[pick]] = p[pick]
        np.maximum.at(self.obs_stmt.reshape(-1), (a * S + s)[pick], stmt[pick])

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
        fa, fs, fv, fstmt = self.r_fast
        done = 0

        def flush(upto):
            """Write the single-entry `R: a : s : * : * r` statements before statement upto."""
            nonlocal done
            hi = int(np.searchsorted(fstmt, upto))
            if hi > done:
                key = fa[done:hi] * S + fs[done:hi]
                _, first_rev = np.unique(key[::-1], return_index=True)
                pick = key.size - 1 - first_rev
                grid.reshape(A * S, kk * oo)[key[pick]] = fv[done:hi][pick][:, None]
                done = hi

        for i, a, s, t, o, form, val in rules:
            flush(i)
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
        flush(np.iinfo(np.int64).max)
        # A reward over observations needs every successor slot even when it names no s':
        # O(o | s', a) differs between successors (R: * : * : * : o r).
        o_next = obs[np.arange(A)[:, None, None], next_state] if need_o else None  # [A, S, K, O]
        reward = expected_reward(grid, next_prob, o_next)
        return -reward if self.values == "cost" else reward

    def reward_lines(self):
        """Line of the last R statement writing each (a, s), as [A, 1, S] (0: none)."""
        A, S = self.sizes["action"], self.sizes["state"]
        out = np.zeros((A, S), np.int64)
        fa, fs, _, fstmt = self.r_fast
        stmts = [(int(st), int(a), int(s_)) for a, s_, st in zip(fa, fs, fstmt)] + \
                [(r[0], r[1], r[2]) for r in self.r_rules]
        for st, a, s_ in sorted(stmts):
            out[slice(None) if a is None else a, slice(None) if s_ is None else s_] = \
                self.lines[st]
        return out[:, None, :]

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
        cols, next_prob, _ = pack_rows(row, t, v, A * S)
        # padding slots point at the row's own state
        next_state = np.where(cols >= 0, cols, (np.arange(A * S) % S)[:, None])
        next_prob /= sums[:, None]
        next_state = next_state.reshape(A, S, -1)
        next_prob = next_prob.reshape(A, S, -1)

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
        b0 = self.start if self.start is not None else np.full(S, 1.0 / S)
        try:
            reward = self.rewards(next_state, next_prob, obs)
            check_reward_range(reward, index_prefix=(0,))
            return make_pomdp(
                next_state=next_state, next_prob=next_prob, observation=obs, reward=reward,
                discount=self.discount, initial_belief=b0,
                action_names=self.names["action"], observation_names=self.names["observation"],
                state_names=self.names["state"], source=self.path)
        except ModelError as err:
            raise ParseError(self.path, self.model_error_line(err, row_stmt), err.detail) \
                from None

    def model_error_line(self, err: ModelError, row_stmt) -> int:
        """Line of the statement that set the entry `err` points at (indices [a, 0, s, ...])."""
        A, S = self.sizes["action"], self.sizes["state"]

        def stmt_lines(stmt):                 # statement numbers -> lines (0 where none)
            stmt = np.asarray(stmt).reshape(A, 1, S)
            return np.where(stmt >= 0, self.lines[np.maximum(stmt, 0)], 0)
        lines = {"transition": stmt_lines(row_stmt), "next_state": stmt_lines(row_stmt),
                 "observation": stmt_lines(self.obs_stmt), "reward": self.reward_lines(),
                 "discount": self.lines[self.discount_stmt] if self.discount_stmt is not None
                 else 0,
                 "initial_belief": self.lines[self.start_stmt] if self.start_stmt is not None
                 else 0}
        return model_error_line(err, lines, self.last_line)

    def name(self, kind: str, idx: int) -> str:
        names = self.names[kind]
        return repr(names[idx]) if names else str(idx)


def _token_offset(body: str, token: str) -> int:
    """Offset of the first whole token `token` in `body` (tokens split at whitespace and ':')."""
    for m in re.finditer(r"[^\s:]+", body):
        if m.group() == token:
            return m.start()
    return 0


def read_pomdp(path) -> POMDP:
    """Read a Cassandra .pomdp file into a POMDP (sparse successor lists). Raises ParseError."""
    path = os.fspath(path)
    return _Cassandra(path, read_bytes(path)).parse()


# ---------------------------------------------------------------------------------------------
# Writer

def _names_ok(names, count) -> bool:
    return (len(names) == count and len(set(names)) == count
            and all(isinstance(n, str) and _LEX_NAME.match(n) and n not in _RESERVED
                    for n in names))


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
