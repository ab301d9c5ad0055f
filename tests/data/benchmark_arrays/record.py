"""Record the model arrays of the shared benchmark files that tests/test_problems.py compares the
problem zoo with, so that a clone without ../shared runs the same comparisons.

    AVR_BENCHMARKS=/path/to/benchmarks .venv/bin/python tests/data/benchmark_arrays/record.py [NAME ...]

Each file NAME becomes NAME.npz here: every array leaf of `avr.pomdp.io.load_model(file)` as the
reader returns it (float32 / int32, so nothing is rounded), the name tuples, the model's class,
and `file_sha256`, the SHA-256 of the file's bytes. manifest.json beside them holds, per file,
that digest and `arrays_sha256` (`arrays_digest` of the recorded arrays). With the shared files
present, tests/test_problems.py checks the file's bytes against `file_sha256` and the recorded
arrays against a fresh parse; without them, the recorded arrays against the manifest.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
FILES = ("Tiger.pomdp", "Tiger.pomdpx", "RockSample_4_4.pomdp", "RockSample_5_5.pomdp",
         "RockSample_5_7.pomdp", "RockSample_7_8.pomdpx", "RockSample_7_8.pomdp",
         "RockSample_11_11.pomdpx", "TagAvoid.pomdpx", "TagAvoid.pomdp")
NAME_FIELDS = ("action_names", "observation_names", "state_names", "x_names", "y_names")


def model_arrays(model) -> dict:
    """{field: np.ndarray} of a POMDP / MOMDP: its leaves, and its name tuples as str arrays."""
    out = {"kind": np.array(type(model).__name__)}
    for f in fields(model):
        value = getattr(model, f.name)
        if f.name in NAME_FIELDS:
            out[f.name] = np.array(value, dtype=str)
        else:
            out[f.name] = np.asarray(value)
    return out


def arrays_digest(arrays) -> str:
    """SHA-256 over every (key, dtype, shape, bytes) but `file_sha256`, keys sorted."""
    h = hashlib.sha256()
    for key in sorted(k for k in arrays if k != "file_sha256"):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def record(name: str, benchmarks: Path) -> Path:
    from avr.pomdp.io import load_model
    path = benchmarks / name
    arrays = model_arrays(load_model(path))
    arrays["file_sha256"] = np.array(file_sha256(path))
    out = HERE / f"{name}.npz"
    np.savez_compressed(out, **arrays)
    manifest_path = HERE / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    manifest[name] = {"file_sha256": str(arrays["file_sha256"]),
                      "arrays_sha256": arrays_digest(dict(np.load(out)))}
    manifest_path.write_text(json.dumps(dict(sorted(manifest.items())), indent=1) + "\n")
    return out


def main(argv=None) -> int:
    sys.path.insert(0, str(REPO))
    benchmarks = Path(os.environ.get("AVR_BENCHMARKS") or REPO.parent / "shared" / "benchmarks")
    for name in (argv or FILES):
        out = record(name, benchmarks)
        print(f"{name}: {out.stat().st_size:,} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
