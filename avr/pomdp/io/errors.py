"""The one error type of the readers: a one-line "FILE:LINE: message"."""
from __future__ import annotations

import os


class ParseError(ValueError):
    """A malformed model or policy file. `str(err)` is one line, "path:LINE: message"."""

    def __init__(self, path, line: int, message: str):
        self.path = os.fspath(path)
        self.line = int(line)
        # One line whatever the message held: callers grep and editors jump on "path:line:".
        self.message = " ".join(str(message).split())
        super().__init__(f"{self.path}:{self.line}: {self.message}")


def is_float(tok: str) -> bool:
    """Whether `tok` reads as a Python float."""
    try:
        float(tok)
        return True
    except ValueError:
        return False


def format_float(value) -> str:
    """Shortest text that reads back to the same float32, always with a '.' (Cassandra's lexer
    wants one digit each side of the decimal point, and SARSOP's reads it with atof)."""
    import numpy as np
    text = np.format_float_positional(np.float32(value), unique=True, trim="0")
    return "0.0" if text in ("-0.0",) else text


_SHORTEST_LIMIT = 50_000


def _g9(value: float) -> str:
    """'%.9g' (enough digits to read back the same float32) with a '.' always present."""
    text = f"{value:.9g}"
    if "." in text or "n" in text:        # nan / inf are caught by the model checks
        return text
    mant, e, exp = text.partition("e")
    return f"{mant}.0{e}{exp}"


def float_formatter(values):
    """Format many floats fast: each distinct value is formatted once, as its shortest float32
    text when there are few distinct values (model files), else with 9 significant digits
    (alpha vectors: millions of distinct values; ~0.6 us each instead of ~3). Returns list of
    str; every one reads back to the same float32 and holds a '.'."""
    import numpy as np
    values = np.asarray(values, dtype=np.float32).ravel()
    uniq, inverse = np.unique(values, return_inverse=True)
    if uniq.size <= _SHORTEST_LIMIT:
        texts = [format_float(v) for v in uniq]
    else:
        texts = [_g9(v) for v in uniq.astype(np.float64).tolist()]
    texts = np.array(texts, dtype=object)
    return texts[inverse].tolist()
