"""The `avr` command: JSON contracts, one-line errors, solve / simulate / convert on small files."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from avr.cli import EXIT_USAGE, example_path, main

GAMMA = 0.95
# SARSOP's converged Tiger value at b0 (shared/benchmarks/README.md: 19.3711 / 19.3721).
TIGER_VALUE = 19.3711
# Our solver stops at precision 1e-3; 0.01 leaves room for its float32 bounds.
TIGER_VALUE_TOL = 0.01
# float32 discounted sums of ~10 rewards of size 1.
SUM_TOL = 1e-4

SOLVE_KEYS = {"lower", "upper", "time_s", "num_alpha", "states", "actions", "observations"}
SIMULATE_KEYS = {"mean", "ci_low", "ci_high", "episodes"}

TINY_TIGER = """\
discount: 0.95
values: reward
states: tiger-left tiger-right
actions: listen open-left open-right
observations: obs-left obs-right

T: listen
identity
T: open-left
uniform
T: open-right
uniform

O: listen
0.85 0.15
0.15 0.85
O: open-left
uniform
O: open-right
uniform

R: listen : * : * : * -1
R: open-left : tiger-left : * : * -100
R: open-left : tiger-right : * : * 10
R: open-right : tiger-left : * : * 10
R: open-right : tiger-right : * : * -100
"""

ALWAYS_LISTEN_POLICY = """\
<?xml version="1.0" encoding="ISO-8859-1"?>
<Policy version="0.1" type="value" model="tiger.pomdp">
<AlphaVector vectorLength="2" numObsValue="1" numVectors="1">
<Vector action="0" obsValue="0">-20 -20 </Vector>
</AlphaVector>
</Policy>
"""


def run_main(capsys, *argv):
    code = main(list(map(str, argv)))
    out, err = capsys.readouterr()
    return code, out, err


def last_json(out: str) -> dict:
    lines = [ln for ln in out.splitlines() if ln.strip()]
    return json.loads(lines[-1])


def assert_one_line_error(code, err, *fragments):
    assert code == EXIT_USAGE
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("avr: error: "), err
    assert "Traceback" not in err
    for f in fragments:
        assert f in lines[0], (f, err)


@pytest.fixture()
def tiger_file(tmp_path):
    path = tmp_path / "tiger.pomdp"
    path.write_text(TINY_TIGER)
    return path


# ---- no heavy imports, argument errors ------------------------------------------------------

def test_help_is_fast_and_imports_no_jax():
    code = ("import sys, avr.cli; rc = avr.cli.main(['--help']); "
            "print('JAX' if 'jax' in sys.modules else 'NOJAX', rc)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip().splitlines()[-1] == "NOJAX 0"
    assert "solve" in done.stdout and "simulate" in done.stdout and "convert" in done.stdout


def test_bad_arguments_give_one_line_errors(capsys, tiger_file):
    assert_one_line_error(*run_main(capsys, "simulate", tiger_file, "p", "--episodes", "x")[::2],
                          "--episodes", "'x'")
    assert_one_line_error(*run_main(capsys, "frobnicate")[::2], "frobnicate")
    assert_one_line_error(*run_main(capsys, "solve", tiger_file, "--timeout", "-1")[::2],
                          "--timeout")
    assert_one_line_error(*run_main(capsys, "solve")[::2], "FILE")


def test_missing_file_names_the_file(capsys, tmp_path):
    missing = tmp_path / "nope.pomdp"
    assert_one_line_error(*run_main(capsys, "solve", missing, "--json")[::2], str(missing))
    assert_one_line_error(*run_main(capsys, "convert", missing, tmp_path / "x.pomdpx")[::2],
                          str(missing))


# ---- with the parsers and the solver --------------------------------------------------------

def _need(module, name):
    mod = pytest.importorskip(module)
    if not hasattr(mod, name):
        pytest.skip(f"{module}.{name} not written yet")
    return mod


@pytest.fixture()
def io():
    return _need("avr.pomdp.io", "load_model")


@pytest.fixture()
def solver(io):
    return _need("avr.pomdp.solver", "solve")


def test_shipped_tiger_is_the_classic_problem(io):
    from avr.pomdp.model import dense_transition, to_flat
    model = to_flat(io.load_model(str(example_path("tiger"))))
    assert model.discount == pytest.approx(GAMMA)
    t = dense_transition(model)
    np.testing.assert_allclose(t[0], np.eye(2))
    np.testing.assert_allclose(t[1:], 0.5)
    np.testing.assert_allclose(model.observation[0], [[0.85, 0.15], [0.15, 0.85]])
    np.testing.assert_allclose(model.observation[1:], 0.5)
    np.testing.assert_allclose(model.reward, [[-1, -1], [-100, 10], [10, -100]])
    np.testing.assert_allclose(model.initial_belief, [0.5, 0.5])


def test_malformed_file_error_names_file_and_line(io, tmp_path):
    bad = tmp_path / "bad.pomdp"
    lines = TINY_TIGER.splitlines()
    lines[7] = "this is not a pomdp line"           # line 8 of the file
    bad.write_text("\n".join(lines) + "\n")
    # Through the installed console script (what the README runs), else `python -m avr.cli`.
    script = Path(sys.executable).with_name("avr")
    argv = [str(script)] if script.exists() else [sys.executable, "-m", "avr.cli"]
    done = subprocess.run(argv + ["solve", str(bad), "--json"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == EXIT_USAGE
    assert "Traceback" not in done.stderr
    err_lines = done.stderr.strip().splitlines()
    assert len(err_lines) == 1, done.stderr
    assert err_lines[0].startswith(f"avr: error: {bad}:8:"), done.stderr
    assert done.stdout.strip() == ""


def _edit(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


# (file name, content from TINY_TIGER, line the error must name, fragment of the message).
# Line numbers count from 1 in TINY_TIGER: line 14 is "O: listen", 15-16 its matrix; errors of a
# whole matrix (its sum, its length, a value out of range) name the statement's line.
MALFORMED_MODELS = [
    ("badnum.pomdp", lambda t: _edit(t, "0.85 0.15", "0.85 0.1x"), 15, "'0.1x'"),
    ("badname.pomdp", lambda t: _edit(t, "R: open-left : tiger-left", "R: open-left : tiger-up"),
     23, "'tiger-up'"),
    ("badsum.pomdp", lambda t: _edit(t, "0.85 0.15", "0.85 0.25"), 14, "sums to 1.1"),
    ("badaction.pomdp", lambda t: _edit(t, "T: open-right\n", "T: open-middle\n"), 11,
     "'open-middle'"),
    ("truncated.pomdp", lambda t: t[:t.index("0.15 0.85")] + "0.15", 14, "expected 4 numbers"),
    ("negative.pomdp", lambda t: _edit(t, "0.15 0.85", "-0.15 1.15"), 14, "-0.15"),
    ("broken.pomdpx", lambda t: '<?xml version="1.0"?>\n<pomdpx version="0.1">\n'
                                "<Discount>0.95</Discount>\n<Variable>\n</pomdpx>\n", 5,
     "broken XML"),
]


@pytest.mark.parametrize("name, make, line, fragment", MALFORMED_MODELS,
                         ids=[m[0] for m in MALFORMED_MODELS])
def test_malformed_models_give_file_line_errors(io, capsys, tmp_path, name, make, line, fragment):
    bad = tmp_path / name
    bad.write_text(make(TINY_TIGER))
    for argv in (["solve", bad, "--json"], ["convert", bad, tmp_path / "out.pomdpx"]):
        code, out, err = run_main(capsys, *argv)
        assert_one_line_error(code, err, f"{bad}:{line}:", fragment)
        assert out == ""
    assert not (tmp_path / "out.pomdpx").exists()


MALFORMED_POLICIES = [
    ("badnum.policy", _edit(ALWAYS_LISTEN_POLICY, "-20 -20 ", "-20 -2o "), 4, "'-2o'"),
    ("truncated.policy", ALWAYS_LISTEN_POLICY[:ALWAYS_LISTEN_POLICY.index("</Vector>")], 4,
     "broken XML"),
    ("badaction.policy", _edit(ALWAYS_LISTEN_POLICY, 'action="0"', 'action="5"'), 4,
     "action 5, outside [0, 3)"),
    ("badlength.policy", _edit(_edit(ALWAYS_LISTEN_POLICY, 'vectorLength="2"', 'vectorLength="3"'),
                               "-20 -20 ", "-20 -20 -20 "), 3, "length 3 but the model has 2"),
]


@pytest.mark.parametrize("name, text, line, fragment", MALFORMED_POLICIES,
                         ids=[m[0] for m in MALFORMED_POLICIES])
def test_malformed_policies_give_file_line_errors(io, capsys, tiger_file, tmp_path, name, text,
                                                  line, fragment):
    bad = tmp_path / name
    bad.write_text(text)
    code, out, err = run_main(capsys, "simulate", tiger_file, bad, "--json")
    assert_one_line_error(code, err, f"{bad}:{line}:", fragment)
    assert out == ""


def test_format_by_content_not_extension(io, capsys, tiger_file, tmp_path):
    """SARSOP picks its parser by content: a Cassandra file named .txt or .pomdpx and a POMDPX
    document named .pomdp load; content that is neither is one line naming the file."""
    from avr.pomdp.model import dense_transition, to_flat
    reference = to_flat(io.load_model(str(tiger_file)))
    as_txt = tmp_path / "tiger.txt"
    as_txt.write_text(TINY_TIGER)
    as_pomdpx = tmp_path / "cassandra.pomdpx"
    as_pomdpx.write_text(TINY_TIGER)
    real_pomdpx = tmp_path / "real.pomdpx"
    assert run_main(capsys, "convert", tiger_file, real_pomdpx)[0] == 0
    xml_as_pomdp = tmp_path / "xml.pomdp"
    xml_as_pomdp.write_bytes(real_pomdpx.read_bytes())
    for path in (as_txt, as_pomdpx, xml_as_pomdp):
        out = tmp_path / f"{path.stem}_out.pomdp"
        code, _, err = run_main(capsys, "convert", path, out)
        assert code == 0, err
        model = to_flat(io.load_model(str(out)))
        np.testing.assert_allclose(dense_transition(model), dense_transition(reference), atol=1e-6)
        np.testing.assert_allclose(model.reward, reference.reward, atol=1e-5)
    assert io.model_format(str(xml_as_pomdp)) == ".pomdpx"
    assert io.model_format(str(as_pomdpx)) == ".pomdp"
    junk = tmp_path / "junk.pomdp"
    junk.write_text("hello world\n")
    assert_one_line_error(*run_main(capsys, "solve", junk)[::2], f"{junk}:1:",
                          "unknown model format")


def test_comment_only_and_empty_files_name_the_file(io, capsys, tmp_path):
    for name, text in (("comment.pomdp", "#" * 40), ("comments.pomdp", "# a\n#b\n\n"),
                       ("empty.pomdpx", "")):
        path = tmp_path / name
        path.write_text(text)
        code, _, err = run_main(capsys, "convert", path, tmp_path / "o.pomdpx")
        assert_one_line_error(code, err, f"{path}:1:", "no statements")
        assert "internal error" not in err


def test_discount_one_refusal_names_file_and_line(io, capsys, tmp_path):
    path = tmp_path / "undiscounted.pomdp"
    path.write_text(TINY_TIGER.replace("discount: 0.95", "discount: 1.0"))
    code, out, err = run_main(capsys, "solve", path, "--json", "--timeout", "5")
    assert_one_line_error(code, err, f"{path}:1:", "discount")
    assert out == ""


def test_unwritable_output_is_one_line(io, capsys, tiger_file, tmp_path):
    target = tmp_path / "no" / "such" / "dir.pomdpx"
    assert_one_line_error(*run_main(capsys, "convert", tiger_file, target)[::2], str(target),
                          "cannot write")


def test_wrong_extension_and_missing_files(io, capsys, tiger_file, tmp_path):
    assert_one_line_error(*run_main(capsys, "convert", tiger_file, tmp_path / "o.yaml")[::2],
                          "o.yaml", "'.yaml'")
    assert not (tmp_path / "o.yaml").exists()
    missing = tmp_path / "none.policy"
    assert_one_line_error(*run_main(capsys, "simulate", tiger_file, missing)[::2], str(missing),
                          "no such file")
    assert_one_line_error(*run_main(capsys, "solve", tmp_path)[::2], str(tmp_path), "not a file")
    assert_one_line_error(*run_main(capsys, "solve", tiger_file, "--policy-out",
                                    tmp_path / "no" / "p.policy")[::2], "--policy-out",
                          "does not exist")
    # A model file given as the policy: reported as the policy's fault, with its line.
    assert_one_line_error(*run_main(capsys, "simulate", tiger_file, tiger_file)[::2],
                          f"{tiger_file}:1:", "broken XML")


def test_readme_command_json_contract_and_policy(solver, io, capsys, tmp_path):
    """The README's first command, `avr solve --example tiger --json` (plus --policy-out, and a
    --timeout that only guards a loaded machine: the solver stops at --precision, and its clock
    counts jit compilation), then `avr simulate` of the policy it wrote."""
    policy = tmp_path / "tiger.policy"
    code, out, err = run_main(capsys, "solve", "--example", "tiger", "--json", "--timeout", "150",
                              "--policy-out", policy)
    assert code == 0, err
    result = last_json(out)
    assert set(result) == SOLVE_KEYS
    assert (result["states"], result["actions"], result["observations"]) == (2, 3, 2)
    assert result["lower"] <= result["upper"] + 1e-6
    assert result["lower"] == pytest.approx(TIGER_VALUE, abs=TIGER_VALUE_TOL)
    assert result["upper"] == pytest.approx(TIGER_VALUE, abs=TIGER_VALUE_TOL)
    assert result["time_s"] > 0
    assert result["num_alpha"] == io.read_policy(str(policy)).num_vectors >= 1

    # The greedy policy's simulated return must agree with its own bounds (the 100-step
    # truncation costs at most gamma^100 * 20 ~ 0.12 here; 4 standard errors of noise).
    code, out, err = run_main(capsys, "simulate", example_path("tiger"), policy,
                              "--episodes", "2000", "--json", "--seed", "3")
    assert code == 0, err
    sim = last_json(out)
    assert set(sim) == SIMULATE_KEYS and sim["episodes"] == 2000
    assert sim["ci_low"] < sim["mean"] < sim["ci_high"]
    se = (sim["ci_high"] - sim["mean"]) / 1.96
    assert result["lower"] - 0.12 - 4 * se < sim["mean"] < result["upper"] + 4 * se


def test_issue_example_reward_over_observation_solves_to_50(solver, io, capsys, tmp_path):
    """T uniform, O identity, `R: * : * : * : 1 10`, discount 0.9: every step pays 5 in
    expectation, so the value is 5 / (1 - 0.9) = 50 (the first-slot reward bug gave 0 / 0)."""
    path = tmp_path / "route.pomdp"
    path.write_text("discount: 0.9\nvalues: reward\nstates: 2\nactions: 1\nobservations: 2\n"
                    "T: 0\nuniform\nO: 0\nidentity\nR: * : * : * : 1  10\n")
    code, out, err = run_main(capsys, "solve", path, "--json", "--timeout", "60")
    assert code == 0, err
    result = last_json(out)
    assert set(result) == SOLVE_KEYS
    assert result["lower"] == pytest.approx(50.0, abs=1e-3)
    assert result["upper"] == pytest.approx(50.0, abs=1e-3)


def test_simulate_hand_written_policy_closed_form(io, capsys, tiger_file, tmp_path):
    policy = tmp_path / "listen.policy"
    policy.write_text(ALWAYS_LISTEN_POLICY)
    argv = ["simulate", tiger_file, policy, "--episodes", "10", "--horizon", "10"]
    code, out, err = run_main(capsys, *argv, "--json")
    assert code == 0, err
    sim = last_json(out)
    assert sim["mean"] == pytest.approx(-(1 - GAMMA ** 10) / (1 - GAMMA), abs=SUM_TOL)
    assert sim["ci_low"] == pytest.approx(sim["mean"], abs=SUM_TOL)   # no variance at all
    assert sim["episodes"] == 10
    code, out, _ = run_main(capsys, *argv)
    assert code == 0 and "mean return" in out and "-8.02" in out   # the table without --json


def test_convert_roundtrip(io, capsys, tiger_file, tmp_path):
    from avr.pomdp.model import dense_transition, to_flat
    pomdpx = tmp_path / "tiger.pomdpx"
    back = tmp_path / "back.pomdp"
    assert run_main(capsys, "convert", tiger_file, pomdpx)[0] == 0
    assert run_main(capsys, "convert", pomdpx, back)[0] == 0
    models = [to_flat(io.load_model(str(p))) for p in (tiger_file, pomdpx, back)]
    for m in models[1:]:
        np.testing.assert_allclose(dense_transition(m), dense_transition(models[0]), atol=1e-6)
        np.testing.assert_allclose(m.observation, models[0].observation, atol=1e-6)
        np.testing.assert_allclose(m.reward, models[0].reward, atol=1e-5)
        assert m.discount == pytest.approx(models[0].discount)
    code, _, err = run_main(capsys, "convert", tiger_file, tmp_path / "x.txt")
    assert_one_line_error(code, err, "x.txt")


def test_simulate_momdp_pomdpx_matches_library(io, capsys, tmp_path):
    """A mixed-observability model through .pomdpx and a multi-obsValue .policy: the command
    reports exactly what avr.pomdp.simulate computes with the same seed."""
    import jax
    from avr.pomdp.model import AlphaVectors, MOMDP, make_momdp
    from avr.pomdp.simulate import simulate
    rng = np.random.default_rng(5)
    a, x, y, o, k = 2, 3, 2, 2, 2
    prob = rng.random((a, x, y, k)) + 0.2
    obs = rng.random((a, x, y, o)) + 0.1
    model = make_momdp(rng.integers(0, x, (a, x, y, k)), rng.integers(0, y, (a, x, y, k)),
                       prob / prob.sum(-1, keepdims=True), obs / obs.sum(-1, keepdims=True),
                       np.round(rng.normal(size=(a, x, y)) * 3, 3), np.array([0.5, 0.5, 0.0]),
                       np.full((x, y), 0.5), 0.9)
    path = tmp_path / "tiny.pomdpx"
    io.save_model(model, str(path))
    loaded = io.load_model(str(path))
    assert isinstance(loaded, MOMDP) and (loaded.num_x, loaded.num_y) == (x, y)
    alphas = AlphaVectors(values=np.round(rng.normal(size=(6, y)) * 4, 3).astype(np.float32),
                          action=np.array([0, 1, 1, 0, 1, 0], np.int32),
                          x=np.array([0, 0, 1, 1, 2, 2], np.int32))
    policy = tmp_path / "tiny.policy"
    io.write_policy(alphas, str(policy), model=model)
    code, out, err = run_main(capsys, "simulate", path, policy, "--episodes", "300",
                              "--horizon", "12", "--seed", "9", "--json")
    assert code == 0, err
    sim = last_json(out)
    ref = simulate(loaded, io.read_policy(str(policy)), jax.random.PRNGKey(9), episodes=300,
                   horizon=12)
    for key in SIMULATE_KEYS:
        assert sim[key] == pytest.approx(ref[key], rel=1e-9, abs=1e-9), key
