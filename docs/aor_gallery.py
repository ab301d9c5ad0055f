"""Render docs/img/aor_objects.png: every object class of avr.aor.objects, ray cast by avr.aor.sensor.

Run: .venv/bin/python docs/aor_gallery.py   (about 5 s on one CPU core)
"""
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from avr.aor import geometry, objects, sensor

OUT = Path(__file__).resolve().parent / "img" / "aor_objects.png"


def main():
    classes = objects.catalogue()
    intr = sensor.Intrinsics.d415(240, 180, hfov_deg=40.0)
    light = np.array([0.4, -0.5, 0.75])
    light /= np.linalg.norm(light)
    cols = 6
    rows = int(np.ceil(len(classes) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 2.0 * rows))
    for ax in axes.ravel():
        ax.axis("off")
    for i, cls in enumerate(classes):
        # Yaw 30 deg so that handles/spouts (+x at yaw 0) are visible; camera at 45 deg elevation.
        scene = objects.make_scene([(i, 0.0, 0.0, np.deg2rad(30.0))])
        size = max(cls.height, 2 * cls.footprint_radius)
        target = np.array([0.0, 0.0, 0.4 * cls.height])
        pose = sensor.viewpoint_pose(np.deg2rad(-60), np.deg2rad(35), 2.6 * size + 0.1, target)
        img = sensor.render(scene, pose, intr)
        shade = np.clip(np.abs(img.normals @ light), 0, 1)
        rgb = np.ones(img.depth.shape + (3,))
        obj = img.labels == 0
        table = img.labels == sensor.LABEL_TABLE
        rgb[table] = 0.85
        rgb[obj] = (0.25 + 0.75 * shade[obj])[:, None] * np.array([0.55, 0.7, 1.0])
        ax = axes.ravel()[i]
        ax.imshow(rgb)
        ax.set_title(f"{i}: {cls.name}" + (" (sym)" if cls.symmetric else ""), fontsize=9)
    fig.suptitle("avr.aor object classes (ray cast, yaw 30 deg; 'sym': rotationally symmetric)", fontsize=11)
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=80)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
