"""Plant mutant i of FILE (issue 23 check of new tests; usage: mutate_plant.py FILE SAMPLE I,J,.. "PYTEST ARGS") (mutate.py's seed-0 draw of --sample N) in $MUTCHECK_TREE (default /tmp/mutcheck5), run pytest ARGS, restore."""
import sys, subprocess, os, shlex
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent))
import mutate
from pathlib import Path
tree = Path(os.environ.get("MUTCHECK_TREE", "/tmp/mutcheck5"))
f, n, idx, args = sys.argv[1], int(sys.argv[2]), [int(s) for s in sys.argv[3].split(",")], sys.argv[4]
ms = mutate.draw({f: mutate.mutants_of(tree / f, f)}, n, 0)
src = (tree / f).read_text()
env = dict(os.environ, PYTHONPATH=str(tree), JAX_PLATFORMS="cpu", AVR_TEST_JAX_CACHE="1")
for i in idx:
    m = ms[i]
    (tree / f).write_text(mutate.apply(src, m))
    try:
        r = subprocess.run(["taskset", "-c", "1", sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *shlex.split(args)],
                           cwd=tree, env=env, capture_output=True, text=True)
    finally:
        (tree / f).write_text(src)
    last = [l for l in r.stdout.splitlines() if "passed" in l or "failed" in l or "error" in l.lower()][-1:]
    print(f"{f}:{m.line} #{i} -> {m.new_text[:60]!r}: {'KILLED' if r.returncode else 'SURVIVED'} {last}", flush=True)
