"""The zoo model standing in for each file of the shared benchmark set (../shared/benchmarks).

`benchmark(name)` returns the model; `write_benchmark(name, directory)` writes it under the same
file name with avr.pomdp.io's writer, so tests that read the shared files run without them.
docs/testing.md lists how closely each generator matches its file.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from avr.problems.classic import tiger
from avr.problems.maze import hallway
from avr.problems.rocksample import rocksample, rocksample_momdp
from avr.problems.tag import tag, tag_momdp

_FIXED = {
    "Tiger.pomdp": tiger, "Tiger.pomdpx": tiger,
    "Hallway.pomdp": lambda: hallway(1), "Hallway.pomdpx": lambda: hallway(1),
    "Hallway2.pomdp": lambda: hallway(2), "Hallway2.pomdpx": lambda: hallway(2),
    "TagAvoid.pomdp": tag, "TagAvoid.pomdpx": tag_momdp,
}
_ROCKSAMPLE = re.compile(r"^RockSample_(\d+)_(\d+)\.(pomdpx?)$")

# The files of ../shared/benchmarks (README.md), all of which the zoo can stand in for.
BENCHMARK_FILES = tuple(sorted(_FIXED)) + (
    "RockSample_4_4.pomdp", "RockSample_5_5.pomdp", "RockSample_5_7.pomdp",
    "RockSample_7_8.pomdp", "RockSample_7_8.pomdpx", "RockSample_11_11.pomdpx")


def benchmark(name: str):
    """Zoo model for a benchmark file name (e.g. "RockSample_4_4.pomdp"). KeyError if none.

    RockSample_n_k.pomdp is the flat zmdp form, RockSample_n_k.pomdpx the MOMDP APPL form.
    """
    if name in _FIXED:
        return _FIXED[name]()
    m = _ROCKSAMPLE.match(name)
    if m:
        n, k, ext = int(m.group(1)), int(m.group(2)), m.group(3)
        return rocksample(n, k) if ext == "pomdp" else rocksample_momdp(n, k)
    raise KeyError(f"the problem zoo has no stand-in for {name!r} "
                   f"(it has {', '.join(BENCHMARK_FILES)})")


def write_benchmark(name: str, directory) -> Path:
    """Write benchmark(name) to directory/name (skipped if present) and return the path."""
    from avr.pomdp.io import save_model
    path = Path(directory) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        tmp = path.with_name(f".{name}.{os.getpid()}.tmp{path.suffix}")
        save_model(benchmark(name), tmp)
        os.replace(tmp, path)
    return path
