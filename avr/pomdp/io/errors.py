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


def format_float(value) -> str:
    """Shortest text that reads back to the same float32, always with a '.' (Cassandra's lexer
    wants one digit each side of the decimal point, and SARSOP's reads it with atof)."""
    import numpy as np
    text = np.format_float_positional(np.float32(value), unique=True, trim="0")
    return "0.0" if text in ("-0.0",) else text


def float_formatter(values):
    """Format many floats fast: the distinct values are formatted once. Returns a list of str."""
    import numpy as np
    values = np.asarray(values, dtype=np.float32).ravel()
    uniq, inverse = np.unique(values, return_inverse=True)
    texts = np.array([format_float(v) for v in uniq], dtype=object)
    return texts[inverse].tolist()
