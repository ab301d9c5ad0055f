"""Make tests/data/aor_fpfh_open3d.npz: FPFH computed by Open3D, the reference for
tests/test_aor_perception_fpfh.py.

Needs only numpy and open3d (NOT a dependency of avr); it was run once in a throwaway venv:
    python3 -m venv /tmp/o3dvenv && /tmp/o3dvenv/bin/pip install open3d numpy
    LD_LIBRARY_PATH=<dir with libusb-1.0.so.0> /tmp/o3dvenv/bin/python tests/data/make_aor_fpfh_open3d.py
(open3d 0.20.0, Python 3.11; its wheel links libusb-1.0, taken from Debian's libusb-1.0-0 .deb.)

Clouds (metres, normals given explicitly):
  random:  80 points uniform in a 6 cm cube, random unit normals.
  surface: 300 points: a jittered flat patch (z = 0, normal +z exactly: tie cases of the pair
           feature) joined to a half cylinder of radius 3 cm (analytic normals).
"""
from pathlib import Path

import numpy as np
import open3d as o3d

OUT = Path(__file__).resolve().parent / "aor_fpfh_open3d.npz"


def clouds():
    rng = np.random.default_rng(20090512)
    p1 = rng.random((80, 3)) * 0.06
    n1 = rng.normal(size=(80, 3))
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    # flat patch x in [-0.06, 0], y in [0, 0.06]
    gx, gy = np.meshgrid(np.linspace(-0.06, -0.004, 10), np.linspace(0, 0.06, 15))
    flat = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    flat[:, :2] += rng.uniform(-0.001, 0.001, size=(len(flat), 2))
    nflat = np.tile([0.0, 0.0, 1.0], (len(flat), 1))
    # half cylinder axis y, radius 0.03, centred x = 0.03, z = 0 -> joins the patch at x = 0
    th = rng.uniform(0, np.pi, 150)
    y = rng.uniform(0, 0.06, 150)
    cyl = np.stack([0.03 - 0.03 * np.cos(th), y, 0.03 * np.sin(th)], 1)
    ncyl = np.stack([-np.cos(th), np.zeros_like(th), np.sin(th)], 1)
    p2 = np.concatenate([flat, cyl])
    n2 = np.concatenate([nflat, ncyl])
    return {"random": (p1, n1), "surface": (p2, n2)}


def main():
    out = {}
    for name, (p, n) in clouds().items():
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(p)
        pc.normals = o3d.utility.Vector3dVector(n)
        out[f"{name}_points"] = p
        out[f"{name}_normals"] = n
        for radius in (0.02, 0.04):
            f = o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamRadius(radius))
            out[f"{name}_r{int(radius * 1000)}"] = np.asarray(f.data).T.copy()
        f = o3d.pipelines.registration.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(0.04, 12))
        out[f"{name}_r40_nn12"] = np.asarray(f.data).T.copy()
    out["open3d_version"] = np.array(o3d.__version__)
    np.savez_compressed(OUT, **out)
    print(f"wrote {OUT}: {sorted(out)}")


if __name__ == "__main__":
    main()
