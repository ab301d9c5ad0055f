"""Sweep planning, chunked batched execution with a checksummed manifest, and sharding.

    spec = load_spec("configs/sweeps/smoke.yaml", overrides=["chunk_size=8"])
    plan = make_plan(spec)                   # runs, groups (one compile each), chunks
    run_sweep(plan, out_dir, resume=False)   # -> out_dir/results.csv, summary.md, plots/

A run is one point of the Cartesian product of the axes times the seeds (seed innermost). Runs
whose configs differ only in an experiment's vmapped keys form a group; a group is cut into
chunks of `chunk_size` runs, and each chunk is one jitted `vmap` of the experiment's single-run
function, its batch axis (M, padded to a multiple of the device count) sharded over the local
devices with a NamedSharding on a 1-D mesh. An experiment gives either a pure single-run
function (`prepared.run(leaves, seed)`, vmapped here) or a host-level chunk function
(`prepared.run_chunk`, e.g. one `solve_batch` call, which shards its own variant axis). Under
jax.distributed (several processes) the chunks of each round go one per process, and the
metrics are all-gathered so that process 0 writes every file.

Checkpointing: each chunk's rows go to out/chunks/<chunk>.csv (written to a temporary file and
renamed), then out/manifest.json records the chunk id, its run ids and the file's SHA-256 (also
renamed into place). `--resume` skips a chunk only if its manifest entry, run ids and checksum
all match; a missing, partial or corrupt chunk is recomputed. The manifest holds a hash of the
plan, so resuming with a changed spec is refused.
"""
from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from avr.config import (ConfigError, GeomspaceAxis, LinspaceAxis, RangeAxis, SweepSpec,
                        apply_overrides, read_yaml, to_dict, validate)

MANIFEST_VERSION = 1
# Seconds to sleep after each chunk (tests/test_sweep.py kills a sweep between chunks).
_CHUNK_DELAY = float(os.environ.get("AVR_SWEEP_CHUNK_DELAY", "0") or 0)


# ---------------------------------------------------------------------------------------------
# Experiments known to the sweep.

class ExperimentDef(NamedTuple):
    schema: type            # pydantic model of the experiment config
    vmapped: Tuple[str, ...]  # dotted keys that are leaves of the batched call
    metrics: Tuple[str, ...]
    make: Any               # (cfg, source) -> prepared with .run(leaves, seed) -> dict of []
    leaves_of: Any          # (cfg, prepared) -> {vmapped key: float}


def experiments() -> Dict[str, ExperimentDef]:
    from avr.config import AORSweepExperiment, SolverExperiment, VPRSweepExperiment
    from avr.sweep import aor_exp, solver_exp, vpr_exp
    return {
        "solver": ExperimentDef(SolverExperiment, solver_exp.VMAPPED, solver_exp.METRICS,
                                solver_exp.make, solver_exp.leaves_of),
        "vpr": ExperimentDef(VPRSweepExperiment, vpr_exp.VMAPPED, vpr_exp.METRICS,
                             vpr_exp.make, vpr_exp.leaves_of),
        "aor": ExperimentDef(AORSweepExperiment, aor_exp.VMAPPED, aor_exp.METRICS,
                             aor_exp.make, aor_exp.leaves_of),
    }


def experiment(name: str, source: str = "spec") -> ExperimentDef:
    defs = experiments()
    if name not in defs:
        raise ConfigError(f"{source}: 'experiment' = {name!r}: no sweep adapter yet "
                          f"(available: {', '.join(sorted(defs))})")
    return defs[name]


# ---------------------------------------------------------------------------------------------
# Planning (host side, no JAX).

@dataclass(frozen=True)
class Run:
    run_id: int
    values: Tuple[Tuple[str, Any], ...]   # (axis key, value) in spec order
    seed: int
    group: int


@dataclass(frozen=True)
class Chunk:
    chunk_id: str
    group: int
    run_ids: Tuple[int, ...]


@dataclass
class Plan:
    spec: SweepSpec
    source: str
    experiment: str
    axis_names: Tuple[str, ...]
    axis_values: Dict[str, Tuple[Any, ...]]
    runs: List[Run]
    groups: List[Any]                  # validated config of each group's first run
    configs: List[Any]                 # validated config of every run
    chunks: List[Chunk]
    static_axes: Tuple[str, ...]       # axes that split groups
    plan_hash: str = ""


def load_spec(path, overrides=()) -> Tuple[SweepSpec, str]:
    """Read a sweep spec; `overrides` ("chunk_size=8", "base.model.discount=0.9") apply first."""
    data, lines = read_yaml(path)
    data = apply_overrides(data, overrides)
    spec = validate(data, SweepSpec, source=str(path), lines=lines)
    if spec.base_file:
        bpath = Path(spec.base_file)
        if not bpath.is_absolute() and not bpath.is_file():
            bpath = Path(path).parent / bpath
        bdata, _ = read_yaml(bpath)
        merged = _deep_merge(bdata, dict(spec.base))
        spec = spec.model_copy(update={"base": merged})
    return spec, str(path)


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def axis_values(ax) -> Tuple[Any, ...]:
    """The values of one axis spec (a list, a range, a linspace or a geomspace)."""
    if isinstance(ax, RangeAxis):
        n = int(math.floor((ax.stop - ax.start) / ax.step - 1e-9)) + 1
        return tuple(float(ax.start + i * ax.step) for i in range(n))
    if isinstance(ax, LinspaceAxis):
        return tuple(float(v) for v in np.linspace(ax.start, ax.stop, ax.num))
    if isinstance(ax, GeomspaceAxis):
        return tuple(float(v) for v in np.geomspace(ax.geom_start, ax.geom_stop, ax.num))
    return tuple(ax)


def _set(data: dict, dotted: str, value) -> None:
    node = data
    keys = dotted.split(".")
    for k in keys[:-1]:
        nxt = node.get(k)
        if not isinstance(nxt, dict):
            nxt = node[k] = {}
        node = nxt
    node[keys[-1]] = value


def _drop(data: dict, dotted: str) -> None:
    node = data
    keys = dotted.split(".")
    for k in keys[:-1]:
        node = node.get(k)
        if not isinstance(node, dict):
            return
    node.pop(keys[-1], None)


def make_plan(spec: SweepSpec, source: str = "spec") -> Plan:
    """Expand the axes, validate every run's config, group by shape-setting keys, cut chunks."""
    exp = experiment(spec.experiment, source)
    names = tuple(spec.axes)
    values = {k: axis_values(v) for k, v in spec.axes.items()}
    seeds = spec.seed_list()
    static_axes = tuple(k for k in names if k not in exp.vmapped)
    runs, configs, groups, group_index = [], [], [], {}
    base = dict(spec.base)
    for i, combo in enumerate(itertools.product(*(values[k] for k in names), seeds)):
        point, seed = combo[:-1], combo[-1]
        data = json.loads(json.dumps(base))
        for k, v in zip(names, point):
            _set(data, k, v)
        where = ", ".join(f"{k}={v!r}" for k, v in zip(names, point))
        try:
            cfg = validate(data, exp.schema, source=f"{source}: run ({where})" if where
                           else f"{source}: base", prefix="")
        except ConfigError as err:
            raise ConfigError(str(err)) from None
        static = to_dict(cfg)
        for k in exp.vmapped:
            _drop(static, k)
        gkey = json.dumps(static, sort_keys=True)
        if gkey not in group_index:
            group_index[gkey] = len(groups)
            groups.append(cfg)
        runs.append(Run(run_id=i, values=tuple(zip(names, point)), seed=int(seed),
                        group=group_index[gkey]))
        configs.append(cfg)
    chunks = []
    for g in range(len(groups)):
        ids = [r.run_id for r in runs if r.group == g]
        for c in range(0, len(ids), spec.chunk_size):
            chunks.append(Chunk(chunk_id=f"g{g:03d}-c{c // spec.chunk_size:04d}", group=g,
                                run_ids=tuple(ids[c:c + spec.chunk_size])))
    plan = Plan(spec=spec, source=source, experiment=spec.experiment, axis_names=names,
                axis_values=values, runs=runs, groups=groups, configs=configs, chunks=chunks,
                static_axes=static_axes)
    h = hashlib.sha256(json.dumps(dict(spec=to_dict(spec),
                                       chunks=[(c.chunk_id, c.run_ids) for c in chunks]),
                                  sort_keys=True).encode()).hexdigest()[:16]
    plan.plan_hash = h
    return plan


# ---------------------------------------------------------------------------------------------
# Execution: one chunk = one sharded, jitted vmap.

def devices_info() -> dict:
    import jax
    return dict(process_index=jax.process_index(), process_count=jax.process_count(),
                devices=len(jax.devices()), local_devices=len(jax.local_devices()),
                platform=jax.devices()[0].platform)


class Batched:
    """An experiment's single-run function, vmapped and jitted once per group, its batch axis
    sharded over `devices` (a 1-D mesh 'runs'), padded to a multiple of the device count."""

    def __init__(self, run_fn, leaf_names, chunk_size: int, devices=None):
        import jax
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        self.devices = list(devices if devices is not None else jax.local_devices())
        n = len(self.devices)
        self.size = int(math.ceil(chunk_size / n) * n)          # padded M
        self.leaf_names = tuple(leaf_names)
        mesh = Mesh(np.array(self.devices), ("runs",))
        self.sharding = NamedSharding(mesh, PartitionSpec("runs"))
        self.fn = jax.jit(jax.vmap(run_fn), out_shardings=self.sharding)

    def _put(self, host: np.ndarray):
        import jax
        return jax.make_array_from_callback(host.shape, self.sharding, lambda idx: host[idx])

    def __call__(self, leaves: Dict[str, np.ndarray], seeds: np.ndarray) -> Dict[str, np.ndarray]:
        """leaves {name: [m]}, seeds [m] (m <= size) -> metrics {name: [m]} (NumPy)."""
        m = len(seeds)
        args = ({k: self._put(_pad(np.asarray(leaves[k], np.float32), self.size))
                 for k in self.leaf_names},
                self._put(_pad(np.asarray(seeds, np.int32), self.size)))
        return {k: np.asarray(v)[:m] for k, v in self.fn(*args).items()}


def _pad(a: np.ndarray, size: int) -> np.ndarray:
    """a [m, ...] -> [size, ...] by repeating the last row (padding runs are discarded)."""
    return np.concatenate([a, np.repeat(a[-1:], size - len(a), axis=0)]) if size > len(a) else a


class ChunkRunner:
    """Runs chunks of one group on the local devices: a pure experiment (`prepared.run`) through
    Batched, a host-level one (`prepared.run_chunk`, e.g. one solve_batch call) directly; both
    padded to a fixed size (a multiple of the device count) so that every chunk of a group
    reuses one compiled program."""

    def __init__(self, prepared, leaf_names, chunk_size: int):
        import jax
        self.devices = list(jax.local_devices())
        n = len(self.devices)
        self.size = int(math.ceil(chunk_size / n) * n)
        self.leaf_names = tuple(leaf_names)
        self.prepared = prepared
        run = getattr(prepared, "run", None)
        self.batched = Batched(run, leaf_names, chunk_size, self.devices) if run else None

    def __call__(self, leaves, seeds):
        if self.batched is not None:
            return self.batched(leaves, seeds)
        m = len(seeds)
        out = self.prepared.run_chunk({k: _pad(np.asarray(leaves[k]), self.size)
                                       for k in self.leaf_names},
                                      _pad(np.asarray(seeds), self.size), self.devices)
        return {k: np.asarray(v)[:m] for k, v in out.items()}


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def chunk_rows(plan: Plan, chunk: Chunk, metrics: Dict[str, np.ndarray]) -> str:
    """CSV text of one chunk: run_id, axis values, seed, metrics (floats at full precision)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = sorted(metrics)
    w.writerow(["run_id", *plan.axis_names, "seed", *names])
    for j, rid in enumerate(chunk.run_ids):
        run = plan.runs[rid]
        w.writerow([rid, *(_fmt(v) for _, v in run.values), run.seed,
                    *(_fmt(metrics[k][j]) for k in names)])
    return buf.getvalue()


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def read_manifest(out: Path) -> Optional[dict]:
    path = out / "manifest.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return None          # a torn manifest: treat every chunk as unfinished


def finished_chunks(plan: Plan, out: Path, manifest: Optional[dict]) -> Dict[str, dict]:
    """Manifest entries of chunks whose file exists with the recorded run ids and checksum."""
    done = {}
    if not manifest:
        return done
    entries = manifest.get("chunks", {})
    for c in plan.chunks:
        e = entries.get(c.chunk_id)
        if not e or tuple(e.get("runs", ())) != c.run_ids:
            continue
        path = out / "chunks" / f"{c.chunk_id}.csv"
        if path.is_file() and _sha(path.read_bytes()) == e.get("sha256"):
            done[c.chunk_id] = e
    return done


BARRIER_TIMEOUT_MS = 60 * 60 * 1000


def _barrier(name: str) -> None:
    """All processes of the jax.distributed runtime wait here (its coordination service)."""
    from jax._src import distributed
    client = distributed.global_state.client
    if client is not None:
        client.wait_at_barrier(name, BARRIER_TIMEOUT_MS)


def _log(msg: str) -> None:
    print(f"[sweep {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run_sweep(plan: Plan, out, *, resume: bool = False, progress: bool = True,
              report: bool = True) -> dict:
    """Run every unfinished chunk of `plan` into `out`; then results.csv, summary.md, plots.

    Returns {"computed": [chunk ids], "skipped": [chunk ids], "seconds": {...}}. In a
    multi-process run (jax.distributed) every process takes part in every chunk; process 0
    writes the files.
    """
    import jax
    out = Path(out)
    writer = jax.process_index() == 0
    manifest = read_manifest(out)
    if manifest is not None and not resume:
        raise ConfigError(f"{out}: already holds a sweep (manifest.json); pass --resume to "
                          f"finish it or choose a new --out")
    if manifest is not None and manifest.get("plan_hash") != plan.plan_hash:
        raise ConfigError(f"{out}: manifest.json belongs to another sweep (plan hash "
                          f"{manifest.get('plan_hash')} != {plan.plan_hash}); the spec or its "
                          f"overrides changed; choose a new --out")
    done = finished_chunks(plan, out, manifest) if resume else {}
    if manifest is not None:
        stale = set(manifest.get("chunks", {})) - set(done)
        if stale and writer:
            _log(f"resume: {len(done)} chunks verified, {len(stale)} recorded chunks failed the "
                 f"checksum or run check and are redone: {sorted(stale)[:5]}")
    if writer:
        (out / "chunks").mkdir(parents=True, exist_ok=True)
    entries = dict(done)
    manifest = dict(version=MANIFEST_VERSION, plan_hash=plan.plan_hash,
                    experiment=plan.experiment, source=plan.source,
                    runs=len(plan.runs), chunks=entries)
    todo = [c for c in plan.chunks if c.chunk_id not in done]
    exp = experiment(plan.experiment, plan.source)
    bar = None
    if progress and writer:
        from tqdm import tqdm
        bar = tqdm(total=len(plan.runs), initial=sum(len(done[c]["runs"]) for c in done),
                   desc=f"sweep {plan.spec.name or plan.experiment}", unit="run",
                   file=sys.stderr, mininterval=1.0, dynamic_ncols=True)
    runners = {}
    info = dict(computed=[], skipped=sorted(done), seconds={}, devices=devices_info())
    procs, me = jax.process_count(), jax.process_index()
    names = tuple(sorted(exp.metrics))
    # Multi-process: round r's chunks go one per process (process p takes todo[r P + p]) and run
    # on that process's local devices; the metrics are then all-gathered and process 0 writes.
    for start in range(0, len(todo), procs):
        group = todo[start:start + procs]
        t0 = time.perf_counter()
        mine = group[me] if me < len(group) else None
        local = np.zeros((plan.spec.chunk_size, len(names)), np.float32)
        if mine is not None:
            if mine.group not in runners:
                runners[mine.group] = ChunkRunner(exp.make(plan.groups[mine.group], plan.source),
                                                  exp.vmapped, plan.spec.chunk_size)
            prep = runners[mine.group].prepared
            leaves = [exp.leaves_of(plan.configs[r], prep) for r in mine.run_ids]
            stacked = {k: np.array([lv[k] for lv in leaves], np.float64) for k in exp.vmapped}
            seeds = np.array([plan.runs[r].seed for r in mine.run_ids])
            metrics = runners[mine.group](stacked, seeds)
            local[:len(mine.run_ids)] = np.stack([np.asarray(metrics[k], np.float32)
                                                  for k in names], axis=1)
        if procs > 1:
            from jax.experimental import multihost_utils
            # Meet first with no deadline to speak of: the CPU (gloo) collective gives its peers
            # only seconds to arrive, and the processes' compile times differ by more.
            _barrier(f"avr-sweep-{plan.plan_hash}-{start}")
            gathered = np.asarray(multihost_utils.process_allgather(local))   # [P, chunk, K]
        else:
            gathered = local[None]
        dt = time.perf_counter() - t0
        for p, c in enumerate(group):
            rows = {k: gathered[p, :len(c.run_ids), i] for i, k in enumerate(names)}
            if writer:
                data = chunk_rows(plan, c, rows).encode()
                _atomic_write(out / "chunks" / f"{c.chunk_id}.csv", data)
                entries[c.chunk_id] = dict(runs=list(c.run_ids), sha256=_sha(data),
                                           seconds=round(dt, 3), process=p)
                manifest["chunks"] = entries
                _atomic_write(out / "manifest.json", json.dumps(manifest, indent=1).encode())
            info["computed"].append(c.chunk_id)
            info["seconds"][c.chunk_id] = dt
            if bar is not None:
                bar.update(len(c.run_ids))
                bar.set_postfix(chunk=c.chunk_id)
        if _CHUNK_DELAY:                    # tests: widen the window for a kill between chunks
            time.sleep(_CHUNK_DELAY)
    if bar is not None:
        bar.close()
    if writer and report:
        from avr.sweep.report import write_report
        write_report(plan, out, exp.metrics)
    return info


def load_results(plan: Plan, out) -> List[dict]:
    """Rows of every chunk of the plan (dicts of strings), in run order."""
    out = Path(out)
    rows = []
    for c in plan.chunks:
        with open(out / "chunks" / f"{c.chunk_id}.csv", newline="") as fh:
            rows.extend(csv.DictReader(fh))
    rows.sort(key=lambda r: int(r["run_id"]))
    return rows
