"""APPL's factored POMDPX format (pomdpx.xsd): reader and writer.

Reader: StateVar (vnamePrev/vnameCurr, fullyObs, ValueEnum or NumValues -> "s0".."sN-1"),
ObsVar ("o0".."), ActionVar ("a0".."), RewardVar; InitialStateBelief, StateTransitionFunction,
ObsFunction and RewardFunction as CondProb/Func with Parent lists and Parameter type TBL: Entry
Instance tokens (value names, `*` for every value, `-` to iterate) with ProbTable/ValueTable
(numbers over the `-` positions in row-major order, `identity`, `uniform`). Later entries
override earlier ones. Several reward Funcs are summed.

Mapping to the model: fully observed state variables make x (their product, declaration order,
last variable fastest), the others make y. With no fully observed variable the result is a flat
POMDP over y. The joint successor list of (a, x, y) is the product of the factor CPTs' non-zeros,
composed factor by factor in topological order (a hidden variable may depend on current observed
ones, as SARSOP allows), so nothing of size [A, S, S] is ever built. Observations are
p(o | a, x', y') (several ObsVars multiply into a joint observation); rewards are R(a, x, y), or
their expectation over successor slots and observations when a Func names current-time state or
observation variables.

Writer: a MOMDP as one fully observed variable x and one hidden variable y, a POMDP as one hidden
variable, with TBL entries (identity / `*` rows where they apply, single entries otherwise), in
the subset of the format SARSOP reads (every CPT row specified).
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from avr.pomdp.io.common import (check_reward_range, compact_slots, expected_reward,
                                 model_error_line, pack_rows, parse_floats)
from avr.pomdp.io.errors import ParseError, float_formatter, format_float
from avr.pomdp.model import ROW_SUM_TOL, ModelError, MOMDP, POMDP, as_momdp, make_momdp, make_pomdp

# Largest dense factor table we fill (a CPT over all its parents and its variable).
_MAX_TABLE = 64_000_000
_F64_TABLE = 8_000_000
# Transition CPTs with more cells than this are read sparsely (COO, last writer wins); in those,
# blocks up to _EXPAND cells are expanded with their zeros, bigger ones stored as clears.
_SPARSE_CPT = 4_000_000
_EXPAND = 1 << 20
# Largest number of joint successor slots (rows x K) while composing factors.
_MAX_SLOTS = 60_000_000


@dataclass
class _Var:
    kind: str            # "state", "obs", "action", "reward"
    names: tuple         # value names
    line: int
    observed: bool = False
    prev: str = ""
    curr: str = ""
    vname: str = ""
    index: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.names)


@dataclass
class _Table:
    var: str             # the <Var> name
    parents: list        # parent names (empty for null)
    table: np.ndarray    # [parent sizes..., var size] (CondProb) or [parent sizes...] (Func)
    touched: np.ndarray  # [parent sizes...] int line of the last Entry writing each row (0: none)
    line: int
    # Sparse CPTs (a transition table too big to hold densely, e.g. a flat model's
    # [A, S, S'] written as one variable): table is None and rows holds
    # (values [P, k] int64, probs [P, k], row sums [parent sizes...]).
    rows: tuple = None

    def row_sums(self) -> np.ndarray:
        return self.rows[2] if self.table is None else self.table.sum(-1)

    def row_nonzeros(self):
        """(values [P, k], probs [P, k]) of the non-zeros of each parent configuration."""
        if self.table is None:
            return self.rows[0], self.rows[1]
        return _row_nonzeros(self.table.reshape(-1, self.table.shape[-1]))


class _TooBig(Exception):
    pass


class _SparseCPT:
    """A CondProb table kept as COO entries, resolved last-writer-wins like the dense one.

    Blocks up to _EXPAND cells are expanded with their zeros (so they override earlier
    entries); bigger blocks (a '*' over thousands of states) are stored as a clear of the block
    plus their non-zeros."""

    def __init__(self, dims):
        self.dims = list(dims)
        self.coords, self.vals, self.order, self.lines = [], [], [], []
        self.clears = []      # (order, fixed index per axis or -1)
        self.n = 0
        self.s_coords, self.s_vals, self.s_order, self.s_lines = [], [], [], []

    def add(self, index, dash, vals, line, identity=False):
        dims = self.dims
        ranges = [np.arange(d) if isinstance(ix, slice) else np.array([ix])
                  for ix, d in zip(index, dims)]
        block = math.prod(r.size for r in ranges)
        order = self.n
        self.n += 1
        if block <= _EXPAND:
            grids = np.meshgrid(*ranges, indexing="ij")
            if identity:
                full = (grids[dash[0]] == grids[-1]).astype(np.float64)
            else:
                shape = [dims[ax] if ax in dash else 1 for ax in range(len(dims))]
                full = np.broadcast_to(np.asarray(vals, np.float64).reshape(shape),
                                       grids[0].shape)
            coords = np.stack([g.ravel() for g in grids], 1)
            self.push(coords, full.ravel(), order, line)
            return
        self.clears.append((order, [-1 if isinstance(ix, slice) else ix for ix in index]))
        # non-zeros over the '-' axes, times every value of the '*' axes
        if identity:
            n = dims[-1]
            nz = {dash[0]: np.arange(n), len(dims) - 1: np.arange(n)}
            nzv = np.ones(n)
        else:
            vals = np.asarray(vals, np.float64).reshape([dims[ax] for ax in dash])
            if vals.ndim == 0:       # one number for the whole block ('*' and fixed only)
                nz, nzv = {}, vals.reshape(1)[vals.reshape(1) != 0]
            else:
                pos = np.nonzero(vals)
                nz = {ax: pos[j] for j, ax in enumerate(dash)}
                nzv = vals[pos]
        star = [ax for ax, ix in enumerate(index) if isinstance(ix, slice) and ax not in nz]
        count = nzv.size * math.prod(dims[ax] for ax in star)
        if count > _MAX_SLOTS:
            raise _TooBig(f"{count} non-zeros")
        grids = np.meshgrid(np.arange(nzv.size), *[np.arange(dims[ax]) for ax in star],
                            indexing="ij")
        pick = grids[0].ravel()
        coords = np.empty((pick.size, len(dims)), np.int64)
        for ax, ix in enumerate(index):
            if ax in nz:
                coords[:, ax] = nz[ax][pick]
            elif ax in star:
                coords[:, ax] = grids[1 + star.index(ax)].ravel()
            else:
                coords[:, ax] = ix
        self.push(coords, nzv[pick], order, line)

    def single(self, index, value, line):
        """One fully specified cell (the bulk of a written flat model): buffered in lists."""
        self.s_coords.append(index)
        self.s_vals.append(value)
        self.s_order.append(self.n)
        self.s_lines.append(line)
        self.n += 1

    def flush_singles(self):
        if self.s_vals:
            self.coords.append(np.array(self.s_coords, np.int64).reshape(-1, len(self.dims)))
            self.vals.append(np.array(self.s_vals, np.float64))
            self.order.append(np.array(self.s_order, np.int64))
            self.lines.append(np.array(self.s_lines, np.int64))
            self.s_coords, self.s_vals, self.s_order, self.s_lines = [], [], [], []

    def push(self, coords, vals, order, line):
        self.flush_singles()
        self.coords.append(coords.astype(np.int64))
        self.vals.append(np.asarray(vals, np.float64))
        self.order.append(np.full(len(vals), order, np.int64))
        self.lines.append(np.full(len(vals), line, np.int64))

    def finish(self):
        self.flush_singles()
        dims = self.dims
        n_child = dims[-1]
        n_rows = math.prod(dims[:-1])
        if self.coords:
            coords = np.concatenate(self.coords)
            vals, order, lines = (np.concatenate(x) for x in (self.vals, self.order, self.lines))
        else:
            coords = np.zeros((0, len(dims)), np.int64)
            vals, order, lines = np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64)
        for corder, fixed in self.clears:
            drop = order < corder
            for ax, ix in enumerate(fixed):
                if ix >= 0:
                    drop &= coords[:, ax] == ix
            if drop.any():
                keep = ~drop
                coords, vals, order, lines = coords[keep], vals[keep], order[keep], lines[keep]
        row = np.ravel_multi_index(tuple(coords[:, :-1].T), dims[:-1]) if len(dims) > 1 \
            else np.zeros(len(vals), np.int64)
        col = coords[:, -1]
        key = row * n_child + col
        idx = np.lexsort((order, key))
        ks = key[idx]
        last = np.ones(idx.size, bool)
        last[:-1] = ks[1:] != ks[:-1]
        sel = idx[last]
        touched = np.zeros(n_rows, np.int64)
        np.maximum.at(touched, row[sel], lines[sel])
        sel = sel[vals[sel] != 0]
        row, col, vals = row[sel], col[sel], vals[sel]
        order = np.argsort(row, kind="stable")
        row, col, vals = row[order], col[order], vals[order]
        sums = np.bincount(row, weights=vals, minlength=n_rows)
        top, top_p, _ = pack_rows(row, col, vals, n_rows)
        top = np.maximum(top, 0)          # padding: value 0 with probability 0
        shape = dims[:-1]
        return (top, top_p, sums.reshape(shape)), touched.reshape(shape)


def _text(elem) -> str:
    if elem is None:
        return ""
    if len(elem) == 0:            # no children (comments are removed): the text itself
        return elem.text or ""
    return "".join(elem.itertext())


class _Pomdpx:
    def __init__(self, path: str):
        self.path = path

    def error(self, line, message) -> ParseError:
        return ParseError(self.path, line or 0, message)

    # ------------------------------------------------------------------ top level
    def parse(self):
        from lxml import etree
        try:
            parser = etree.XMLParser(huge_tree=True, remove_comments=True, resolve_entities=False)
            root = etree.parse(self.path, parser).getroot()
        except etree.XMLSyntaxError as err:
            line = err.lineno if err.lineno is not None else (err.position or (0,))[0]
            raise self.error(line, f"broken XML: {err.msg}") from None
        except OSError as err:
            raise self.error(0, f"cannot read: {err}") from None
        self.root = root
        if root.tag != "pomdpx":
            raise self.error(root.sourceline, f"root element is <{root.tag}>, expected <pomdpx>")
        self.sections = {}
        for child in root:
            if not isinstance(child.tag, str):
                continue
            if child.tag in self.sections:
                raise self.error(child.sourceline, f"<{child.tag}> given twice")
            self.sections[child.tag] = child
        disc = self.require(root, "Discount")
        try:
            self.discount = float(_text(disc).strip())
        except ValueError:
            raise self.error(disc.sourceline, f"Discount {_text(disc).strip()!r} is not a number") \
                from None
        if not 0.0 < self.discount <= 1.0:
            raise self.error(disc.sourceline, f"Discount {self.discount} not in (0, 1]")
        self.read_variables(self.require(root, "Variable"))
        return self.build()

    def require(self, root, tag):
        elem = self.sections.get(tag)
        if elem is None:
            raise self.error(root.sourceline, f"missing <{tag}>")
        return elem

    # ------------------------------------------------------------------ variables
    def read_values(self, elem, prefix):
        enum, num = elem.find("ValueEnum"), elem.find("NumValues")
        if enum is not None:
            names = tuple(_text(enum).split())
            if not names:
                raise self.error(enum.sourceline, "empty <ValueEnum>")
            if len(set(names)) != len(names):
                dup = next(n for n in names if names.count(n) > 1)
                raise self.error(enum.sourceline, f"value {dup!r} listed twice")
            bad = [n for n in names if n in ("*", "-")]
            if bad:
                raise self.error(enum.sourceline, f"value name {bad[0]!r} is reserved")
            return names
        if num is not None:
            txt = _text(num).strip()
            if not (txt.isascii() and txt.isdigit()) or int(txt) < 1:
                raise self.error(num.sourceline, f"<NumValues> {txt!r} is not a positive integer")
            if int(txt) > _MAX_TABLE:
                raise self.error(num.sourceline, f"<NumValues> {txt} is too large (at most "
                                                 f"{_MAX_TABLE} values)")
            return tuple(f"{prefix}{k}" for k in range(int(txt)))
        raise self.error(elem.sourceline, f"<{elem.tag}> needs <ValueEnum> or <NumValues>")

    def read_variables(self, velem):
        self.states, self.obsvars, self.actions, self.rewards = [], [], [], []
        self.refs = {}   # name -> (kind, var, "prev"|"curr"|"")

        def register(name, ref, line):
            if not name:
                raise self.error(line, "variable without a name")
            if name in self.refs:
                raise self.error(line, f"variable name {name!r} used twice")
            self.refs[name] = ref

        for child in velem:
            if not isinstance(child.tag, str):
                continue
            line = child.sourceline
            if child.tag == "StateVar":
                prev, curr = _attr_name(child, "vnamePrev"), _attr_name(child, "vnameCurr")
                fo = child.get("fullyObs", "false").strip().lower()
                if fo not in ("true", "false"):
                    raise self.error(line, f"fullyObs={fo!r}, expected true or false")
                var = _Var("state", self.read_values(child, "s"), line, observed=fo == "true",
                           prev=prev, curr=curr)
                register(prev, ("state", var, "prev"), line)
                register(curr, ("state", var, "curr"), line)
                self.states.append(var)
            elif child.tag == "ObsVar":
                var = _Var("obs", self.read_values(child, "o"), line,
                           vname=_attr_name(child, "vname"))
                register(var.vname, ("obs", var, ""), line)
                self.obsvars.append(var)
            elif child.tag == "ActionVar":
                var = _Var("action", self.read_values(child, "a"), line,
                           vname=_attr_name(child, "vname"))
                register(var.vname, ("action", var, ""), line)
                self.actions.append(var)
            elif child.tag == "RewardVar":
                var = _Var("reward", ("value",), line, vname=_attr_name(child, "vname"))
                register(var.vname, ("reward", var, ""), line)
                self.rewards.append(var)
            else:
                raise self.error(line, f"unsupported variable element <{child.tag}>")
            var.index = {n: k for k, n in enumerate(var.names)}
        if not self.states:
            raise self.error(velem.sourceline, "no <StateVar>")
        if len(self.actions) != 1:
            raise self.error(velem.sourceline, f"expected one <ActionVar>, got {len(self.actions)}")
        if not self.rewards:
            raise self.error(velem.sourceline, "no <RewardVar>")
        self.action = self.actions[0]
        self.xvars = [v for v in self.states if v.observed]
        self.yvars = [v for v in self.states if not v.observed]
        self.X = math.prod(v.size for v in self.xvars)
        self.Y = math.prod(v.size for v in self.yvars)
        self.S = self.X * self.Y
        # Mixed radix: x over observed vars, y over hidden vars, last variable fastest.
        self.stride = {}
        for group in (self.xvars, self.yvars):
            step = 1
            for v in reversed(group):
                self.stride[id(v)] = step
                step *= v.size

    def digit(self, var, x, y):
        """Value of state variable `var` in joint indices x (observed part), y (hidden part)."""
        joint = x if var.observed else y
        return (joint // self.stride[id(var)]) % var.size

    # ------------------------------------------------------------------ tables
    def read_table(self, elem, section: str) -> _Table:
        """One CondProb (probabilities) or Func (rewards) as a dense table."""
        is_func = section == "reward"
        line = elem.sourceline
        var_el, par_el, param = elem.find("Var"), elem.find("Parent"), elem.find("Parameter")
        if var_el is None:
            raise self.error(line, f"<{elem.tag}> without <Var>")
        if param is None:
            raise self.error(line, f"<{elem.tag}> without <Parameter>")
        var_names = _split_names(_text(var_el), self.refs)
        if len(var_names) != 1:
            raise self.error(var_el.sourceline, f"<Var> must name one variable, got {var_names}")
        vname = var_names[0]
        ref = self.refs.get(vname)
        want = {"belief": "state", "transition": "state", "obs": "obs", "reward": "reward"}[section]
        if ref is None or ref[0] != want:
            raise self.error(var_el.sourceline, f"<Var> {vname!r} is not a declared "
                                                f"{'state' if want == 'state' else want} variable")
        if section == "transition" and ref[2] != "curr":
            raise self.error(var_el.sourceline, f"transition <Var> {vname!r} must be a vnameCurr")
        parents = _split_names(_text(par_el), self.refs) if par_el is not None else []
        if parents == ["null"]:
            parents = []
        pvars = []
        for p in parents:
            pref = self.refs.get(p)
            if pref is None or pref[0] == "reward":
                raise self.error(par_el.sourceline, f"unknown parent {p!r}")
            pvars.append(pref[1])
        if len(set(parents)) != len(parents):
            raise self.error(par_el.sourceline, f"a parent is listed twice in {parents}")
        child = None if is_func else ref[1]
        dims = [v.size for v in pvars] + ([] if is_func else [child.size])
        size = math.prod(dims)
        sparse = size > _SPARSE_CPT and section == "transition"
        if size > _MAX_TABLE and not sparse:
            raise self.error(line, f"table for {vname} over {parents} has {size} entries; too large")
        ptype = param.get("type", "TBL").strip()
        if ptype != "TBL":
            raise self.error(param.sourceline, f"Parameter type {ptype!r} not supported (only TBL)")
        # float32 for the big ones (a flat model's [A, S, S] CPT written as one variable)
        if sparse:
            acc = _SparseCPT(dims)
        else:
            table = np.zeros(dims, dtype=np.float64 if size <= _F64_TABLE else np.float32)
            touched = np.zeros(dims[:len(pvars)], dtype=np.int64)
        axes_vars = pvars + ([] if is_func else [child])
        table_tag = "ValueTable" if is_func else "ProbTable"
        for entry in param:
            if not isinstance(entry.tag, str):
                continue
            if entry.tag != "Entry":
                raise self.error(entry.sourceline, f"unexpected <{entry.tag}> in <Parameter>")
            inst, tbl = entry.find("Instance"), entry.find(table_tag)
            if inst is None:
                raise self.error(entry.sourceline, "<Entry> without <Instance>")
            if tbl is None:
                raise self.error(entry.sourceline, f"<Entry> without <{table_tag}>")
            toks = _text(inst).split()
            if len(toks) != len(dims):
                raise self.error(inst.sourceline,
                                 f"<Instance> has {len(toks)} tokens, expected {len(dims)} "
                                 f"({' '.join(parents + ([] if is_func else [vname]))})")
            index, dash, sliced = [], [], []
            for ax, (tok, var) in enumerate(zip(toks, axes_vars)):
                if tok in ("*", "-"):
                    index.append(slice(None))
                    sliced.append(ax)
                    if tok == "-":
                        dash.append(ax)
                else:
                    k = var.index.get(tok)
                    if k is None:
                        raise self.error(inst.sourceline, f"{tok!r} is not a value of "
                                                          f"{(parents + [vname])[ax]}")
                    index.append(k)
            raw = _text(tbl)
            key = raw.strip().lower()
            if key == "identity" and not is_func:
                last = len(dims) - 1
                if len(dash) != 2 or dash[1] != last or dims[dash[0]] != dims[last]:
                    raise self.error(tbl.sourceline, "'identity' needs exactly two '-', the last "
                                                     "on the variable, over equal sizes")
                if sparse:
                    self.add_sparse(acc, index, dash, None, entry.sourceline, identity=True)
                    continue
                vals = np.eye(dims[last])
            elif key == "uniform" and not is_func:
                vals = np.full([dims[ax] for ax in dash], 1.0 / dims[-1])
            else:
                count = math.prod(dims[ax] for ax in dash)
                vals = None
                if count == 1:          # fast path: one number, the bulk of big files
                    try:
                        v = float(raw)
                    except ValueError:
                        v = math.nan
                    if math.isfinite(v) and (is_func or -0.0 <= v <= 1.0 + ROW_SUM_TOL):
                        vals = np.full([1] * len(dash), v)
                if vals is None:
                    vals = self.numbers(raw, tbl, count, not is_func)
                    vals = vals.reshape([dims[ax] for ax in dash])
            if sparse:
                if not sliced:
                    acc.single(index, float(vals.reshape(-1)[0]), entry.sourceline)
                else:
                    self.add_sparse(acc, index, dash, vals, entry.sourceline)
                continue
            shape = [dims[ax] if ax in dash else 1 for ax in sliced]
            table[tuple(index)] = vals.reshape(shape)
            touched[tuple(index[:len(pvars)])] = entry.sourceline
        if sparse:
            rows, touched = acc.finish()
            return _Table(vname, parents, None, touched, line, rows=rows)
        return _Table(vname, parents, table, touched, line)

    def add_sparse(self, acc, index, dash, vals, line, identity=False):
        try:
            acc.add(index, dash, vals, line, identity=identity)
        except _TooBig as err:
            raise self.error(line, f"entry has too many non-zeros for a sparse table ({err})") \
                from None

    def numbers(self, raw: str, elem, count: int, prob: bool) -> np.ndarray:
        toks = raw.split()
        vals, bad = parse_floats(toks)
        if vals is None:
            line = elem.sourceline + raw[:raw.find(bad)].count("\n")
            raise self.error(line, f"{bad!r} is not a number")
        if vals.size != count:
            raise self.error(elem.sourceline, f"<{elem.tag}> has {vals.size} numbers, expected "
                                              f"{count}")
        if not np.isfinite(vals).all():
            raise self.error(elem.sourceline, f"<{elem.tag}> holds a non-finite value")
        if prob:
            bad = (vals < 0) | (vals > 1.0 + ROW_SUM_TOL)
            if bad.any():
                raise self.error(elem.sourceline,
                                 f"probability {float(vals[bad][0])!r} outside [0, 1]")
        return vals

    def check_rows(self, t: _Table, what: str):
        sums = t.row_sums()
        bad = np.abs(sums - 1.0) > ROW_SUM_TOL
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            where = ", ".join(f"{p}={self.refs[p][1].names[i]}" for p, i in zip(t.parents, idx))
            where = f" at {where}" if where else ""
            line = int(t.touched[idx]) if t.touched.ndim else int(t.touched)
            if line == 0:
                raise self.error(t.line, f"{what} of {t.var}{where}: no <Entry> gives this row")
            raise self.error(line, f"{what} of {t.var}{where}: probabilities sum to "
                                   f"{sums[idx]:.6g}, not 1")

    def tables(self, section_tag, section, elem_tag):
        sec = self.require(self.root, section_tag)
        out = []
        for elem in sec:
            if not isinstance(elem.tag, str):
                continue
            if elem.tag != elem_tag:
                raise self.error(elem.sourceline, f"unexpected <{elem.tag}> in <{section_tag}>")
            out.append(self.read_table(elem, section))
        return sec, out

    # ------------------------------------------------------------------ evaluation helpers
    def config(self, t: _Table, values):
        """Flat row index of t's parent configuration; values(name) gives each parent's value
        array (all broadcastable). Returns the broadcast index array."""
        # idx = sum_p value_p * stride_p (row-major over the parents). Terms of one shape are
        # summed first, so e.g. 13 parents over [1, S] and one over [A, 1] cost one [A, S] add
        # instead of thirteen.
        sizes = [self.refs[p][1].size for p in t.parents]
        strides = [math.prod(sizes[i + 1:]) for i in range(len(sizes))]
        groups = {}
        for p, stride in zip(t.parents, strides):
            v = np.asarray(values(p))
            groups[v.shape] = groups.get(v.shape, 0) + v * stride
        idx = 0
        for shape in sorted(groups, key=math.prod):
            idx = idx + groups[shape]
        return idx

    # ------------------------------------------------------------------ assembly
    def build(self):
        A, S, X, Y = self.action.size, self.S, self.X, self.Y
        s_all = np.arange(S)
        x_all, y_all = s_all // Y, s_all % Y
        prev_vals = {}

        def state_value(var):   # value of var at every flat state [S]
            if id(var) not in prev_vals:
                prev_vals[id(var)] = self.digit(var, x_all, y_all)
            return prev_vals[id(var)]

        # ---- initial belief
        bsec, btabs = self.tables("InitialStateBelief", "belief", "CondProb")
        b0 = np.ones(S)
        seen = {}
        for t in btabs:
            var = self.refs[t.var][1]
            if id(var) in seen:
                raise self.error(t.line, f"second initial belief for {t.var}")
            seen[id(var)] = t
            self.check_rows(t, "initial belief")
            for p in t.parents:
                kind, _, when = self.refs[p]
                if kind != "state":
                    raise self.error(t.line, f"initial belief parent {p!r} is not a state variable")

            def vals(p):
                return state_value(self.refs[p][1])
            flat = t.table.reshape(-1, var.size)
            b0 = b0 * flat[self.config(t, vals) if t.parents else 0, state_value(var)]
        for var in self.states:
            if id(var) not in seen:
                raise self.error(bsec.sourceline, f"no initial belief for state variable {var.prev}")

        # ---- transitions, composed factor by factor
        tsec, ttabs = self.tables("StateTransitionFunction", "transition", "CondProb")
        by_var = {}
        for t in ttabs:
            var = self.refs[t.var][1]
            if id(var) in by_var:
                raise self.error(t.line, f"second transition function for {t.var}")
            by_var[id(var)] = t
            self.check_rows(t, "transition")
        for var in self.states:
            if id(var) not in by_var:
                raise self.error(tsec.sourceline, f"no transition function for {var.curr}")
        order, done = [], set()
        pending = list(self.states)
        while pending:
            progressed = False
            for var in list(pending):
                t = by_var[id(var)]
                deps = [self.refs[p][1] for p in t.parents
                        if self.refs[p][0] == "state" and self.refs[p][2] == "curr"]
                for d in deps:
                    if d is var:
                        raise self.error(t.line, f"{t.var} lists itself as a parent")
                if all(id(d) in done for d in deps):
                    order.append(var)
                    done.add(id(var))
                    pending.remove(var)
                    progressed = True
            if not progressed:
                raise self.error(by_var[id(pending[0])].line,
                                 "cycle among current-time parents of the transition functions")
        for t in ttabs:
            for p in t.parents:
                if self.refs[p][0] == "obs":
                    raise self.error(t.line, f"transition of {t.var} depends on observation {p!r}")

        a_idx = np.arange(A)[:, None, None]
        nx = np.zeros((A, S, 1), dtype=np.int64)
        ny = np.zeros((A, S, 1), dtype=np.int64)
        prob = np.ones((A, S, 1))
        for var in order:
            t = by_var[id(var)]

            def vals(p, nx=nx, ny=ny):
                kind, pv, when = self.refs[p]
                if kind == "action":
                    return a_idx
                if when == "prev":
                    return state_value(pv)[None, :, None]
                return self.digit(pv, nx, ny)
            top, top_p = t.row_nonzeros()                                  # [P, kf]
            kf = top.shape[1]
            cfg = self.config(t, vals) if t.parents else np.zeros((1, 1, 1), np.int64)
            cfg = np.broadcast_to(cfg, prob.shape)
            if prob.size * kf > _MAX_SLOTS:
                raise self.error(t.line, f"joint successor lists grow past {_MAX_SLOTS} slots")
            if kf == 1:         # deterministic factor (most of them): no new slots
                step = self.stride[id(var)] * top[:, 0][cfg]                # [A, S, K]
                if not (top_p[:, 0] == 1.0).all():
                    prob = prob * top_p[:, 0][cfg]
                if var.observed:
                    nx = nx + step
                else:
                    ny = ny + step
                continue
            step = self.stride[id(var)] * top[cfg]                         # [A, S, K, kf]
            prob = (prob[..., None] * top_p[cfg]).reshape(A, S, -1)
            if var.observed:
                nx = (nx[..., None] + step).reshape(A, S, -1)
                ny = np.repeat(ny, kf, axis=-1)
            else:
                ny = (ny[..., None] + step).reshape(A, S, -1)
                nx = np.repeat(nx, kf, axis=-1)
        prob, nx, ny = compact_slots(prob, nx, ny)
        pad = prob <= 0     # padding slots point at (x, y) itself
        nx = np.where(pad, x_all[None, :, None], nx)
        ny = np.where(pad, y_all[None, :, None], ny)

        # ---- observations p(o | a, x', y')
        if self.obsvars:
            osec, otabs = self.tables("ObsFunction", "obs", "CondProb")
            by_obs = {}
            for t in otabs:
                var = self.refs[t.var][1]
                if id(var) in by_obs:
                    raise self.error(t.line, f"second observation function for {t.var}")
                by_obs[id(var)] = t
                for p in t.parents:
                    kind, _, when = self.refs[p]
                    if kind == "obs" or (kind == "state" and when == "prev"):
                        raise self.error(t.line, f"observation {t.var} may depend only on the "
                                                 f"action and current state variables, not {p!r}")
                self.check_rows(t, "observation")
            observation = np.ones((A, S, 1))
            for var in self.obsvars:
                t = by_obs.get(id(var))
                if t is None:
                    raise self.error(osec.sourceline, f"no observation function for {var.vname}")

                def vals(p):
                    kind, pv, _ = self.refs[p]
                    return np.arange(A)[:, None] if kind == "action" else state_value(pv)[None, :]
                cfg = self.config(t, vals) if t.parents else np.zeros((1, 1), np.int64)
                cfg = np.broadcast_to(cfg, (A, S))
                part = t.table.reshape(-1, var.size)[cfg]                    # [A, S, |o|]
                observation = (observation[..., :, None] * part[..., None, :]).reshape(A, S, -1)
            obs_names = _joint_names([v.names for v in self.obsvars])
        else:
            observation = np.ones((A, S, 1))
            obs_names = ("none",)

        # ---- rewards
        rsec, rtabs = self.tables("RewardFunction", "reward", "Func")
        if not rtabs:
            raise self.error(rsec.sourceline, "no <Func> in <RewardFunction>")
        reward = np.zeros((A, S))
        for t in rtabs:
            kinds = [self.refs[p] for p in t.parents]
            needs_next = any(k == "state" and w == "curr" for k, _, w in kinds)
            needs_obs = [pv for k, pv, _ in kinds if k == "obs"]
            flat = t.table.reshape(-1)
            if not needs_next and not needs_obs:
                def vals(p):
                    kind, pv, _ = self.refs[p]
                    return np.arange(A)[:, None] if kind == "action" else state_value(pv)[None, :]
                cfg = self.config(t, vals) if t.parents else np.zeros((1, 1), np.int64)
                reward = reward + flat[np.broadcast_to(cfg, (A, S))]
                continue
            # Expectation over successor slots (and observations) of R(a, s, s' [, o]).
            n_obs = observation.shape[-1]
            o_all = np.arange(n_obs)
            obs_strides, step = {}, 1
            for v in reversed(self.obsvars):
                obs_strides[id(v)] = step
                step *= v.size

            def vals(p):
                kind, pv, when = self.refs[p]
                if kind == "action":
                    return np.arange(A)[:, None, None, None]
                if kind == "obs":
                    return ((o_all // obs_strides[id(pv)]) % pv.size)[None, None, None, :]
                if when == "prev":
                    return state_value(pv)[None, :, None, None]
                return self.digit(pv, nx, ny)[..., None]
            cfg = self.config(t, vals)
            r = flat[cfg]                                                     # [A, S, K|1, O|1]
            o_next = (observation[np.arange(A)[:, None, None], nx * Y + ny]    # [A, S, K, O]
                      if needs_obs else None)
            reward = reward + expected_reward(r, prob, o_next)

        # ---- the model
        x_names = _joint_names([v.names for v in self.xvars]) if self.xvars else ()
        y_names = _joint_names([v.names for v in self.yvars]) if self.yvars else ()
        K = prob.shape[-1]
        try:
            check_reward_range(reward)
            if not self.xvars:
                return make_pomdp(
                    next_state=ny, next_prob=prob, observation=observation, reward=reward,
                    discount=self.discount, initial_belief=b0, action_names=self.action.names,
                    observation_names=obs_names, state_names=y_names, source=self.path)
            b0 = b0.reshape(X, Y)
            initial_x = b0.sum(-1)
            initial_y = np.where(initial_x[:, None] > 0,
                                 b0 / np.maximum(initial_x, 1e-300)[:, None], 1.0 / Y)
            return make_momdp(
                nx.reshape(A, X, Y, K), ny.reshape(A, X, Y, K), prob.reshape(A, X, Y, K),
                observation.reshape(A, X, Y, -1), reward.reshape(A, X, Y), initial_x, initial_y,
                self.discount, action_names=self.action.names, observation_names=obs_names,
                x_names=x_names, y_names=y_names, source=self.path)
        except ModelError as err:
            def line(tag):
                return int(self.sections.get(tag, self.root).sourceline or 0)
            lines = {"observation": line("ObsFunction"), "reward": line("RewardFunction"),
                     "discount": line("Discount"), "transition": line("StateTransitionFunction")}
            for name in ("initial_x", "initial_y", "initial_belief"):
                lines[name] = line("InitialStateBelief")
            raise self.error(model_error_line(err, lines, line("StateTransitionFunction")),
                             err.detail) from None


def _attr_name(elem, key) -> str:
    """A variable name attribute, taken whole (SARSOP keeps `vname="reward rover"` as one name);
    runs of whitespace count as one space."""
    return " ".join(elem.get(key, "").split())


def _split_names(text: str, known) -> list:
    """Whitespace-separated variable names, where a declared name may itself hold spaces
    ("reward rover"): at each position the longest run of tokens that is a declared name wins,
    else the single token."""
    toks = text.split()
    out, i = [], 0
    while i < len(toks):
        j = len(toks)
        while j > i + 1 and " ".join(toks[i:j]) not in known:
            j -= 1
        out.append(" ".join(toks[i:j]))
        i = j
    return out


def _row_nonzeros(flat):
    """Non-zeros of each row of [P, n]: (values [P, k] int64, probs [P, k]), k = max row count,
    padding with value 0 and probability 0."""
    rows, cols = np.nonzero(flat)
    top, top_p, _ = pack_rows(rows, cols, np.asarray(flat[rows, cols], np.float64), flat.shape[0])
    return np.maximum(top, 0), top_p


def _joint_names(name_lists) -> tuple:
    if len(name_lists) == 1:
        return tuple(name_lists[0])
    out = [""]
    for names in name_lists:
        out = [f"{a}_{b}" if a else b for a in out for b in names]
    return tuple(out)


def read_pomdpx(path):
    """Read a POMDPX file: a MOMDP if some state variable is fully observed, else a POMDP."""
    return _Pomdpx(os.fspath(path)).parse()


# ---------------------------------------------------------------------------------------------
# Writer

_TOKEN = re.compile(r"^[^\s<>&\"'*-][^\s<>&\"']*$|^[^\s<>&\"'*-]$")


def _value_names(names, count, prefix):
    names = tuple(names)
    ok = (len(names) == count and len(set(names)) == count
          and all(isinstance(n, str) and _TOKEN.match(n) for n in names))
    return names if ok else tuple(f"{prefix}{k}" for k in range(count))


def _enum(names) -> str:
    return "<ValueEnum>" + " ".join(names) + "</ValueEnum>"


def write_pomdpx(model, path) -> None:
    """Write a MOMDP (one fully observed variable x, one hidden y) or a POMDP (one hidden
    variable) as POMDPX with TBL entries, readable by read_pomdpx and by SARSOP."""
    momdp = isinstance(model, MOMDP)
    if not momdp and not isinstance(model, POMDP):
        raise TypeError(f"write_pomdpx needs a POMDP or MOMDP, got {type(model).__name__}")
    # One POMDP -> MOMDP conversion (model.as_momdp): a flat POMDP is X = 1, Y = S.
    m = as_momdp(model)
    nx, ny = np.asarray(m.next_x), np.asarray(m.next_y)
    p = np.asarray(m.next_prob, dtype=np.float64)
    obs = np.asarray(m.observation, dtype=np.float64)
    rew = np.asarray(m.reward, dtype=np.float64)
    ix, iy = np.asarray(m.initial_x, np.float64), np.asarray(m.initial_y, np.float64)
    xn, yn = (model.x_names, model.y_names) if momdp else ((), model.state_names)
    A, X, Y, K = p.shape
    O = obs.shape[-1]
    an = _value_names(model.action_names, A, "a")
    on = _value_names(model.observation_names, O, "o")
    xn = _value_names(xn, X, "x")
    yn = _value_names(yn, Y, "y")
    out = ['<?xml version="1.0" encoding="ISO-8859-1"?>',
           '<pomdpx version="1.0" id="avr" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
           'xsi:noNamespaceSchemaLocation="pomdpx.xsd">',
           "<Description>written by avr.pomdp.io</Description>",
           f"<Discount>{format_float(model.discount)}</Discount>",
           "<Variable>"]
    if momdp:
        out.append(f'<StateVar vnamePrev="x_0" vnameCurr="x_1" fullyObs="true">{_enum(xn)}'
                   "</StateVar>")
    out += [f'<StateVar vnamePrev="y_0" vnameCurr="y_1" fullyObs="false">{_enum(yn)}</StateVar>',
            f'<ObsVar vname="obs">{_enum(on)}</ObsVar>',
            f'<ActionVar vname="action">{_enum(an)}</ActionVar>',
            '<RewardVar vname="reward"/>', "</Variable>"]

    def entry(inst, table, tag="ProbTable"):
        out.append(f"<Entry><Instance>{inst}</Instance><{tag}>{table}</{tag}></Entry>")

    def cond(var, parents, body):
        out.append(f"<CondProb><Var>{var}</Var><Parent>{parents}</Parent><Parameter type=\"TBL\">")
        body()
        out.append("</Parameter></CondProb>")

    # ---- initial belief
    out.append("<InitialStateBelief>")
    if momdp:
        cond("x_0", "null", lambda: entry("-", " ".join(float_formatter(ix))))
    live = ix > 0
    if not momdp or np.allclose(iy[live], iy[live][0], atol=1e-7):
        row = iy[np.argmax(live)]
        cond("y_0", "null", lambda: entry("-", " ".join(float_formatter(row))))
    else:
        def body():
            for xi in range(X):
                row = iy[xi] if iy[xi].sum() > 0 else np.full(Y, 1.0 / Y)
                entry(f"{xn[xi]} -", " ".join(float_formatter(row)))
        cond("y_0", "x_0", body)
    out.append("</InitialStateBelief>")

    # ---- transitions: joint slots -> marginal p(x' | a, x, y) and conditional p(y' | ..., x')
    out.append("<StateTransitionFunction>")
    live = p > 0
    ai, xi, yi, _ = np.nonzero(live)
    pv, nxv, nyv = p[live], nx[live], ny[live]
    # merge duplicate (a, x, y, x', y') slots
    jkey = (((ai * X + xi) * Y + yi) * X + nxv) * Y + nyv
    uk, inv = np.unique(jkey, return_inverse=True)
    pj = np.bincount(inv, weights=pv)
    rest, y1 = np.divmod(uk, Y)
    rest, x1 = np.divmod(rest, X)
    rest, y0 = np.divmod(rest, Y)
    a0, x0 = np.divmod(rest, X)
    row_axy = (a0 * X + x0) * Y + y0
    # p(x' | a, x, y)
    xkey = row_axy * X + x1
    ux, xinv = np.unique(xkey, return_inverse=True)
    px = np.bincount(xinv, weights=pj)
    if momdp:
        # x' independent of y for a given (a, x)? Then write `a x * x'` entries only once.
        ra, rr = np.divmod(ux // X, X * Y)
        rx, ry = np.divmod(rr, Y)
        rxp = ux % X
        k0 = (ra * X + rx) * X + rxp                 # (a, x, x') of each entry
        base = ry == 0
        bk, bp = k0[base], px[base]                  # sorted: ux is sorted by (a, x, y, x')
        pos = np.minimum(np.searchsorted(bk, k0), max(bk.size - 1, 0))
        match = (bk[pos] == k0) & (np.abs(bp[pos] - px) <= 1e-9)
        ax = ra * X + rx
        mismatch = np.bincount(ax[~match], minlength=A * X) > 0
        y_free = (~mismatch) & (np.bincount(ax, minlength=A * X)
                                == np.bincount(ax[base], minlength=A * X) * Y)

        def body_x():
            vals = float_formatter(px)
            for k in range(ux.size):
                a_, x_, y_, x1_ = int(ra[k]), int(rx[k]), int(ry[k]), int(rxp[k])
                if y_free[a_ * X + x_]:
                    if y_ == 0:
                        entry(f"{an[a_]} {xn[x_]} * {xn[x1_]}", vals[k])
                else:
                    entry(f"{an[a_]} {xn[x_]} {yn[y_]} {xn[x1_]}", vals[k])
        cond("x_1", "action x_0 y_0", body_x)
    # p(y' | a, x, y, x') = p(x', y' | a, x, y) / p(x' | a, x, y); y' is conditioned on x' only
    # where some (a, x, y) can reach two x' values.
    py = pj / px[xinv]
    cond_on_x1 = momdp and bool((np.bincount(ux // X, minlength=A * X * Y) > 1).any())
    rowkey = xkey if cond_on_x1 else row_axy     # one conditional row per key
    n_in_row = np.bincount(np.unique(rowkey, return_inverse=True)[1])
    _, row_id = np.unique(rowkey, return_inverse=True)
    diag_entry = (y1 == y0) & (np.abs(py - 1.0) <= 1e-7) & (n_in_row[row_id] == 1)
    parents_y = ("action x_0 y_0 x_1" if cond_on_x1 else
                 "action x_0 y_0" if momdp else "action y_0")

    def body_y():
        # Default y' = y everywhere (this also covers (a, x, y, x') rows no transition reaches,
        # which SARSOP still wants specified); rows that differ override it entry by entry.
        entry("* * - * -" if cond_on_x1 else "* * - -" if momdp else "* - -", "identity")
        vals = float_formatter(py)
        has_diag = set()
        for k in np.flatnonzero(~diag_entry):
            a_, x_, y_, x1_, y1_ = int(a0[k]), int(x0[k]), int(y0[k]), int(x1[k]), int(y1[k])
            head = f"{an[a_]} {xn[x_]} {yn[y_]}" if momdp else f"{an[a_]} {yn[y_]}"
            tail = f" {xn[x1_]}" if cond_on_x1 else ""
            entry(f"{head}{tail} {yn[y1_]}", vals[k])
            if y1_ == y_:
                has_diag.add(int(rowkey[k]))
        for k in np.flatnonzero(~diag_entry):     # zero the default diagonal where needed
            rk = int(rowkey[k])
            if rk in has_diag:
                continue
            has_diag.add(rk)
            a_, x_, y_, x1_ = int(a0[k]), int(x0[k]), int(y0[k]), int(x1[k])
            head = f"{an[a_]} {xn[x_]} {yn[y_]}" if momdp else f"{an[a_]} {yn[y_]}"
            tail = f" {xn[x1_]}" if cond_on_x1 else ""
            entry(f"{head}{tail} {yn[y_]}", "0.0")
    cond("y_1", parents_y, body_y)
    out.append("</StateTransitionFunction>")

    # ---- observations p(o | a, x', y')
    out.append("<ObsFunction>")
    osum = obs.sum(-1)
    obs_w = np.where(osum[..., None] > 0, obs, 1.0 / O)   # SARSOP wants every row given

    def body_o():
        for a_ in range(A):
            for x_ in range(X):
                block = obs_w[a_, x_]                       # [Y, O]
                xs = f" {xn[x_]}" if momdp else ""
                if np.all(np.abs(block - block[:1]) <= 1e-9):
                    entry(f"{an[a_]}{xs} * -", " ".join(float_formatter(block[0])))
                else:
                    entry(f"{an[a_]}{xs} - -", " ".join(float_formatter(block)))
    out.append(f"<CondProb><Var>obs</Var><Parent>{'action x_1 y_1' if momdp else 'action y_1'}"
               "</Parent><Parameter type=\"TBL\">")
    body_o()
    out.append("</Parameter></CondProb></ObsFunction>")

    # ---- rewards R(a, x, y)
    out.append("<RewardFunction><Func><Var>reward</Var>"
               f"<Parent>{'action x_0 y_0' if momdp else 'action y_0'}</Parent>"
               "<Parameter type=\"TBL\">")
    for a_ in range(A):
        for x_ in range(X):
            row = rew[a_, x_]
            xs = f" {xn[x_]}" if momdp else ""
            if np.all(row == row[0]):
                if row[0] != 0:
                    entry(f"{an[a_]}{xs} *", format_float(row[0]), "ValueTable")
            else:
                entry(f"{an[a_]}{xs} -", " ".join(float_formatter(row)), "ValueTable")
    out.append("</Parameter></Func></RewardFunction>")
    out.append("</pomdpx>")
    with open(path, "w", encoding="latin-1") as fh:
        fh.write("\n".join(out) + "\n")
