"""Experiments known to `avr sweep`: each one registers an `ExperimentDef`.

    from avr.sweep.registry import ExperimentDef, register

    DEF = register(ExperimentDef(
        name="tiger_noise",
        schema=TigerNoiseConfig,                  # pydantic model of one run's config
        vmapped=("model.transition_noise",),      # dotted keys that are leaves of one call
        metrics=("value", "return_mean"),
        make=make))                               # (cfg, source) -> Prepared (below)

A spec names a registered experiment (`experiment: solver`), a module that registers it
(`imports: [my_module]` beside `experiment: tiger_noise`), or the definition itself
(`experiment: my_module:DEF`). Modules are imported with the spec's folder first on sys.path, so
a module next to the spec needs no install and no edit of this package.

`make(cfg, source)` runs on the host once per group (runs whose configs differ only in the
vmapped keys) and returns a prepared object with ONE of:

- `run(leaves, seed) -> {metric: []}`: a pure single-run function; the sweep vmaps and jits it
  (one compile per group). leaves: {vmapped key: [] float32}, seed: [] int32.
- `run(params, leaves, seed)` with `params` (a pytree of arrays): the same, but the group's data
  is an argument, not a constant of the program: groups whose params have the same shapes share
  one compiled program when `run` is the same function object for every group (a module-level
  function).
- `run_chunk(leaves {k: [M]}, seeds [M], devices) -> {metric: [M]}`: a host-level chunk
  function (e.g. one `solve_batch` call), M padded to a multiple of the device count.

`leaves_of(cfg, prepared) -> {key: float}` gives one run's leaf values; by default each vmapped
key is read from the validated config by its dotted path.

`plots` (optional): the metrics drawn in plots/ (default every one; summary.md lists all), for
experiments with hundreds of columns (a paper's table).

`shared(group configs) -> value` (optional) is computed once per sweep from every group's config
and passed to each group's `make(cfg, source, shared=value)`: what the groups hold in common,
e.g. shapes padded to the largest group so that one compiled program serves them all (the
solver experiment pads its trial axis to the sweep's most trials).

The built-in experiments (solver, vpr, aor, and the papers' whole evaluations vpr_table1,
aor_table1: host-level `run_chunk`s, one runner evaluation per run) register themselves the same way when their module
is imported; `BUILTIN` names those modules so that a spec can name them without `imports:`.
"""
from __future__ import annotations

import importlib
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Sequence, Tuple

from avr.config import ConfigError

# Built-in experiment name -> the module whose import registers it (imported on first use, so
# that naming `solver` does not import paper 2's robot code).
BUILTIN = {"solver": "avr.sweep.solver_exp", "vpr": "avr.sweep.vpr_exp",
           "aor": "avr.sweep.aor_exp", "vpr_table1": "avr.sweep.vpr_table1_exp",
           "aor_table1": "avr.sweep.aor_table1_exp"}


@dataclass(frozen=True)
class ExperimentDef:
    """What the sweep needs to know about an experiment (see the module docstring)."""
    name: str
    schema: type                          # pydantic model of one run's config
    vmapped: Tuple[str, ...]              # dotted keys that are leaves of the batched call
    metrics: Tuple[str, ...]              # scalar outputs of a run, the CSV's metric columns
    make: Callable[..., Any]              # (cfg, source) -> prepared (.run or .run_chunk)
    leaves_of: Optional[Callable[..., Dict[str, float]]] = None   # (cfg, prepared) -> leaves
    doc: str = ""
    shared: Optional[Callable[..., Any]] = None   # (group configs) -> make's `shared` argument
    plots: Optional[Tuple[str, ...]] = None       # metrics drawn in plots/ (None: every one)

    def prepare(self, cfg, source: str, shared_value=None):
        """make(cfg, source), with `shared=` when the experiment has a `shared` hook."""
        if self.shared is None:
            return self.make(cfg, source)
        return self.make(cfg, source, shared=shared_value)

    def leaves(self, cfg, prepared) -> Dict[str, float]:
        """One run's leaf values {vmapped key: float}."""
        if self.leaves_of is not None:
            return self.leaves_of(cfg, prepared)
        return {k: float(_get(cfg, k)) for k in self.vmapped}


_REGISTRY: Dict[str, ExperimentDef] = {}


def _get(cfg, dotted: str):
    node = cfg
    for k in dotted.split("."):
        node = node[k] if isinstance(node, dict) else getattr(node, k)
    return node


def _schema_has(schema, dotted: str) -> bool:
    """Whether the pydantic `schema` has the (nested) field `dotted`."""
    model = schema
    keys = dotted.split(".")
    for i, k in enumerate(keys):
        fields = getattr(model, "model_fields", None)
        if fields is None or k not in fields:
            return False
        if i < len(keys) - 1:
            model = fields[k].annotation
    return True


def check(defn: ExperimentDef) -> ExperimentDef:
    """`defn` with its tuples normalised; ValueError naming the experiment and the bad field."""
    from pydantic import BaseModel
    where = f"ExperimentDef {getattr(defn, 'name', defn)!r}"
    if not isinstance(defn, ExperimentDef):
        raise ValueError(f"register: expected an avr.sweep.registry.ExperimentDef, got "
                         f"{type(defn).__name__}")
    if not isinstance(defn.name, str) or not defn.name or ":" in defn.name:
        raise ValueError(f"{where}: 'name' must be a non-empty string without ':'")
    if not (isinstance(defn.schema, type) and issubclass(defn.schema, BaseModel)):
        raise ValueError(f"{where}: 'schema' must be a pydantic model class, got {defn.schema!r}")
    vmapped, metrics = tuple(defn.vmapped), tuple(defn.metrics)
    for k in vmapped:
        if not isinstance(k, str) or not _schema_has(defn.schema, k):
            raise ValueError(f"{where}: vmapped key {k!r} is not a field of "
                             f"{defn.schema.__name__}")
    if not metrics or not all(isinstance(m, str) and m for m in metrics):
        raise ValueError(f"{where}: 'metrics' must be a non-empty sequence of names, got "
                         f"{defn.metrics!r}")
    if len(set(metrics)) != len(metrics):
        raise ValueError(f"{where}: 'metrics' repeats a name: {list(metrics)}")
    if not callable(defn.make) or any(f is not None and not callable(f)
                                      for f in (defn.leaves_of, defn.shared)):
        raise ValueError(f"{where}: 'make' (and 'leaves_of', 'shared' if given) must be callable")
    plots = None if defn.plots is None else tuple(defn.plots)
    if plots is not None and not set(plots) <= set(metrics):
        raise ValueError(f"{where}: 'plots' names no metric: {sorted(set(plots) - set(metrics))}")
    return ExperimentDef(name=defn.name, schema=defn.schema, vmapped=vmapped, metrics=metrics,
                         make=defn.make, leaves_of=defn.leaves_of, doc=defn.doc,
                         shared=defn.shared, plots=plots)


def register(defn: ExperimentDef, *, replace: bool = False) -> ExperimentDef:
    """Add `defn` under `defn.name`; returns the checked definition. Registering another
    definition under a taken name is refused unless `replace` (re-importing the same module,
    e.g. under pytest, gives an equal definition and is allowed)."""
    defn = check(defn)
    old = _REGISTRY.get(defn.name)
    if old is not None and not replace and not _same(old, defn):
        raise ValueError(f"register: an experiment named {defn.name!r} is already registered "
                         f"(from {getattr(old.make, '__module__', '?')}); pass replace=True or "
                         f"choose another name")
    _REGISTRY[defn.name] = defn
    return defn


def _same(a: ExperimentDef, b: ExperimentDef) -> bool:
    qual = lambda f: (getattr(f, "__module__", None), getattr(f, "__qualname__", None))
    return (a.schema.__qualname__ == b.schema.__qualname__ and a.vmapped == b.vmapped
            and a.metrics == b.metrics and qual(a.make) == qual(b.make))


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def experiments() -> Dict[str, ExperimentDef]:
    """Every registered experiment, the built-ins included (importing their modules)."""
    for module in BUILTIN.values():
        importlib.import_module(module)
    return dict(_REGISTRY)


@contextmanager
def _path_first(folder: Optional[Path]):
    if folder is None:
        yield
        return
    entry = str(folder.resolve())
    sys.path.insert(0, entry)
    try:
        yield
    finally:
        if entry in sys.path:
            sys.path.remove(entry)


def import_modules(modules: Sequence[str], source: str = "spec", folder=None) -> None:
    """Import each module (which registers its experiments); the spec's `folder` comes first
    on sys.path. ConfigError naming the spec and the module if one cannot be imported."""
    with _path_first(Path(folder) if folder else None):
        for name in modules:
            try:
                importlib.import_module(name)
            except ImportError as err:
                raise ConfigError(f"{source}: 'imports': cannot import {name!r} ({err})") from None


def experiment(name: str, source: str = "spec", *, folder=None, where: str = "") -> ExperimentDef:
    """The experiment a spec names: a registered name (built-ins imported on demand) or
    `module:ATTR` (ATTR an ExperimentDef, registered on the way). `where` is the error's
    location prefix (e.g. "spec.yaml:3"); ConfigError lists the names known."""
    where = where or source
    if ":" in name:
        module, _, attr = name.partition(":")
        with _path_first(Path(folder) if folder else None):
            try:
                mod = importlib.import_module(module)
            except ImportError as err:
                raise ConfigError(f"{where}: 'experiment' = {name!r}: cannot import {module!r} "
                                  f"({err})") from None
        defn = getattr(mod, attr, None)
        if not isinstance(defn, ExperimentDef):
            raise ConfigError(f"{where}: 'experiment' = {name!r}: {module} has no ExperimentDef "
                              f"named {attr!r}")
        try:
            return register(defn)
        except ValueError as err:
            raise ConfigError(f"{where}: 'experiment' = {name!r}: {err}") from None
    if name not in _REGISTRY and name in BUILTIN:
        importlib.import_module(BUILTIN[name])
    if name not in _REGISTRY:
        known = sorted(set(_REGISTRY) | set(BUILTIN))
        raise ConfigError(f"{where}: 'experiment' = {name!r}: no such experiment (registered: "
                          f"{', '.join(known)}; a user experiment is named `module:ATTR` or "
                          f"registered by a module listed under 'imports:')")
    return _REGISTRY[name]
