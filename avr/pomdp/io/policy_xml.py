"""SARSOP's `.policy` XML (AlphaVectorPolicy / AlphaPlanePoolSet::writeToFile): read and write.

    <?xml version="1.0" encoding="ISO-8859-1"?>
    <Policy version="0.1" type="value" model="..." xmlns:xsi="..." xsi:noNamespaceSchemaLocation="policyx.xsd">
    <AlphaVector vectorLength="Y" numObsValue="X" numVectors="N">
    <Vector action="a" obsValue="x">v1 v2 ... </Vector>
    ...
    </AlphaVector> </Policy>

`obsValue` is the fully observed value x the vector belongs to (0 for a flat POMDP) and
`vectorLength` is Y. On read `<SparseVector action=.. obsValue=..><Entry>i v</Entry>...` is
accepted too (missing entries are 0). The writer emits SARSOP's own layout, one vector a line,
grouped by obsValue, so `pomdpsim --policy-file` loads it.
"""
from __future__ import annotations

import os

import numpy as np

from avr.pomdp.io.common import FLOAT32_MAX
from avr.pomdp.io.errors import ParseError, is_float as _is_float, float_formatter
from avr.pomdp.model import AlphaVectors, MOMDP, POMDP

_XSI = "http://www.w3.org/2001/XMLSchema-instance"


def _int_attr(path, elem, name):
    raw = elem.get(name)
    if raw is None:
        raise ParseError(path, elem.sourceline, f"<{elem.tag}> has no {name}= attribute")
    try:
        val = int(raw.strip())
    except ValueError:
        raise ParseError(path, elem.sourceline, f"{name}={raw!r} is not an integer") from None
    if val < 0:
        raise ParseError(path, elem.sourceline, f"{name}={val} is negative")
    return val


def read_policy(path) -> AlphaVectors:
    """Read a SARSOP .policy file into AlphaVectors (values [N, Y], action [N], x [N])."""
    from lxml import etree
    path = os.fspath(path)
    try:
        root = etree.parse(path, etree.XMLParser(huge_tree=True, remove_comments=True,
                                                 resolve_entities=False)).getroot()
    except etree.XMLSyntaxError as err:
        raise ParseError(path, err.lineno or 0, f"broken XML: {err.msg}") from None
    except OSError as err:
        raise ParseError(path, 0, f"cannot read: {err}") from None
    if root.tag != "Policy":
        raise ParseError(path, root.sourceline, f"root element is <{root.tag}>, expected <Policy>")
    ptype = root.get("type", "value")
    if ptype != "value":
        raise ParseError(path, root.sourceline, f"policy type {ptype!r}; only 'value' is supported")
    block = root.find("AlphaVector")
    if block is None:
        raise ParseError(path, root.sourceline, "missing <AlphaVector>")
    length = _int_attr(path, block, "vectorLength")
    if length < 1:
        raise ParseError(path, block.sourceline, "vectorLength must be at least 1")
    num_x = _int_attr(path, block, "numObsValue") if block.get("numObsValue") is not None else None
    values, actions, xs = [], [], []
    for vec in block:
        if not isinstance(vec.tag, str):
            continue
        if vec.tag not in ("Vector", "SparseVector"):
            raise ParseError(path, vec.sourceline, f"unexpected <{vec.tag}> in <AlphaVector>")
        a, x = _int_attr(path, vec, "action"), _int_attr(path, vec, "obsValue")
        if num_x is not None and x >= num_x:
            raise ParseError(path, vec.sourceline, f"obsValue={x} but numObsValue={num_x}")
        if vec.tag == "Vector":
            text = vec.text or ""
            try:
                row = np.array(text.split(), dtype=np.float64)
            except ValueError:
                bad = next(t for t in text.split() if not _is_float(t))
                raise ParseError(path, vec.sourceline, f"{bad!r} is not a number") from None
            if row.size != length:
                raise ParseError(path, vec.sourceline,
                                 f"vector has {row.size} values, vectorLength is {length}")
        else:
            row = np.zeros(length)
            for ent in vec:
                if not isinstance(ent.tag, str):
                    continue
                if ent.tag != "Entry":
                    raise ParseError(path, ent.sourceline, f"unexpected <{ent.tag}> in "
                                                           "<SparseVector>")
                toks = (ent.text or "").split()
                if len(toks) != 2 or not (toks[0].isascii() and toks[0].isdigit()) \
                        or not _is_float(toks[1]):
                    raise ParseError(path, ent.sourceline,
                                     f"<Entry> must hold 'index value', got {ent.text!r}")
                i = int(toks[0])
                if i >= length:
                    raise ParseError(path, ent.sourceline, f"entry index {i} >= vectorLength "
                                                           f"{length}")
                row[i] = float(toks[1])
        if not np.isfinite(row).all():
            raise ParseError(path, vec.sourceline, "vector holds a non-finite value")
        if (np.abs(row) > FLOAT32_MAX).any():
            big = float(row[np.argmax(np.abs(row))])
            raise ParseError(path, vec.sourceline, f"value {big!r} does not fit float32 "
                                                   f"(|v| <= {FLOAT32_MAX:.4g})")
        values.append(row)
        actions.append(a)
        xs.append(x)
    if not values:
        raise ParseError(path, block.sourceline, "no <Vector> in <AlphaVector>")
    declared = block.get("numVectors")
    if declared is not None and _int_attr(path, block, "numVectors") != len(values):
        raise ParseError(path, block.sourceline,
                         f"numVectors={declared} but the file holds {len(values)} vectors")
    return AlphaVectors(values=np.asarray(values, dtype=np.float32),
                        action=np.asarray(actions, dtype=np.int32),
                        x=np.asarray(xs, dtype=np.int32))


def write_policy(alphas: AlphaVectors, path, model=None, *, model_name: str | None = None) -> None:
    """Write AlphaVectors as a SARSOP .policy file.

    `model` (a POMDP/MOMDP) is checked against the vectors (vector length Y, x < X, action < A)
    and sets numObsValue = X; a str `model` is taken as the model name. `model_name` fills the
    model= attribute (SARSOP writes the problem file name there).
    """
    values = np.asarray(alphas.values, dtype=np.float64)
    action = np.asarray(alphas.action, dtype=np.int64)
    x = np.asarray(alphas.x, dtype=np.int64)
    if values.ndim != 2 or action.shape != (values.shape[0],) or x.shape != action.shape:
        raise ValueError(f"alpha vectors must be values [N, Y], action [N], x [N]; got "
                         f"{values.shape}, {action.shape}, {x.shape}")
    if isinstance(model, (str, os.PathLike)):
        model_name, model = model_name or os.fspath(model), None
    num_x = int(x.max(initial=0)) + 1
    if model is not None:
        if isinstance(model, POMDP):
            ny, nx, na = model.num_states, 1, model.num_actions
        elif isinstance(model, MOMDP):
            ny, nx, na = model.num_y, model.num_x, model.num_actions
        else:
            raise TypeError(f"model must be a POMDP, MOMDP or name, got {type(model).__name__}")
        if values.shape[1] != ny:
            raise ValueError(f"alpha vectors have length {values.shape[1]}, the model has Y={ny}")
        if (x >= nx).any() or (action >= na).any() or (x < 0).any() or (action < 0).any():
            raise ValueError(f"alpha vector x/action out of range for X={nx}, A={na}")
        num_x = nx
    name = model_name or "model"
    for bad, sub in (("&", "&amp;"), ('"', "&quot;"), ("<", "&lt;")):
        name = name.replace(bad, sub)
    order = np.argsort(x, kind="stable")   # SARSOP writes the vectors grouped by obsValue
    lines = ['<?xml version="1.0" encoding="ISO-8859-1"?>',
             f'<Policy version="0.1" type="value" model="{name}" xmlns:xsi="{_XSI}" '
             'xsi:noNamespaceSchemaLocation="policyx.xsd">',
             f'<AlphaVector vectorLength="{values.shape[1]}" numObsValue="{num_x}" '
             f'numVectors="{values.shape[0]}">']
    texts = float_formatter(values[order])
    n = values.shape[1]
    for k, i in enumerate(order.tolist()):
        row = " ".join(texts[k * n:(k + 1) * n])
        lines.append(f'<Vector action="{action[i]}" obsValue="{x[i]}">{row} </Vector>')
    lines.append("</AlphaVector> </Policy>")
    with open(path, "w", encoding="latin-1") as fh:
        fh.write("\n".join(lines) + "\n")
