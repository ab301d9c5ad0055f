"""Plant one bug at a time in /tmp/plant (a copy of the tree), run the named tests, restore."""
import subprocess, sys, os
PLANTS = [
    ("aor survivor requires", "avr/aor/task.py", '"as the paper requires K(r_hat, r) < K*")', '"XXas the paper requires K(r_hat, r) < K*XX")', "tests/test_mutation_kills.py -k mis_shaped"),
    ("aor survivor decision msg", "avr/aor/task.py", 'f"decision must be [G, H={h}], got {decision.shape}"', 'f"XXdecision must be [G, H={h}], got {decision.shape}XX"', "tests/test_mutation_kills.py -k mis_shaped"),
    ("aor survivor decide obs", "avr/aor/task.py", "observation[v:, :, :, 0] = 1.0", "observation[v:, :, :, 1] = 1.0", "tests/test_mutation_kills.py -k first_symbol"),
    ("policy survivor entry", "avr/pomdp/io/policy_xml.py", 'f"entry index {i} >= vectorLength "', 'f"XXentry index {i} >= vectorLength XX"', "tests/test_mutation_kills.py -k sparse_entry"),
    ("policy survivor quote", "avr/pomdp/io/policy_xml.py", """('"', "&quot;")""", """('XX"XX', "&quot;")""", "tests/test_mutation_kills.py -k sparse_entry"),
    ("policy survivor tag", "avr/pomdp/io/policy_xml.py", 'f"unexpected <{vec.tag}> in <AlphaVector>"', 'f"XXunexpected <{vec.tag}> in <AlphaVector>XX"', "tests/test_mutation_kills.py -k policy_reader"),
    ("policy survivor obsvalue", "avr/pomdp/io/policy_xml.py", 'f"obsValue={x} but numObsValue={num_x}"', 'f"XXobsValue={x} but numObsValue={num_x}XX"', "tests/test_mutation_kills.py -k policy_reader"),
    ("cassandra survivor message", "avr/pomdp/io/cassandra.py", 'f"T block of {size} non-zeros is too large for a sparse model"',
     'f"XXT block of {size} non-zeros is too large for a sparse modelXX"', "tests/test_mutation_kills.py -k too_large"),
    ("cassandra survivor comment stop", "avr/pomdp/io/cassandra.py", "stop = np.where(stop < newlines.size,",
     "stop = np.where(stop <= newlines.size,", "tests/test_mutation_kills.py -k last_line"),
    ("model survivor axes", "avr/pomdp/model.py", "        self.axes = tuple(axes)", "        self.axes = None",
     "tests/test_mutation_kills.py -k fields"),
    ("model survivor array name", "avr/pomdp/model.py", 'must have one shape [A, X, Y, K]",\n                             array="next_x")',
     'must have one shape [A, X, Y, K]",\n                             array="XXnext_xXX")', "tests/test_mutation_kills.py -k fields"),
    ("model survivor x_names leaf", "avr/pomdp/model.py", "    x_names: tuple = struct.field(pytree_node=False, default=())",
     "    x_names: tuple = None", "tests/test_mutation_kills.py -k static_metadata"),
    ("model survivor property", "avr/pomdp/model.py", "    @property\n    def num_observations(self) -> int:\n        return int(self.observation.shape[-1])",
     "    def num_observations(self) -> int:\n        return int(self.observation.shape[-1])", "tests/test_mutation_kills.py -k static_metadata"),
    ("mht survivor vote key", "avr/vpr/mht.py", "key = counts * (NUM_PAPER_ACTIONS + 1) - rank",
     "key = counts * (NUM_PAPER_ACTIONS - 1) - rank", "tests/test_mutation_kills.py -k vote_one"),
    ("mht survivor horizon owners", "avr/vpr/mht.py", "g = g + (cells + 1) * jnp.minimum(moves_made, horizon)",
     "g = g + (cells + 2) * jnp.minimum(moves_made, horizon)", "tests/test_mutation_kills.py -k step_capped"),
    ("belief fallback unnormalised", "avr/pomdp/belief.py",
     "fallback = jnp.where(mass > 0, _safe_divide(predicted, mass), prior)",
     "fallback = jnp.where(mass > 0, predicted, prior)", "tests/test_mutation_kills.py -k zero_evidence"),
    ("mht any instead of all", "avr/vpr/mht.py",
     "(positions, route_length).all(0)", "(positions, route_length).any(0)",
     "tests/test_mutation_kills.py -k mht"),
    ("aor move cost transposed", "avr/aor/task.py",
     "-(move_cost.T + view_cost[:, None])", "-(move_cost + view_cost[:, None])",
     "tests/test_mutation_kills.py -k aor"),
    ("manipulability floor dropped", "avr/robot/arm.py",
     "j_m = 1.0 / xp.maximum(terms.manipulability, man_floor)", "j_m = 1.0 / terms.manipulability",
     "tests/test_mutation_kills.py -k manipulability"),
    ("point capping drops the b0 point", "avr/pomdp/solver.py",
     "    if starts is not None and len(pv):\n        for x, b in zip(*starts):",
     "    if False:\n        for x, b in zip(*starts):",
     "tests/test_mutation_kills.py -k point_capping"),
]
only = sys.argv[1:] 
for name, path, old, new, tests in PLANTS:
    if only and not any(o in name for o in only):
        continue
    p = os.path.join("/tmp/plant", path)
    src = open(p).read()
    assert src.count(old) >= 1, (name, src.count(old))
    open(p, "w").write(src.replace(old, new, 1))
    try:
        r = subprocess.run(f"/work/main/.venv/bin/python -m pytest -q -p no:cacheprovider {tests}",
                           shell=True, cwd="/tmp/plant", capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH="/tmp/plant", JAX_PLATFORMS="cpu"))
        last = r.stdout.strip().splitlines()[-1]
        print(f"{name}: {'KILLED' if r.returncode else 'SURVIVED'} ({last})", flush=True)
    finally:
        open(p, "w").write(src)
