"""Paper 1 experiment runner: config validation (fast) and an end-to-end smoke run (slow)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.vpr import ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]


def test_configs_load_and_bad_keys_are_named(tmp_path):
    for name in ("vpr_small.yaml", "vpr.yaml"):
        cfg = load_config(REPO / "configs" / name)
        assert cfg.scene.route_length == 225 and cfg.scene.num_routes == 4
        assert (cfg.costs.reward_correct, cfg.costs.penalty_wrong) == (100.0, 100.0)
        assert (cfg.costs.image_cost, cfg.costs.move_cost) == (5.0, 15.0)
        assert (cfg.eval.starts, cfg.eval.spacing) == (45, 5) and len(cfg.workspaces) == 3
    bad = tmp_path / "bad.yaml"
    bad.write_text("costs:\n  image_kost: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml.costs.image_kost: unknown key"):
        load_config(bad)
    bad.write_text("mht:\n  hypotheses: many\n")
    with pytest.raises(ConfigError, match=r"mht.hypotheses: expected a number"):
        load_config(bad)
    with pytest.raises(ConfigError, match="domains.test: unknown season"):
        load_config(REPO / "configs" / "vpr_small.yaml", ["domains.test=monsoon"])


@pytest.mark.slow
def test_end_to_end_tiny(tmp_path):
    sets = ["workspaces=[0]", "classifier.epochs=1", "solver.timeout=5", "eval.starts=3",
            "eval.spacing=60", "sweep.image_cost=[5.0]", "sweep.move_cost=[15.0]", "sweep.timeout=2",
            f"cache_dir={tmp_path / 'cache'}"]
    cmd = [sys.executable, "-m", "experiments.vpr", "--config", "configs/vpr_small.yaml",
           "--out", str(tmp_path / "out")] + sum((["--set", s] for s in sets), [])
    subprocess.run(cmd, cwd=REPO, check=True, timeout=1200)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary) == {"WS1"} and set(summary["WS1"]) == {"single", "random", "proposed"}
    assert summary["WS1"]["single"]["mean_observations"] == 1.0
    for f in ("table.md", "table.csv", "sweep.csv", "vpr_tradeoff.png", "vpr_beliefs.png"):
        assert (tmp_path / "out" / f).is_file(), f
