"""Cache keys of the perception stages: a hash of a stage's inputs and of the source of the
avr.aor modules it runs (a code change invalidates the cached stage). Knows no stage."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

# Modules whose source enters the perception cache keys, in data-flow order.
PERCEPTION_MODULES = ("objects", "geometry", "sensor", "segmentation", "fpfh", "vocab_tree",
                      "viewgrid", "features", "classifier", "cache")


def source_digest(modules=PERCEPTION_MODULES) -> str:
    """sha256 of the source files of avr.aor modules (cache invalidation on code change)."""
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for m in modules:
        h.update((here / f"{m}.py").read_bytes())
    return h.hexdigest()


def cache_key(stage: str, inputs: dict, modules=PERCEPTION_MODULES) -> str:
    """Short hash of a stage's inputs (JSON-able) and the perception sources."""
    text = json.dumps({"stage": stage, "inputs": inputs, "source": source_digest(modules)},
                      sort_keys=True, default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def json_default(obj):
    """json.dumps default for cache keys and metadata: dataclasses, arrays, NumPy scalars."""
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cache key: cannot encode {type(obj).__name__}")


def progress_bar(total: int, desc: str, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, mininterval=2.0, file=sys.stderr)
