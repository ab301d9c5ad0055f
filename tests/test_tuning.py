"""experiments.tuning (the gradient-vs-grid driver of the diff_tuning runners) on objectives
whose maximiser is known in closed form."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import tuning

PEAK = np.array([1.3, -0.7])
OPT_TOL = 1e-3          # Adam with a decayed step size on a smooth concave bowl


def bowl(p):
    """Concave, maximum 2.0 at PEAK, unequal curvatures (Adam's per-coordinate scaling)."""
    d = p - jnp.asarray(PEAK)
    return 2.0 - d[0] ** 2 - 10.0 * d[1] ** 2


def test_multistart_adam_finds_the_peak_and_respects_the_bounds():
    with jax.enable_x64(True):
        starts = np.array([[0.0, 0.0], [3.0, 2.0]])
        res = tuning.multistart_adam(bowl, starts, steps=200, rate=0.3, final_rate=1e-3)
        np.testing.assert_allclose(res.best_point, PEAK, atol=OPT_TOL)
        assert res.best_value == pytest.approx(2.0, abs=OPT_TOL ** 2 * 10)
        assert res.trace.shape == (201, 2, 3)
        np.testing.assert_allclose(res.trace[0, :, :2], starts)
        np.testing.assert_allclose(res.trace[0, :, 2], [bowl(jnp.asarray(s)) for s in starts])
        # the box [0, inf): the constrained maximum of the bowl is (1.3, 0)
        boxed = tuning.multistart_adam(bowl, starts, steps=200, rate=0.3, final_rate=1e-3,
                                       lower=0.0)
        assert np.all(boxed.trace[..., :2] >= 0.0)
        np.testing.assert_allclose(boxed.best_point, [PEAK[0], 0.0], atol=OPT_TOL)
        # vmapped starts give the same trace
        together = tuning.multistart_adam(bowl, starts, steps=200, rate=0.3, final_rate=1e-3,
                                          vmap_starts=True)
        np.testing.assert_allclose(together.trace, res.trace, rtol=1e-9, atol=1e-12)


def test_grid_search_and_the_criterion():
    with jax.enable_x64(True):
        axis_0, axis_1 = np.linspace(0.0, 2.0, 11), np.linspace(-2.0, 0.0, 11)
        grid = tuning.grid_search(bowl, axis_0, axis_1)
        a, b = np.meshgrid(axis_0, axis_1, indexing="ij")
        want = 2.0 - (a - PEAK[0]) ** 2 - 10.0 * (b - PEAK[1]) ** 2
        np.testing.assert_allclose(grid.values, want, rtol=1e-12)
        np.testing.assert_allclose(grid.best_point, [1.2, -0.8])
        spacing = (0.2, 0.2)
        near = tuning.AdamResult(best_point=np.array([1.35, -0.95]), best_value=-1.0,
                                 trace=None, seconds=1.0, compile_seconds=0.0)
        far = near._replace(best_point=np.array([0.5, -0.7]), best_value=1.0, seconds=1e9)
        better = far._replace(best_value=float(bowl(jnp.asarray(PEAK))))
        assert tuning.criterion(near, grid, spacing)["reaches"]             # within a spacing
        assert not tuning.criterion(far, grid, spacing)["reaches"]          # 3.5 spacings off
        assert tuning.criterion(better, grid, spacing)["reaches"]           # a better value
        assert not tuning.criterion(far, grid, spacing)["faster"]
        np.testing.assert_allclose(tuning.criterion(far, grid, spacing)["grid_steps"],
                                   [3.5, 0.5])
    np.testing.assert_allclose(tuning.quadrant_centres((0, 20), (0, 40)),
                               [[5, 10], [5, 30], [15, 10], [15, 30]])
    np.testing.assert_allclose(tuning.step_sizes(2.0, 0.02, 3)[:, 0], [2.0, 0.2, 0.02])
