"""Ahead-of-time programs kept across processes: a traced-and-lowered program stored with
`jax.export`, so that a new process skips Python tracing and lowering, not only XLA's compile.

    set_export_cache(path)                  # `avr solve` does this beside JAX's own cache
    run = compile_program("step", step, (pm, st, key), static=dict(config=cfg), donate=(1,))
    st, info = run(pm, st, key)             # same pytrees in and out as step(pm, st, key, ...)

JAX's persistent compilation cache keeps XLA's executables, but its key is the lowered module,
so every process traces and lowers the program first: for the solver's round on paper 1's task
(72 states) that was 1.9-2.3 s of a 3.7-4.1 s warm `avr solve` on this CPU, the round itself
0.6 s. With the exported module on disk a process deserialises it (no tracing) and XLA's compile
hits JAX's cache.

The key of a stored program: its name, the static arguments' repr, the arguments' tree
structure and leaf avals (shape, dtype, weak type), the JAX and jaxlib versions, the backend and
device kind, the x64 and matmul-precision flags, and the bytes of every .py file of avr/pomdp
(so an edited solver never loads a stale program). Programs closed over module-level state that
a running process changes (a monkeypatched constant) are not covered: the cache is off unless
`set_export_cache` is called (the CLI does; the test suite does not) and off whenever JAX's own
cache is switched off (`jax_enable_compilation_cache`, as the test suite does). Any failure to export,
write, read or deserialise falls back to the plain `jax.jit(...).lower(...).compile()`.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import sys
import tempfile
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp

_CACHE_DIR: Optional[Path] = None
_SOURCE_DIGEST: Optional[str] = None
PACKAGE = Path(__file__).resolve().parents[1]          # avr/pomdp
# what happened to each program asked for: "exported", "loaded" or "jit" (tests, debugging)
EVENTS: list = []


def set_export_cache(path) -> None:
    """Store and load exported programs under `path` (None: off, the default)."""
    global _CACHE_DIR
    _CACHE_DIR = None if path is None else Path(path)


def export_cache() -> Optional[Path]:
    return _CACHE_DIR


def source_digest() -> str:
    """sha256 over the path and bytes of every .py file under avr/pomdp (once per process)."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        h = hashlib.sha256()
        for f in sorted(PACKAGE.rglob("*.py")):
            h.update(str(f.relative_to(PACKAGE)).encode())
            h.update(f.read_bytes())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def _is_key(leaf) -> bool:
    return isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _flat_avals(leaves) -> list:
    """Leaf avals with typed PRNG keys as their uint32 data (jax.export takes no key types)."""
    out = []
    for leaf in leaves:
        if _is_key(leaf):
            data = jax.random.key_data(leaf)
            out.append(("key", str(jax.random.key_impl(leaf)), data.shape, str(data.dtype), False))
        else:
            aval = jax.typeof(leaf)
            out.append(("array", "", tuple(aval.shape), str(aval.dtype),
                        bool(getattr(aval, "weak_type", False))))
    return out


def program_key(name: str, args: Sequence, static: dict) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(tuple(args))
    dev = jax.devices()[0]
    parts = (name, repr(sorted(static.items())), repr(treedef), repr(_flat_avals(leaves)),
             jax.__version__, getattr(jax.lib, "__version__", ""), dev.platform,
             getattr(dev, "device_kind", ""), str(jax.config.jax_enable_x64),
             str(jax.config.jax_default_matmul_precision), source_digest())
    return hashlib.sha256("\x00".join(parts).encode()).hexdigest()[:32]


def _to_flat(leaves):
    return [jax.random.key_data(l) if _is_key(l) else l for l in leaves]


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _export(fn: Callable, args: Sequence, static: dict):
    """-> (serialised module, pickled output tree structure)."""
    leaves, treedef = jax.tree_util.tree_flatten(tuple(args))
    impls = [jax.random.key_impl(l) if _is_key(l) else None for l in leaves]

    out_tree = []                     # fn's output structure, recorded while it is traced

    def flat_fn(*flat):
        ls = [jax.random.wrap_key_data(v, impl=i) if i is not None else v
              for v, i in zip(flat, impls)]
        out = fn(*jax.tree_util.tree_unflatten(treedef, ls), **static)
        out_tree.append(jax.tree_util.tree_structure(out))
        return jax.tree_util.tree_leaves(out)

    specs = [jax.ShapeDtypeStruct(v.shape, v.dtype, weak_type=av[4])
             for v, av in zip(_to_flat(leaves), _flat_avals(leaves))]
    exported = jax.export.export(jax.jit(flat_fn))(*specs)
    return exported.serialize(), pickle.dumps(out_tree[-1])


def compile_program(name: str, fn: Callable, args: Sequence, *, static: Optional[dict] = None,
                    donate: Sequence[int] = ()) -> Callable:
    """fn(*args, **static) compiled for these argument shapes -> a callable of the same pytree
    arguments returning fn's pytree output. With an export cache set: the exported program is
    loaded (or exported and stored), then compiled (XLA's persistent cache hits on a warm
    machine). donate: positions of args whose buffers the program may reuse."""
    static = dict(static or {})
    plain = lambda: jax.jit(fn, static_argnames=tuple(static), donate_argnums=tuple(donate)).lower(
        *args, **static).compile()
    if _CACHE_DIR is None or not jax.config.jax_enable_compilation_cache:
        EVENTS.append((name, "jit"))
        return plain()
    try:
        key = program_key(name, args, static)
        mod_path = _CACHE_DIR / f"{name}-{key}.exported"
        tree_path = _CACHE_DIR / f"{name}-{key}.tree"
        if mod_path.exists() and tree_path.exists():
            exported = jax.export.deserialize(bytearray(mod_path.read_bytes()))
            out_tree = pickle.loads(tree_path.read_bytes())
            event = "loaded"
        else:
            data, tree_bytes = _export(fn, args, static)
            _write(tree_path, tree_bytes)
            _write(mod_path, data)
            exported = jax.export.deserialize(bytearray(data))
            out_tree = pickle.loads(tree_bytes)
            event = "exported"
        leaves, treedef = jax.tree_util.tree_flatten(tuple(args))
        # leaf positions of the donated arguments
        counts = [len(jax.tree_util.tree_leaves(a)) for a in args]
        starts = [sum(counts[:i]) for i in range(len(args))]
        donate_leaves = tuple(j for i in donate for j in range(starts[i], starts[i] + counts[i]))
        exe = jax.jit(exported.call, donate_argnums=donate_leaves).lower(*_to_flat(leaves)).compile()
    except Exception as err:           # anything off the happy path: compile as before
        if os.environ.get("AVR_SOLVER_DEBUG"):
            print(f"solver: exported program {name} not used ({type(err).__name__}: {err})",
                  file=sys.stderr)
        EVENTS.append((name, "jit"))
        return plain()
    EVENTS.append((name, event))

    def run(*call_args):
        call_leaves, call_tree = jax.tree_util.tree_flatten(tuple(call_args))
        if call_tree != treedef:
            raise TypeError(f"{name}: called with another argument structure than compiled for")
        return jax.tree_util.tree_unflatten(out_tree, exe(*_to_flat(call_leaves)))

    return run
