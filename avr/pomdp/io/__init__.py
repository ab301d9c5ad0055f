"""File formats: Cassandra `.pomdp`, APPL `.pomdpx`, SARSOP `.policy` (see docs/formats.md).

    load_model(path)           Cassandra -> POMDP; POMDPX -> MOMDP if a state variable is fully
                               observed, else POMDP (format told by content, not by name)
    model_format(path)         ".pomdp" / ".pomdpx" by content (ParseError for anything else)
    save_model(model, path)    by extension (.pomdp writes a MOMDP flat via to_flat)
    convert(in_path, out_path) load_model + save_model
    read_policy / write_policy SARSOP alpha-vector policies <-> AlphaVectors
    ParseError                 ValueError whose str is one line "FILE:LINE: message"
"""
from __future__ import annotations

import os

from avr.pomdp.io.cassandra import read_pomdp, write_pomdp
from avr.pomdp.io.common import discount_line, sniff_format
from avr.pomdp.io.errors import ParseError
from avr.pomdp.io.policy_xml import read_policy, write_policy
from avr.pomdp.io.pomdpx import read_pomdpx, write_pomdpx

__all__ = ["ParseError", "convert", "discount_line", "load_model", "model_format", "read_policy",
           "read_pomdp", "read_pomdpx", "save_model", "write_policy", "write_pomdp", "write_pomdpx"]


def _kind(path) -> str:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".pomdp", ".pomdpx"):
        raise ValueError(f"{os.fspath(path)}: unknown model extension {ext!r} "
                         "(expected .pomdp or .pomdpx)")
    return ext


def model_format(path) -> str:
    """".pomdpx" or ".pomdp" by the file's content (XML or Cassandra statements), whatever its
    name says, as SARSOP decides. Raises ParseError for an empty file or other content."""
    return sniff_format(path)


def load_model(path):
    """Read a Cassandra (-> POMDP) or POMDPX (-> MOMDP/POMDP) file, the format told by content.
    Raises ParseError."""
    return read_pomdp(path) if sniff_format(path) == ".pomdp" else read_pomdpx(path)


def save_model(model, path) -> None:
    """Write `model` as .pomdp (flat, via to_flat for a MOMDP) or .pomdpx (by extension)."""
    if _kind(path) == ".pomdp":
        write_pomdp(model, path)
    else:
        write_pomdpx(model, path)


def convert(in_path, out_path):
    """Convert between .pomdp and .pomdpx (or rewrite canonically). Returns the loaded model."""
    model = load_model(in_path)
    save_model(model, out_path)
    return model
