"""Sweep planning, chunked batched execution with a checksummed manifest, and sharding.

    spec = load_spec("configs/sweeps/smoke.yaml", overrides=["chunk_size=8"])
    plan = make_plan(spec)                   # runs, groups (one compile each), chunks
    run_sweep(plan, out_dir, resume=False)   # -> out_dir/results.csv, summary.md, plots/

A run is one point of the Cartesian product of the axes times the seeds (seed innermost). Runs
whose configs differ only in an experiment's vmapped keys form a group; a group is cut into
chunks of `chunk_size` runs, and each chunk is one jitted `vmap` of the experiment's single-run
function, its batch axis (M, padded to a multiple of the device count) sharded over the local
devices with a NamedSharding on a 1-D mesh. Experiments come from avr.sweep.registry (an
`ExperimentDef` each); one gives either a pure single-run function (`prepared.run(leaves,
seed)`, or `run(params, leaves, seed)` whose compiled program groups of the same shapes share),
vmapped here, or a host-level chunk function (`prepared.run_chunk`, e.g. one `solve_batch`
call, which shards its own variant axis). Under jax.distributed (several processes) the chunks
of each round go one per process, and the metrics are all-gathered so that process 0 writes
every file.

Checkpointing (avr.sweep.store): each chunk's rows go to out/chunks/<chunk>.csv (written to a
temporary file and renamed), then out/manifest.json records the chunk id, its run ids and the
file's SHA-256 (also renamed into place). `--resume` skips a chunk only if its manifest entry,
run ids and checksum all match; a missing, partial or corrupt chunk is recomputed. The manifest
holds a hash of the plan, so resuming with a changed spec is refused.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
from pydantic import Field

from avr.config import (ConfigError, GeomspaceAxis, LinspaceAxis, RangeAxis, SweepSpec,
                        apply_overrides, deep_merge, read_yaml, to_dict, validate)
from avr.sweep import store
from avr.sweep.registry import ExperimentDef, experiment, import_modules
from avr.sweep.store import finished_chunks, load_results, read_manifest

# Seconds to sleep after each chunk (tests/test_sweep.py kills a sweep between chunks).
_CHUNK_DELAY = float(os.environ.get("AVR_SWEEP_CHUNK_DELAY", "0") or 0)


class Spec(SweepSpec):
    """A sweep spec (avr.config.SweepSpec) whose experiment is any registered one: a name
    (`solver`, `vpr`, `aor`, or one registered by a module of `imports`) or `module:ATTR`."""
    experiment: str
    imports: Tuple[str, ...] = ()      # modules to import first (they register experiments)
    # Groups run at once, each in a thread (its chunks in order): one group's compile overlaps
    # another's run. Results do not depend on it, so it is not part of the plan hash.
    parallel_groups: int = Field(default=1, ge=1)


def spec_folder(source: str) -> Optional[Path]:
    """The folder of a spec file (first on sys.path while its modules are imported)."""
    path = Path(source)
    return path.parent if path.is_file() else None


def resolve(spec: Spec, source: str = "spec", lines: Optional[Dict[str, int]] = None
            ) -> ExperimentDef:
    """Import the spec's `imports` and look its experiment up (ConfigError naming the line)."""
    folder = spec_folder(source)
    import_modules(spec.imports, source, folder)
    line = (lines or {}).get("experiment")
    return experiment(spec.experiment, source, folder=folder,
                      where=f"{source}:{line}" if line else source)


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
    definition: Optional[ExperimentDef] = None   # the experiment (registry entry)


def load_spec(path, overrides=()) -> Tuple[Spec, str]:
    """Read a sweep spec; `overrides` ("chunk_size=8", "base.model.discount=0.9") apply first.
    The experiment is looked up (its `imports` imported) so that a bad name fails here."""
    data, lines = read_yaml(path)
    data = apply_overrides(data, overrides)
    spec = validate(data, Spec, source=str(path), lines=lines)
    resolve(spec, str(path), lines)
    if spec.base_file:
        bpath = Path(spec.base_file)
        if not bpath.is_absolute() and not bpath.is_file():
            bpath = Path(path).parent / bpath
        bdata, _ = read_yaml(bpath)
        merged = deep_merge(bdata, dict(spec.base))
        spec = spec.model_copy(update={"base": merged})
    return spec, str(path)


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


def make_plan(spec: Spec, source: str = "spec") -> Plan:
    """Expand the axes, validate every run's config, group by shape-setting keys, cut chunks."""
    if not isinstance(spec, Spec):
        spec = validate(to_dict(spec), Spec, source=source)
    exp = resolve(spec, source)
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
                static_axes=static_axes, definition=exp)
    hashed = to_dict(spec)
    hashed.pop("parallel_groups", None)  # how the plan is run, not what it computes
    if not hashed.get("imports"):
        hashed.pop("imports", None)      # a spec without imports hashes as it always did
    h = hashlib.sha256(json.dumps(dict(spec=hashed,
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



# Compiled batched programs of pure experiments whose group data is an argument (`params`), by
# (run function, batch size, devices): groups of the same shapes reuse one (jit's own cache
# keys it further by the argument shapes).
_PROGRAMS: Dict[tuple, Any] = {}


def _program(run_fn, with_params: bool, size: int, devices, sharding):
    import jax
    if not with_params:                  # a closure over one group's constants: its own program
        return jax.jit(jax.vmap(run_fn), out_shardings=sharding)
    key = (run_fn, size, tuple(devices))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = jax.jit(jax.vmap(run_fn, in_axes=(None, 0, 0)), out_shardings=sharding)
    return _PROGRAMS[key]


class Batched:
    """An experiment's single-run function, vmapped and jitted, its batch axis sharded over
    `devices` (a 1-D mesh 'runs'), padded to a multiple of the device count. With `params`
    (the group's data, replicated), `run_fn(params, leaves, seed)` is compiled once for every
    group whose params have the same shapes; without, `run_fn(leaves, seed)` once per group."""

    def __init__(self, run_fn, leaf_names, chunk_size: int, devices=None, params=None):
        import jax
        from jax.sharding import Mesh, NamedSharding, PartitionSpec
        self.devices = list(devices if devices is not None else jax.local_devices())
        n = len(self.devices)
        self.size = int(math.ceil(chunk_size / n) * n)          # padded M
        self.leaf_names = tuple(leaf_names)
        mesh = Mesh(np.array(self.devices), ("runs",))
        self.sharding = NamedSharding(mesh, PartitionSpec("runs"))
        self.params = None if params is None else jax.device_put(
            params, NamedSharding(mesh, PartitionSpec()))
        self.fn = _program(run_fn, params is not None, self.size, self.devices, self.sharding)

    def _put(self, host: np.ndarray):
        import jax
        return jax.make_array_from_callback(host.shape, self.sharding, lambda idx: host[idx])

    def __call__(self, leaves: Dict[str, np.ndarray], seeds: np.ndarray) -> Dict[str, np.ndarray]:
        """leaves {name: [m]}, seeds [m] (m <= size) -> metrics {name: [m]} (NumPy)."""
        m = len(seeds)
        args = ({k: self._put(_pad(np.asarray(leaves[k], np.float32), self.size))
                 for k in self.leaf_names},
                self._put(_pad(np.asarray(seeds, np.int32), self.size)))
        if self.params is not None:
            args = (self.params, *args)
        return {k: np.asarray(v)[:m] for k, v in self.fn(*args).items()}


def _pad(a: np.ndarray, size: int) -> np.ndarray:
    """a [m, ...] -> [size, ...] by repeating the last row (padding runs are discarded)."""
    return np.concatenate([a, np.repeat(a[-1:], size - len(a), axis=0)]) if size > len(a) else a


class ChunkRunner:
    """Runs chunks of one group on the local devices: a pure experiment (`prepared.run`, or a
    bare callable) through Batched, a host-level one (`prepared.run_chunk`, e.g. one solve_batch
    call) directly; both padded to a fixed size (a multiple of the device count) so that every
    chunk of a group reuses one compiled program."""

    def __init__(self, prepared, leaf_names, chunk_size: int):
        import jax
        self.devices = list(jax.local_devices())
        n = len(self.devices)
        self.size = int(math.ceil(chunk_size / n) * n)
        self.leaf_names = tuple(leaf_names)
        self.prepared = prepared
        run = getattr(prepared, "run", None)
        if run is None and getattr(prepared, "run_chunk", None) is None and callable(prepared):
            run = prepared
        if run is None and getattr(prepared, "run_chunk", None) is None:
            raise TypeError(f"an experiment's make() must return an object with .run or "
                            f".run_chunk (or a callable run(leaves, seed)), got "
                            f"{type(prepared).__name__}")
        self.batched = (Batched(run, leaf_names, chunk_size, self.devices,
                                params=getattr(prepared, "params", None)) if run else None)

    def __call__(self, leaves, seeds):
        if self.batched is not None:
            return self.batched(leaves, seeds)
        m = len(seeds)
        out = self.prepared.run_chunk({k: _pad(np.asarray(leaves[k]), self.size)
                                       for k in self.leaf_names},
                                      _pad(np.asarray(seeds), self.size), self.devices)
        return {k: np.asarray(v)[:m] for k, v in out.items()}


def chunk_metrics(exp: ExperimentDef, runner: ChunkRunner, plan: Plan, chunk: Chunk,
                  names: Tuple[str, ...]) -> np.ndarray:
    """One chunk's metrics [len(chunk.run_ids), len(names)] float64, row j = run_ids[j]. A
    float32 metric converts exactly (its CSV text is what it was); a float64 one (a host-side
    mean, e.g. a paper's table cell) keeps its digits."""
    prep = runner.prepared
    leaves = [exp.leaves(plan.configs[r], prep) for r in chunk.run_ids]
    stacked = {k: np.array([lv[k] for lv in leaves], np.float64) for k in exp.vmapped}
    seeds = np.array([plan.runs[r].seed for r in chunk.run_ids])
    metrics = runner(stacked, seeds)
    missing = [k for k in names if k not in metrics]
    if missing:
        raise ValueError(f"experiment {plan.experiment!r}: a run returned no metric(s) {missing} "
                         f"(its ExperimentDef lists {list(exp.metrics)}; got {sorted(metrics)})")
    return np.stack([np.asarray(metrics[k], np.float64).reshape(len(chunk.run_ids))
                     for k in names], axis=1)


BARRIER_TIMEOUT_MS = 60 * 60 * 1000


def _barrier(name: str) -> None:
    """All processes of the jax.distributed runtime wait here (its coordination service)."""
    from jax._src import distributed
    client = distributed.global_state.client
    if client is not None:
        client.wait_at_barrier(name, BARRIER_TIMEOUT_MS)


def _log(msg: str) -> None:
    print(f"[sweep {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _in_order(todo: List[Chunk], compute):
    """(process, chunk, metrics [m, K], seconds) of each chunk, one after another."""
    for c in todo:
        t0 = time.perf_counter()
        metrics = compute(c)
        yield 0, c, metrics, time.perf_counter() - t0
        if _CHUNK_DELAY:                    # tests: widen the window for a kill between chunks
            time.sleep(_CHUNK_DELAY)


def _groups_in_threads(todo: List[Chunk], compute, workers: int):
    """As _in_order, but up to `workers` groups at once, each in a thread of its own (its
    chunks in order), yielded as they finish. XLA compiles and runs with the GIL released, so
    one group's compile overlaps another's run. A worker's exception stops the others after
    their current chunk and is raised here."""
    import queue
    import threading
    from concurrent.futures import ThreadPoolExecutor
    by_group: Dict[int, List[Chunk]] = {}
    for c in todo:
        by_group.setdefault(c.group, []).append(c)
    done_q: "queue.Queue" = queue.Queue()
    stop = threading.Event()

    def work(chunks):
        for c in chunks:
            if stop.is_set():
                return
            t0 = time.perf_counter()
            try:
                metrics = compute(c)
            except BaseException as err:          # handed to the main thread, raised there
                done_q.put((c, err, 0.0))
                return
            done_q.put((c, metrics, time.perf_counter() - t0))
            if _CHUNK_DELAY:
                time.sleep(_CHUNK_DELAY)

    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="avr-sweep") as pool:
        for chunks in by_group.values():
            pool.submit(work, chunks)
        try:
            for _ in range(len(todo)):
                c, metrics, dt = done_q.get()
                if isinstance(metrics, BaseException):
                    raise metrics
                yield 0, c, metrics, dt
        finally:
            stop.set()


def _rounds_over_processes(plan: Plan, todo: List[Chunk], compute, num_metrics: int):
    """Multi-process: round r's chunks go one per process (process p takes todo[r P + p]) and
    run on that process's local devices; the metrics are then all-gathered (every process
    yields every chunk; process 0 writes)."""
    import jax
    from jax.experimental import multihost_utils
    procs, me = jax.process_count(), jax.process_index()
    for start in range(0, len(todo), procs):
        group = todo[start:start + procs]
        t0 = time.perf_counter()
        mine = group[me] if me < len(group) else None
        local = np.zeros((plan.spec.chunk_size, num_metrics), np.float64)
        if mine is not None:
            local[:len(mine.run_ids)] = compute(mine)
        # Meet first with no deadline to speak of: the CPU (gloo) collective gives its peers
        # only seconds to arrive, and the processes' compile times differ by more.
        _barrier(f"avr-sweep-{plan.plan_hash}-{start}")
        # Gathered as the float64s' bits (uint32 pairs): JAX without x64 would round them.
        bits = multihost_utils.process_allgather(local.view(np.uint32))    # [P, chunk, 2K]
        gathered = np.ascontiguousarray(np.asarray(bits, np.uint32)).view(np.float64)
        dt = time.perf_counter() - t0
        for p, c in enumerate(group):
            yield p, c, gathered[p, :len(c.run_ids)], dt
        if _CHUNK_DELAY:
            time.sleep(_CHUNK_DELAY)


def run_sweep(plan: Plan, out, *, resume: bool = False, progress: bool = True,
              report: bool = True, workers: Optional[int] = None) -> dict:
    """Run every unfinished chunk of `plan` into `out`; then results.csv, summary.md, plots.

    Returns {"computed": [chunk ids, plan order], "skipped": [chunk ids], "seconds": {...}}.
    `workers` (default: the spec's `parallel_groups`): groups run at once, each in a thread
    (one process only). In a multi-process run (jax.distributed) every process takes part in
    every chunk; process 0 writes the files.
    """
    import jax
    out = Path(out)
    workers = int(plan.spec.parallel_groups if workers is None else workers)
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
    manifest = store.new_manifest(plan, entries)
    todo = [c for c in plan.chunks if c.chunk_id not in done]
    exp = plan.definition or experiment(plan.experiment, plan.source)
    bar = None
    if progress and writer:
        from tqdm import tqdm
        bar = tqdm(total=len(plan.runs), initial=sum(len(done[c]["runs"]) for c in done),
                   desc=f"sweep {plan.spec.name or plan.experiment}", unit="run",
                   file=sys.stderr, mininterval=1.0, dynamic_ncols=True)
    runners: Dict[int, ChunkRunner] = {}
    info = dict(computed=[], skipped=sorted(done), seconds={}, devices=devices_info())
    procs = jax.process_count()
    names = tuple(sorted(exp.metrics))

    # What every group's make() shares (e.g. padded shapes), from ALL groups' configs, so that a
    # resumed sweep pads exactly as the uninterrupted one did.
    shared = exp.shared(list(plan.groups)) if exp.shared is not None else None

    def compute(c: Chunk) -> np.ndarray:
        if c.group not in runners:           # one worker per group: no race on a group's entry
            runners[c.group] = ChunkRunner(exp.prepare(plan.groups[c.group], plan.source, shared),
                                           exp.vmapped, plan.spec.chunk_size)
        return chunk_metrics(exp, runners[c.group], plan, c, names)

    if procs > 1:
        results = _rounds_over_processes(plan, todo, compute, len(names))
    elif workers > 1 and len({c.group for c in todo}) > 1:
        results = _groups_in_threads(todo, compute, workers)
    else:
        results = _in_order(todo, compute)
    for p, c, metrics, dt in results:
        rows = {k: metrics[:, i] for i, k in enumerate(names)}
        if writer:
            sha = store.write_chunk(out, c.chunk_id, store.chunk_rows(plan, c, rows))
            entries[c.chunk_id] = dict(runs=list(c.run_ids), sha256=sha,
                                       seconds=round(dt, 3), process=p)
            manifest["chunks"] = entries
            store.write_manifest(out, manifest)
        info["computed"].append(c.chunk_id)
        info["seconds"][c.chunk_id] = dt
        if bar is not None:
            bar.update(len(c.run_ids))
            bar.set_postfix(chunk=c.chunk_id)
    order = {c.chunk_id: i for i, c in enumerate(plan.chunks)}
    info["computed"].sort(key=order.get)
    if bar is not None:
        bar.close()
    if writer and report:
        from avr.sweep.report import write_report
        write_report(plan, out, exp.metrics, plots=exp.plots)
    return info
