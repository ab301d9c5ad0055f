"""avr.aor.geometry's quaternion helpers against SciPy's Rotation (an independent implementation):
matrix -> quaternion on rotations that reach each of Shepperd's four branches, the matrix back,
and quaternion_conjugate as the inverse rotation."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from avr.aor import geometry as G


def _wxyz(rot: Rotation) -> np.ndarray:
    x, y, z, w = rot.as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


# Rotations by 170 degrees about x, y, z have trace < 0 with m[0,0], m[1,1], m[2,2] the largest
# diagonal entry in turn: the three negative-trace branches; small ones the positive-trace branch.
BRANCHES = [Rotation.from_rotvec(np.deg2rad(170) * np.array(a) / np.linalg.norm(a))
            for a in ([1, 0.1, 0.05], [0.1, 1, 0.05], [0.05, 0.1, 1])] + \
           [Rotation.from_rotvec([0.2, -0.1, 0.3])]


@pytest.mark.parametrize("rot", BRANCHES + list(Rotation.random(20, random_state=3)))
def test_matrix_to_quaternion_matches_scipy(rot):
    m = rot.as_matrix()
    q = G.matrix_to_quaternion(m)
    np.testing.assert_allclose(q, _wxyz(rot), atol=1e-12)
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
    np.testing.assert_allclose(G.quaternion_to_matrix(q), m, atol=1e-12)


def test_branches_are_the_ones_meant():
    diag = [np.diag(r.as_matrix()) for r in BRANCHES]
    assert all(np.trace(r.as_matrix()) < 0 for r in BRANCHES[:3])
    assert [int(np.argmax(d)) for d in diag[:3]] == [0, 1, 2]
    assert np.trace(BRANCHES[3].as_matrix()) > 0


def test_conjugate_is_the_inverse_rotation():
    for rot in Rotation.random(5, random_state=4):
        q = _wxyz(rot)
        np.testing.assert_allclose(G.quaternion_to_matrix(G.quaternion_conjugate(q)),
                                   rot.inv().as_matrix(), atol=1e-12)
        np.testing.assert_allclose(G.quaternion_conjugate(list(q)), q * [1, -1, -1, -1])


def test_bad_shape_is_refused():
    with pytest.raises(ValueError, match=r"matrix_to_quaternion: expected a \[3, 3\] matrix"):
        G.matrix_to_quaternion(np.eye(4))
