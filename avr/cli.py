"""The `avr` command: solve, simulate and convert POMDP files. Thin: parses and calls.

    avr solve FILE [--timeout S] [--precision P] [--policy-out F] [--seed K] [--json]
    avr solve --example tiger --json
    avr simulate FILE POLICY [--episodes N] [--horizon H] [--seed K] [--lookahead] [--json]
    avr convert IN OUT

With --json the LAST line of stdout is one JSON object (keys in docs/cli.md); progress goes to
stderr. Errors (malformed file, bad argument, missing file) print ONE line on stderr,
`avr: error: FILE:LINE: message`, and exit with status 2. Set AVR_DEBUG=1 to get tracebacks.
Heavy modules (jax, the parsers, the solver) are imported only inside the commands, so
`avr --help` stays fast.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

EXIT_USAGE = 2      # bad input: malformed file, bad argument, missing file
EXIT_INTERNAL = 1   # a bug: anything we did not anticipate

# Problems shipped inside the package (avr/data), usable with --example NAME.
EXAMPLES = {"tiger": "Tiger.pomdp"}


class CliError(Exception):
    """A user-facing error; its message is printed as one line after `avr: error: `."""


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of printing usage and exiting (one-line errors, exit 2)."""

    def error(self, message):
        command = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        raise CliError(f"{command}: {message}" if command else message)


# ----------------------------------------------------------------------------------------------
# Helpers.

def example_path(name: str) -> Path:
    from importlib.resources import files
    if name not in EXAMPLES:
        raise CliError(f"--example: unknown example {name!r} (choose from {', '.join(EXAMPLES)})")
    return Path(str(files("avr") / "data" / EXAMPLES[name]))


def _existing_file(path) -> Path:
    path = Path(path)
    if not path.exists():
        raise CliError(f"{path}: no such file")
    if not path.is_file():
        raise CliError(f"{path}: not a file")
    return path


# Output formats, chosen by the name of the file to write (input formats are told by content).
MODEL_SUFFIXES = (".pomdp", ".pomdpx")


def _check_suffix(path: Path) -> None:
    if path.suffix.lower() not in MODEL_SUFFIXES:
        raise CliError(f"{path}: unknown output format {path.suffix or '(no extension)'!r}; "
                       f"use .pomdp or .pomdpx")


def _load_model(path: Path):
    """Read a model (Cassandra or POMDPX, told by content); any error of reading or validating
    it is the file's fault (one line)."""
    from avr.pomdp.io import load_model
    try:
        return load_model(str(path))
    except ValueError as err:       # ParseError and ModelError are ValueErrors
        raise CliError(_with_source(str(err), path)) from None


def _check_solvable(model, path: Path) -> None:
    """The solver bounds values with 1 / (1 - discount): refuse discount 1 at the file's line,
    before anything compiles."""
    if not model.discount < 1.0:
        from avr.pomdp.io import discount_line
        line = discount_line(str(path))
        raise CliError(f"{path}:{line}: discount {float(model.discount):g}: the solver needs a "
                       f"discount in (0, 1) for bounded values" if line else
                       f"{path}: discount {float(model.discount):g}: the solver needs a discount "
                       f"in (0, 1) for bounded values")


def _write_file(writer, target: Path, what: str) -> None:
    """Run writer(); a file that cannot be written is one line naming it."""
    try:
        writer()
    except OSError as err:
        raise CliError(f"{target}: cannot write {what}: {err.strerror or err}") from None


def _read_policy(path: Path):
    from avr.pomdp.io import read_policy
    try:
        return read_policy(str(path))
    except ValueError as err:
        raise CliError(_with_source(str(err), path)) from None


def _with_source(message: str, path) -> str:
    """Prefix `path: ` unless the message already names the file."""
    return message if str(path) in message or Path(path).name in message else f"{path}: {message}"


def _finite(v):
    """JSON has no inf/nan: send null for them."""
    v = float(v)
    return v if math.isfinite(v) else None


def model_sizes(model) -> dict:
    """states (= X * Y flat states), actions, observations; x_states, y_states for a MOMDP."""
    from avr.pomdp.model import MOMDP
    sizes = {"states": int(model.num_states), "actions": int(model.num_actions),
             "observations": int(model.num_observations)}
    if isinstance(model, MOMDP):
        sizes.update(x_states=int(model.num_x), y_states=int(model.num_y))
    return sizes


def _describe(sizes: dict) -> str:
    states = (f"{sizes['x_states']} x {sizes['y_states']} = {sizes['states']} states"
              if "x_states" in sizes else f"{sizes['states']} states")
    return f"{states}, {sizes['actions']} actions, {sizes['observations']} observations"


def _table(rows) -> str:
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.6g}"


def _progress_printer(stream=sys.stderr, every_s: float = 1.0):
    """A solver progress callback printing at most one line per `every_s` seconds."""
    last = [-math.inf]

    def show(info: dict):
        now = time.monotonic()
        if now - last[0] < every_s:
            return
        last[0] = now
        lower, upper = float(info.get("lower", math.nan)), float(info.get("upper", math.nan))
        print(f"avr: solve {float(info.get('time_s', 0.0)):7.1f} s  lower {lower:.6g}  "
              f"upper {upper:.6g}  gap {upper - lower:.3g}  alphas {int(info.get('num_alpha', 0))}",
              file=stream, flush=True)
    return show


def _emit_json(obj: dict) -> None:
    print(json.dumps(obj, sort_keys=False), flush=True)


# ----------------------------------------------------------------------------------------------
# Commands.

def _model_arg(args) -> Path:
    if args.example is not None:
        if args.file is not None:
            raise CliError(f"give FILE or --example, not both (got {args.file} and "
                           f"--example {args.example})")
        return example_path(args.example)
    if args.file is None:
        raise CliError("solve: give a model FILE or --example NAME")
    return _existing_file(args.file)


def _compile_cache() -> None:
    """Keep jit-compiled kernels across runs (JAX's persistent compilation cache): a second solve
    of the same problem sizes skips the compile, which is seconds of a short timeout on a CPU.
    The folder is $AVR_JAX_CACHE, else ~/.cache/avr/jax; AVR_JAX_CACHE=off disables it."""
    import jax
    where = os.environ.get("AVR_JAX_CACHE", str(Path.home() / ".cache" / "avr" / "jax"))
    if where.lower() in ("", "0", "off", "none") or jax.config.jax_compilation_cache_dir:
        return
    try:
        Path(where).mkdir(parents=True, exist_ok=True)
    except OSError:
        return                                 # read-only home: just compile every time
    jax.config.update("jax_compilation_cache_dir", where)
    # every program, however quick to compile: a warm solve of a small model loads ~15 small
    # ones (bounds, bounds at b0) that the 1-s default recompiled each time
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from avr.pomdp.solver.aot import set_export_cache
    set_export_cache(Path(where) / "avr-exported")    # the round, traced once (solver/aot.py)


def _solve(path: Path, timeout: float, precision: float, seed: int, policy_out, quiet=False):
    _compile_cache()
    from avr.pomdp.solver import solve
    model = _load_model(path)
    _check_solvable(model, path)
    sizes = model_sizes(model)
    if not quiet:
        print(f"avr: solving {path} ({_describe(sizes)}), timeout {timeout:g} s, "
              f"precision {precision:g}", file=sys.stderr, flush=True)
    result = solve(model, timeout=timeout, precision=precision, seed=seed,
                   progress=None if quiet else _progress_printer())
    if policy_out is not None:
        from avr.pomdp.io import write_policy
        _write_file(lambda: write_policy(result.alphas, str(policy_out), model=model),
                    Path(policy_out), "the policy")
    summary = {"lower": _finite(result.lower), "upper": _finite(result.upper),
               "time_s": float(result.time_s), "num_alpha": int(result.num_alpha), **sizes}
    return model, result, summary


def cmd_solve(args) -> int:
    if not args.timeout > 0:                  # also rejects nan
        raise CliError(f"--timeout must be > 0, got {args.timeout:g}")
    if not args.precision > 0:
        raise CliError(f"--precision must be > 0, got {args.precision:g}")
    path = _model_arg(args)
    if args.policy_out is not None and not Path(args.policy_out).resolve().parent.is_dir():
        # Fail before a long solve, not after it.
        raise CliError(f"--policy-out {args.policy_out}: directory "
                       f"{Path(args.policy_out).resolve().parent} does not exist")
    from avr.pomdp.model import ModelError
    try:
        _, _, summary = _solve(path, args.timeout, args.precision, args.seed, args.policy_out)
    except ModelError as err:       # the solver refusing this model: the file's fault
        raise CliError(_with_source(str(err), path)) from None
    if args.json:
        _emit_json(summary)
    else:
        gap = (None if summary["lower"] is None or summary["upper"] is None
               else summary["upper"] - summary["lower"])
        rows = [("model", f"{path} ({_describe(summary)})"),
                ("lower bound", _fmt(summary["lower"])), ("upper bound", _fmt(summary["upper"])),
                ("gap", _fmt(gap)), ("alpha vectors", str(summary["num_alpha"])),
                ("solve time", f"{summary['time_s']:.2f} s")]
        if args.policy_out is not None:
            rows.append(("policy", str(args.policy_out)))
        print(_table(rows))
    return 0


def _policy_line(path, vector) -> int:
    """Line of the `vector`-th <Vector> of a .policy file (of <AlphaVector> when None); 0 if unknown."""
    try:
        from lxml import etree
        block = etree.parse(str(path)).getroot().find("AlphaVector")
        if vector is None:
            return int(block.sourceline or 0)
        vectors = [v for v in block if isinstance(v.tag, str)]
        return int(vectors[vector].sourceline or 0)
    except Exception:  # noqa: BLE001 - only decorates a message; the policy was read already
        return 0


def _check_policy(model, alphas, policy_path) -> None:
    """Vectors that do not fit the model: one line "POLICY:LINE: message"."""
    from avr.pomdp.policy import PolicyError, check_alphas
    try:
        check_alphas(model, alphas, source=str(policy_path))
    except PolicyError as err:
        line = _policy_line(policy_path, err.vector) if Path(str(policy_path)).is_file() else 0
        raise CliError(f"{policy_path}:{line}: {err.detail}" if line else str(err)) from None


def _simulate(model, alphas, policy_path, episodes, horizon, seed, lookahead) -> dict:
    _compile_cache()
    import jax
    from avr.pomdp.policy import PolicyError, uncovered_x
    from avr.pomdp.simulate import simulate
    _check_policy(model, alphas, policy_path)
    try:
        missing = uncovered_x(model, alphas)
        if missing:
            shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
            print(f"avr: warning: {policy_path}: no alpha vector for reachable x = {shown} "
                  f"(action 0 is used there)", file=sys.stderr)
        return simulate(model, alphas, jax.random.PRNGKey(seed), episodes=episodes,
                        horizon=horizon, lookahead=lookahead)
    except PolicyError as err:
        raise CliError(_with_source(str(err), policy_path)) from None


def simulate_inputs(model_path: Path, policy_path: Path):
    """Read and cross-check `avr simulate`'s inputs (no JAX): (model, alphas) or CliError."""
    model = _load_model(model_path)
    alphas = _read_policy(policy_path)
    _check_policy(model, alphas, policy_path)
    return model, alphas


def cmd_simulate(args) -> int:
    if args.episodes < 1:
        raise CliError(f"--episodes must be >= 1, got {args.episodes}")
    if args.horizon < 1:
        raise CliError(f"--horizon must be >= 1, got {args.horizon}")
    paths = list(args.paths)
    if args.example is not None:
        if len(paths) != 1:
            raise CliError("simulate: with --example give only POLICY")
        model_path, policy_path = example_path(args.example), _existing_file(paths[0])
    else:
        if len(paths) != 2:
            raise CliError("simulate: give FILE POLICY (or --example NAME POLICY)")
        model_path, policy_path = _existing_file(paths[0]), _existing_file(paths[1])
    model, alphas = simulate_inputs(model_path, policy_path)
    started = time.monotonic()
    result = _simulate(model, alphas, policy_path, args.episodes, args.horizon, args.seed,
                       args.lookahead)
    elapsed = time.monotonic() - started
    out = {"mean": result["mean"], "ci_low": result["ci_low"], "ci_high": result["ci_high"],
           "episodes": result["episodes"]}
    if args.json:
        _emit_json(out)
    else:
        print(_table([
            ("model", f"{model_path} ({_describe(model_sizes(model))})"),
            ("policy", f"{policy_path} ({alphas.num_vectors} alpha vectors, "
                       f"{'one-step lookahead' if args.lookahead else 'greedy'})"),
            ("episodes", f"{result['episodes']} x {args.horizon} steps, seed {args.seed}"),
            ("mean return", f"{result['mean']:.6g} (discounted)"),
            ("95% CI", f"{result['ci_low']:.6g} .. {result['ci_high']:.6g}"),
            ("std", f"{result['std']:.6g}"),
            ("time", f"{elapsed:.2f} s")]))
    return 0


def cmd_convert(args) -> int:
    source = _existing_file(args.input)
    target = Path(args.output)
    _check_suffix(target)
    model = _load_model(source)
    from avr.pomdp.io import save_model
    _write_file(lambda: save_model(model, str(target)), target, "the model")
    print(f"avr: wrote {target}", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------------------------
# Parser and entry point.

def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="avr", description="Solve, simulate and convert POMDP / MOMDP files "
                                             "(Cassandra .pomdp, APPL .pomdpx, SARSOP .policy).")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("solve", help="compute a policy and value bounds at the initial belief")
    p.add_argument("file", nargs="?", metavar="FILE", help=".pomdp or .pomdpx model")
    p.add_argument("--example", choices=sorted(EXAMPLES), help="use a problem shipped with avr")
    p.add_argument("--timeout", type=float, default=60.0, metavar="S",
                   help="solver time limit in seconds (default 60)")
    p.add_argument("--precision", type=float, default=1e-3, metavar="P",
                   help="stop when upper - lower at b0 is below P (default 1e-3)")
    p.add_argument("--policy-out", metavar="F", help="write the alpha vectors as a SARSOP .policy")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="solver seed (default 0)")
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("simulate", help="Monte-Carlo return of a .policy on a model",
                       usage="avr simulate [-h] [--example NAME] [--episodes N] [--horizon H] "
                             "[--seed K] [--lookahead] [--json] FILE POLICY")
    p.add_argument("paths", nargs="*", metavar="FILE POLICY",
                   help="model file and SARSOP .policy file (only POLICY with --example)")
    p.add_argument("--example", choices=sorted(EXAMPLES), help="use a problem shipped with avr")
    p.add_argument("--episodes", type=int, default=1000, metavar="N", help="default 1000")
    p.add_argument("--horizon", type=int, default=100, metavar="H", help="steps, default 100")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="default 0")
    p.add_argument("--lookahead", action="store_true",
                   help="choose actions by one-step lookahead instead of the best alpha vector")
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("convert", help="convert between .pomdp and .pomdpx")
    p.add_argument("input", metavar="IN")
    p.add_argument("output", metavar="OUT")
    p.set_defaults(func=cmd_convert)

    from avr.sweep.cli import add_sweep_parser      # `avr sweep` (docs/sweeps.md)
    add_sweep_parser(sub, CliError)
    return parser


def _version() -> str:
    from avr import __version__
    return f"avr {__version__}"


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _error(message: str, code: int) -> int:
    print(f"avr: error: {_one_line(message)}", file=sys.stderr, flush=True)
    return code


def main(argv=None) -> int:
    """Entry point of the `avr` console script. Returns the exit status."""
    parser = build_parser()

    def run():
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        return int(args.func(args) or 0)
    return guarded(run)


def guarded(call) -> int:
    """Run call() at the command's error boundary: its int result, or an exit status with one
    `avr: error:` line on stderr (2 for bad input, 1 for a bug). main() and the fuzzer use it."""
    try:
        return int(call() or 0)
    except SystemExit as stop:            # --help / --version
        return int(stop.code or 0) if isinstance(stop.code, int) else 0
    except CliError as err:
        return _error(str(err), EXIT_USAGE)
    except KeyboardInterrupt:
        print("avr: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the boundary: one line, never a traceback
        if os.environ.get("AVR_DEBUG"):
            raise
        return _classify(err)


def _classify(err: Exception) -> int:
    """Known error types (parse, model, policy, file) are user errors; the rest are internal."""
    from avr.pomdp.model import ModelError
    names = {c.__name__ for c in type(err).__mro__}
    if "ParseError" in names or isinstance(err, ModelError) or "PolicyError" in names:
        return _error(str(err), EXIT_USAGE)
    if isinstance(err, OSError):
        where = err.filename if err.filename is not None else ""
        return _error(f"{where}: {err.strerror or err}" if where else str(err), EXIT_USAGE)
    return _error(f"internal error ({type(err).__name__}: {err}); rerun with AVR_DEBUG=1 for "
                  f"the traceback", EXIT_INTERNAL)


if __name__ == "__main__":
    sys.exit(main())
