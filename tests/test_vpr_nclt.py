"""NCLT loader on a tiny sample fabricated in the dataset's layout (../shared/reference/nclt.md)."""
import cv2
import numpy as np
import pytest

from avr.vpr import nclt

SESSION = "2012-03-31"
T0 = 1333200000000000                       # utime (microseconds) of the first image


def _write_tiff(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture()
def sample(tmp_path):
    """20 small sideways images at 5 Hz along a straight 1 m/s path, ground truth at 10 Hz, a NaN row."""
    root = tmp_path / "nclt"
    cam = root / SESSION / "lb3" / "Cam5"
    utimes = T0 + np.arange(20) * 200_000 + 3_000           # images 3 ms after a pose
    for i, u in enumerate(utimes):
        img = np.full((12, 8, 3), 10 * i, np.uint8)         # value encodes the image index
        _write_tiff(cam / f"{u}.tiff", img)
    t = T0 + np.arange(45) * 100_000
    rows = [f"{u},{(u - T0) * 1e-6:.6f},0.0,0.0,0.0,0.0,0.0" for u in t]
    rows.insert(7, f"{T0 + 650_000},nan,nan,nan,nan,nan,nan")
    (root / SESSION / f"groundtruth_{SESSION}.csv").write_text("\n".join(rows) + "\n")
    return root, utimes


def test_list_and_ground_truth(sample):
    root, utimes = sample
    u, paths = nclt.list_images(root, SESSION, camera=5)
    assert (u == np.sort(utimes)).all() and len(paths) == 20
    gt = nclt.read_ground_truth(nclt.ground_truth_path(root, SESSION))
    assert gt.shape == (45, 7) and np.isfinite(gt).all()         # NaN row dropped
    idx, dt = nclt.nearest_pose(u, gt)
    # brute force nearest in time
    ref = np.abs(gt[:, 0][None, :] - u[:, None]).argmin(1)
    assert (idx == ref).all() and np.allclose(dt, 0.003)


def test_workspace_routes_by_distance(sample):
    root, _ = sample
    imgs, meta = nclt.load_workspace(root, SESSION, camera=5, num_routes=2, route_length=3, size=4)
    assert imgs.shape == (2, 3, 4, 4, 3)
    # the images lie every 0.2 m over 3.8 m: routes of 1.9 m, targets at (j + 0.5) / 3 * 1.9 m
    d = np.arange(20) * 0.2
    targets = np.arange(2)[:, None] * 1.9 + (np.arange(3) + 0.5)[None] / 3 * 1.9
    expect = np.abs(d[None, None, :] - targets[..., None]).argmin(-1)     # [2, 3] nearest image
    np.testing.assert_allclose(meta["distance"], d[expect], atol=1e-6)
    assert (imgs[..., 0].mean(axis=(-1, -2)) == 10 * expect).all()       # right images were loaded
    with pytest.raises(nclt.NCLTError, match="outside the trajectory"):
        nclt.load_workspace(root, SESSION, num_routes=2, route_length=3, length_m=100.0)


def test_full_size_image_is_rotated_clockwise(tmp_path):
    img = np.zeros(nclt.NATIVE_SHAPE, np.uint8)              # as stored: 1232 rows x 1616 cols
    img[:40, :20] = (255, 0, 0)                              # red block at the top-left corner
    path = tmp_path / SESSION / "lb3" / "Cam5" / f"{T0}.tiff"
    _write_tiff(path, img)
    up = nclt.load_image(path)
    assert up.shape == (1616, 1232, 3)
    np.testing.assert_array_equal(up, np.rot90(img, k=-1))   # 90 degrees clockwise
    assert (up[:20, -40:] == (255, 0, 0)).all()              # top-left goes to the top-right
    u, _ = nclt.list_images(tmp_path, SESSION, 5)
    assert u.tolist() == [T0]


def test_errors_name_the_file(tmp_path):
    with pytest.raises(nclt.NCLTError, match="no such image folder"):
        nclt.list_images(tmp_path, SESSION, 5)
    bad = tmp_path / "gt.csv"
    bad.write_text("1,2,3,4,5,6,7\n1,2,3\n")
    with pytest.raises(nclt.NCLTError, match="gt.csv:2"):
        nclt.read_ground_truth(bad)
