"""Figures for docs/robot.md: the viewpoint hemisphere coloured by J_E and J_M, and MuJoCo
offscreen renderings of the arm at a few viewpoints (with the eye-in-hand camera's image).

    MUJOCO_GL=egl python -m avr.robot.figures --out docs/img [--views 60] [--restarts 16]

Writes OUT/robot_viewpoints_je.png, OUT/robot_viewpoints_jm.png, OUT/robot_render.png (the last
only where an OpenGL backend works: MUJOCO_GL=egl or osmesa) and OUT/robot_viewpoints.csv.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np


def log(msg: str) -> None:
    print(f"[robot.figures] {msg}", file=sys.stderr, flush=True)


def plot_hemisphere(views, table, values, label: str, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ok = table.reachable
    p = views.position
    fig = plt.figure(figsize=(7.5, 6))
    ax = fig.add_subplot(111, projection="3d")
    sc = ax.scatter(p[ok, 0], p[ok, 1], p[ok, 2], c=values[ok], cmap="viridis", s=40,
                    depthshade=False)
    ax.scatter(p[~ok, 0], p[~ok, 1], p[~ok, 2], c="lightgrey", marker="x", s=30,
               label=f"unreachable ({(~ok).sum()})")
    c = views.centre
    ax.scatter(*c, c="red", s=60, marker="*", label="object centre")
    ax.scatter(0, 0, 0, c="black", s=80, marker="s", label="robot base")
    for k in np.flatnonzero(ok):           # short optical-axis ticks
        a = p[k] + 0.08 * views.rotation[k][:, 2]
        ax.plot([p[k, 0], a[0]], [p[k, 1], a[1]], [p[k, 2], a[2]], c="grey", lw=0.5)
    fig.colorbar(sc, ax=ax, shrink=0.6, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_box_aspect((np.ptp(np.r_[p[:, 0], 0]), np.ptp(np.r_[p[:, 1], 0]),
                       np.ptp(np.r_[p[:, 2], 0])))
    ax.view_init(elev=25, azim=-60)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scene_xml(payload: str, centre) -> str:
    """The arm's MJCF plus a table top and a small object (a red cylinder) at the centre."""
    from avr.robot.mjcf import panda_mjcf
    c = np.asarray(centre)
    extra = (f'    <geom name="table" type="box" pos="{c[0]} {c[1]} -0.01" size="0.55 0.7 0.01" '
             f'rgba="0.55 0.4 0.3 1" contype="0" conaffinity="0"/>\n'
             f'    <geom name="object" type="cylinder" pos="{c[0]} {c[1]} {c[2]}" '
             f'size="0.035 {max(c[2], 0.02)}" rgba="0.85 0.15 0.1 1" contype="0" '
             f'conaffinity="0"/>\n'
             f'    <camera name="overview" pos="1.5 -1.25 1.05" xyaxes="0.64 0.77 0 -0.33 0.27 0.9"'
             f' fovy="45"/>\n')
    xml = panda_mjcf(payload).replace("  <worldbody>\n", "  <worldbody>\n" + extra, 1)
    # The table top is the base plane (z = 0); the floor goes 0.75 m below it.
    xml = xml.replace('<geom name="floor" type="plane"', '<geom name="floor" type="plane" '
                      'pos="0 0 -0.75"', 1)
    return xml.replace('<global offwidth="640" offheight="480"/>',
                       '<global offwidth="640" offheight="480"/><quality shadowsize="2048"/>')


def render_views(payload: str, centre, qs, path: Path) -> bool:
    """2 x K panel: overview of the arm at each q (top), the wrist camera's image (bottom)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import mujoco
    os.environ.setdefault("MUJOCO_GL", "egl")
    model = mujoco.MjModel.from_xml_string(scene_xml(payload, centre))
    data = mujoco.MjData(model)
    try:
        renderer = mujoco.Renderer(model, 360, 480)
    except Exception as exc:            # no OpenGL context: reported in docs/robot.md
        log(f"offscreen rendering unavailable ({os.environ.get('MUJOCO_GL')}): {exc}")
        return False
    k = len(qs)
    fig, axes = plt.subplots(2, k, figsize=(3.2 * k, 5.0), squeeze=False)
    for j, q in enumerate(qs):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        for row, cam in enumerate(("overview", "camera")):
            renderer.update_scene(data, camera=cam)
            axes[row, j].imshow(renderer.render())
            axes[row, j].set_axis_off()
        axes[0, j].set_title(f"viewpoint {j + 1}", fontsize=9)
    axes[1, 0].text(-0.05, 0.5, "wrist camera", rotation=90, transform=axes[1, 0].transAxes,
                    va="center", ha="right", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    renderer.close()
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("docs/img"))
    p.add_argument("--payload", default="hand+camera")
    p.add_argument("--views", type=int, default=60)
    p.add_argument("--restarts", type=int, default=16)
    p.add_argument("--roll-samples", type=int, default=1)
    args = p.parse_args(argv)
    from avr.robot import hemisphere_viewpoints, load_panda, viewpoint_table
    arm = load_panda(args.payload)
    views = hemisphere_viewpoints(args.views)
    log(f"viewpoint table: {args.views} views, {args.restarts} restarts ...")
    table = viewpoint_table(arm, views, restarts=args.restarts, roll_samples=args.roll_samples)
    log(f"reachable {table.reachable.sum()} / {len(table)}")
    args.out.mkdir(parents=True, exist_ok=True)
    centre = ", ".join(f"{x:g}" for x in views.centre)
    sub = (f"{args.views} viewpoints, rho = {views.radius:g} m around ({centre}) m, "
           f"payload {args.payload}")
    plot_hemisphere(views, table, table.j_e, r"$J_E = \|g(q)\|^2$ (N$^2$m$^2$)",
                    f"Energy term J_E per viewpoint\n{sub}", args.out / "robot_viewpoints_je.png")
    plot_hemisphere(views, table, table.j_m, r"$J_M = 1/\mathrm{man}(q)$",
                    f"Manipulability term J_M per viewpoint\n{sub}",
                    args.out / "robot_viewpoints_jm.png")
    with open(args.out / "robot_viewpoints.csv", "w") as f:
        f.write("view,x,y,z,azimuth_deg,elevation_deg,reachable,man,j_m,j_e,"
                + ",".join(f"q{i + 1}" for i in range(7)) + "\n")
        for v in range(len(table)):
            row = [v, *np.round(views.position[v], 4), round(np.degrees(views.azimuth[v]), 2),
                   round(np.degrees(views.elevation[v]), 2), int(table.reachable[v]),
                   table.manipulability[v], table.j_m[v], table.j_e[v], *table.q[v]]
            f.write(",".join(f"{x:.6g}" if isinstance(x, float) else str(x) for x in row) + "\n")
    ok = np.flatnonzero(table.reachable)
    if len(ok):
        pick = ok[np.linspace(0, len(ok) - 1, min(4, len(ok))).astype(int)]
        if render_views(args.payload, views.centre, table.q[pick], args.out / "robot_render.png"):
            log(f"rendered viewpoints {pick.tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
