"""Regenerate the results tables of docs/vpr.md and docs/aor.md from docs/results/*/summary.json.

    .venv/bin/python scripts/make_tables.py [--check]

Calls experiments.tables_vpr.main and experiments.tables_aor.main (each paper owns its script);
--check exits non-zero if a doc is out of date.
"""
import importlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rc = 0
    for name in ("experiments.tables_vpr", "experiments.tables_aor"):
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            print(f"make_tables: {name} not present, skipped", file=sys.stderr)
            continue
        rc = max(rc, mod.main(argv))
    return rc


if __name__ == "__main__":
    sys.exit(main())
