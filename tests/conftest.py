"""Shared test set-up: CPU jit, a persistent compilation cache, and the --runslow flag."""
import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = Path(__file__).resolve().parents[1]
# The standard problems: $AVR_BENCHMARKS if set, else ../shared/benchmarks next to the checkout
# (CI clones with shared/ beside it).
BENCHMARKS = Path(os.environ.get("AVR_BENCHMARKS") or REPO.parent / "shared" / "benchmarks")


def pytest_configure(config):
    import jax
    # Compiled programs are cached across test runs (MJX compiles take tens of seconds on CPU).
    jax.config.update("jax_compilation_cache_dir", str(REPO / ".cache" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    config.addinivalue_line("markers", "slow: heavier cases, run with --runslow")


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run slow tests")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: pass --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def benchmarks_dir() -> Path:
    if not BENCHMARKS.is_dir():
        pytest.skip(f"benchmark problems not found at {BENCHMARKS} (set AVR_BENCHMARKS)")
    return BENCHMARKS
