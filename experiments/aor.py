"""Paper 2 end to end: energy-saving active object recognition with the Panda (Tables I, II, Fig. 2).

    python -m experiments.aor --config configs/aor_small.yaml --out DIR [--set eval.runs=50]

Stages (each cached under cfg.cache_dir, keyed by a hash of its inputs and of the source of the
modules it runs, so that a rerun only redoes what changed):
  1. VP-tree recogniser: training views of every class at yaw 0 (avr.aor.classifier);
  2. observation model Pr(o | v, h) from noisy simulated scans of the prototypes (avr.aor.obsmodel);
  3. scene instances per seed: jittered objects, the target's yaw off the hypothesis grid, object
     positions estimated from overview scans (avr.aor.features.locate_objects);
  4. viewpoint table per plan position (the estimate snapped to eval.plan_grid_m): IK,
     reachability, J_M = 1/man(q), J_E = ||g(q)||^2 (avr.robot);
  5. test scans of each scene instance about each object's estimated position;
  6. the planners' MOMDPs solved with the core solver (avr.aor.task, avr.aor.planner).
Protocol: lambda (a scale on both configured weights) is chosen on the tuning seeds and even
start views (tune.*); nvp_matched's constant scan cost is the chosen planner's mean lambda-term
there; then every method runs on the evaluation seeds from odd start views, and the Pareto
sweeps (lambda scales; NVP lambda = 0 plus constant scan costs) on the targets.

Methods: proposed (eq. 1), nvp (Atanasov et al.: 1 + great-circle distance per scan, flat loss,
best alpha vector of a long solve), nvp_lambda0 (avr's planner without lambda terms),
nvp_matched (nvp_lambda0 plus a constant scan cost equal to proposed's mean lambda-term),
greedy, random, static.

Writes DIR/summary.json (per object and pooled rows with torque_per_scan and final_belief,
paired tests from avr.stats, the lambda selection, the Pareto points, protocol, solver bounds,
timings), DIR/table1.{md,csv}, DIR/table2.{md,csv}, DIR/pareto.{csv,png}, DIR/runs.json,
DIR/fig2_<object>.png. `python -m experiments.tables_aor` turns the committed summaries into
the tables of docs/aor.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from avr.aor.cache import json_default
from experiments.aor_config import Config, ConfigError, load_config

METHODS = ("proposed", "nvp", "nvp_lambda0", "nvp_matched", "greedy", "random", "static")
METRICS = ("belief", "steps", "torque", "accuracy", "e_loc_cm", "e_ori_deg")
# Modules of the planning side whose source enters the cache keys of stages 3-5.
_PLANNING_MODULES = ("avr/aor/task.py", "avr/pomdp/solver.py",
                     "avr/pomdp/bounds.py", "avr/pomdp/model.py")
# Bump when the IK / cost-term code below changes (it is part of the viewpoint-table cache key).
VIEWTABLE_VERSION = 1
REPO = Path(__file__).resolve().parents[1]


def log(msg: str) -> None:
    print(f"[aor {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Caching helpers

def _digest(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        f = REPO / p
        if f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()


def stage_key(stage: str, inputs: dict, modules=()) -> str:
    text = json.dumps({"stage": stage, "inputs": inputs, "source": _digest(modules)},
                      sort_keys=True, default=json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cached_npz(cache_dir: Path, stage: str, inputs: dict, compute, modules=()) -> dict:
    """compute() -> dict of arrays, stored as <cache_dir>/<stage>-<key>.npz."""
    path = Path(cache_dir) / f"{stage}-{stage_key(stage, inputs, modules)}.npz"
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            log(f"{stage}: cached ({path.name})")
            return {k: z[k] for k in z.files}
    t = time.perf_counter()
    out = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, **out)
    tmp.replace(path)
    log(f"{stage}: computed in {time.perf_counter() - t:.1f} s ({path.name})")
    return out


# ---------------------------------------------------------------------------------------------
# Stages

def class_ids(cfg: Config) -> tuple:
    from avr.aor import objects
    names = objects.class_names() if cfg.classes == "all" else cfg.classes
    return tuple(objects.class_index(c) for c in names)


def perception_settings(cfg: Config):
    from avr.aor import features
    p = cfg.perception
    return features.PerceptionSettings(
        width=p.width, height=p.height, noise=p.noise, normal_radius=p.normal_radius,
        fpfh_radius=p.fpfh_radius, keypoint_leaf=p.keypoint_leaf, segment_gate=p.segment_gate,
        cluster_radius=p.cluster_radius, instance_jitter=p.instance_jitter)


def planning_grid(cfg: Config):
    from avr.aor import viewgrid
    v = cfg.viewpoints
    return viewgrid.ViewGrid.ring(v.azimuth_step_deg, v.elevations_deg, v.radius, v.look_height)


def build_perception(cfg: Config, progress: bool):
    """Stages 1-2: the recogniser and the observation model (both cached by avr.aor)."""
    from avr.aor import classifier, obsmodel, viewgrid
    p = cfg.perception
    train_grid = viewgrid.ViewGrid.ring(p.train_azimuth_step_deg, p.train_elevations_deg,
                                           cfg.viewpoints.radius, cfg.viewpoints.look_height)
    t = time.perf_counter()
    rec = classifier.build_recogniser(class_ids(cfg), train_grid, perception_settings(cfg),
                                       branching=p.tree_branching, depth=p.tree_levels,
                                       seed=cfg.seed, cache_dir=cfg.cache_dir, progress=progress)
    log(f"recogniser: {rec.vp_tree.num_docs} training views, {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    om = obsmodel.observation_model(rec, planning_grid(cfg), scans=cfg.training.scans,
                                    seed=cfg.seed, yaw_bins=cfg.obs.yaw_bins,
                                    laplace=cfg.obs.laplace, cache_dir=cfg.cache_dir,
                                    progress=progress)
    log(f"observation model: V={om.obs_prob.shape[0]} H={om.hyps.num} O={om.num_observations}, "
        f"{time.perf_counter() - t:.1f} s")
    return rec, om


# IK acceptance: camera within 5 mm and 2 degrees of the requested viewpoint pose.
IK_POS_TOL = 5e-3
IK_ROT_TOL = np.radians(2.0)
# IK seeds (rad): the Panda's "ready" posture first, then variants of the elbow and wrist.
IK_SEEDS = np.array([
    [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
    [0.0, -0.3, 0.0, -1.8, 0.0, 1.9, 0.785],
    [0.0, 0.3, 0.0, -1.5, 0.0, 2.4, 0.785],
    [0.5, -0.5, 0.0, -2.0, 0.0, 1.8, 0.785],
    [-0.5, -0.5, 0.0, -2.0, 0.0, 1.8, 0.785],
    [0.0, 0.6, 0.0, -1.0, 0.0, 2.0, 0.785],
    [1.5, -0.5, 0.0, -2.0, 0.0, 1.8, 0.785],
    [-1.5, -0.5, 0.0, -2.0, 0.0, 1.8, 0.785],
])


def viewpoint_costs(payload: str, poses_base) -> dict:
    """IK, reachability, J_M = 1/man(q) and J_E = ||g(q)||^2 of camera poses [V, 4, 4] in the robot
    base frame. Uses avr.robot.viewpoint_table when the arm module provides it, else the C MuJoCo
    route below over the same MJCF (avr.robot.mjcf)."""
    try:
        from avr import robot
        table_fn = getattr(robot, "viewpoint_table")
        load = getattr(robot, "load_panda")
    except (ImportError, AttributeError):
        table_fn = None
    if table_fn is not None:
        t = table_fn(load(payload=payload), poses_base)
        return dict(q=t["q"], reachable=t["reachable"], j_m=t["j_m"], j_e=t["j_e"],
                    source="avr.robot.viewpoint_table")
    return _mujoco_viewpoint_costs(payload, poses_base)


def _mujoco_viewpoint_costs(payload: str, poses_base) -> dict:
    """Damped-least-squares IK of the `camera` site (C MuJoCo), first converged seed of IK_SEEDS;
    g(q) = qfrc_bias at rest, man(q) = sqrt(det(J J^T)) of the camera site's 6 x 7 Jacobian."""
    import mujoco
    from avr.robot import mjcf
    model = mujoco.MjModel.from_xml_string(mjcf.panda_mjcf(payload))
    data = mujoco.MjData(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "camera")
    lo, hi = mjcf.Q_MIN, mjcf.Q_MAX
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))

    def err(q, target):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        pos = data.site_xpos[site]
        rot = data.site_xmat[site].reshape(3, 3)
        e_rot = rot @ _log_so3(rot.T @ target[:3, :3])          # world-frame rotation error
        return np.concatenate([target[:3, 3] - pos, e_rot])

    def solve(target):
        for seed in IK_SEEDS:
            q = seed.copy()
            for _ in range(300):
                e = err(q, target)
                if np.linalg.norm(e[:3]) < IK_POS_TOL * 0.2 and np.linalg.norm(e[3:]) < IK_ROT_TOL * 0.2:
                    break
                mujoco.mj_jacSite(model, data, jp, jr, site)
                jac = np.vstack([jp, jr])
                dq = jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), e)
                q = np.clip(q + np.clip(dq, -0.3, 0.3), lo, hi)
            e = err(q, target)
            if np.linalg.norm(e[:3]) < IK_POS_TOL and np.linalg.norm(e[3:]) < IK_ROT_TOL:
                return q, True
        return q, False

    qs, ok, jm, je = [], [], [], []
    for target in np.asarray(poses_base, np.float64):
        q, good = solve(target)
        data.qpos[:] = q
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        mujoco.mj_jacSite(model, data, jp, jr, site)
        jac = np.vstack([jp, jr])
        man = float(np.sqrt(max(np.linalg.det(jac @ jac.T), 0.0)))
        qs.append(q)
        ok.append(good)
        jm.append(1.0 / max(man, 1e-9))
        je.append(float(np.sum(data.qfrc_bias ** 2)))
    return dict(q=np.array(qs), reachable=np.array(ok), j_m=np.array(jm), j_e=np.array(je),
                source="experiments.aor C MuJoCo fallback")


def _log_so3(r) -> np.ndarray:
    """Rotation vector of a rotation matrix [3, 3] -> [3]."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if np.pi - angle < 1e-6:
        # 180 degrees: the axis from the symmetric part.
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        axis = (r[:, k] + np.eye(3)[k]) / np.linalg.norm(r[:, k] + np.eye(3)[k])
        return angle * axis
    return angle / (2.0 * np.sin(angle)) * w


def robot_table(cfg: Config, base_xy) -> dict:
    """Stage 3: IK and cost terms of every planning viewpoint about an object at base_xy.

    Returns q [V, 7], reachable [V] bool, j_m [V] (1/man(q)), j_e [V] (||g(q)||^2), positions [V, 3]
    (sensor positions, table frame).
    """
    grid = planning_grid(cfg)
    poses = grid.poses(tuple(base_xy))                                    # [V, 4, 4] table frame

    def compute():
        # Table frame -> robot base frame: the base stands at cfg.robot.base in the table frame.
        base = np.asarray(cfg.robot.base, np.float64)
        poses_base = poses.copy()
        poses_base[:, :3, 3] -= base
        table = viewpoint_costs(cfg.robot.payload, poses_base)
        return dict(q=np.asarray(table["q"], np.float64),
                    reachable=np.asarray(table["reachable"], bool),
                    j_m=np.asarray(table["j_m"], np.float64),
                    j_e=np.asarray(table["j_e"], np.float64),
                    positions=poses[:, :3, 3], source=np.array(table["source"]))

    inputs = dict(grid=grid, base_xy=list(map(float, base_xy)), robot=cfg.robot,
                  version=VIEWTABLE_VERSION, ik=[IK_POS_TOL, IK_ROT_TOL, IK_SEEDS])
    out = cached_npz(cfg.cache_dir, "viewtable", inputs, compute,
                     modules=tuple(f"avr/robot/{p.name}" for p in sorted((REPO / "avr/robot").glob("*.py"))))
    if not out["reachable"].any():
        raise ConfigError(f"no planning viewpoint about the object at {tuple(base_xy)} is reachable "
                          f"from the robot base {cfg.robot.base} (check 'robot.base', "
                          f"'viewpoints.radius', 'eval.target_position')")
    return out


# ---------------------------------------------------------------------------------------------
# Scenes as tested: jittered instances, off-grid yaws, positions estimated from an overview scan

@dataclasses.dataclass(frozen=True, eq=False)
class SceneInstance:
    """One evaluation (or tuning) scene under one seed."""
    seed: int
    index: int                   # scene index (one scene per target class)
    scene: object                # objects.Scene: the jittered instances at their true poses
    spec: tuple                  # ((class, x, y, yaw_deg), ...) true placements, target first
    estimate: np.ndarray         # [N, 2] estimated position of each object (overview scan)


def scenes(cfg: Config) -> list:
    """One scene per target class: [(class, x, y, yaw_deg), ...], the target first (yaw as
    configured; `scene_instance` draws the off-grid yaw of a seed)."""
    tx, ty = cfg.eval.target_position
    return [[(t, float(tx), float(ty), float(cfg.eval.target_yaw_deg))]
            + [(d[0], float(d[1]), float(d[2]), float(d[3])) for d in cfg.eval.distractors]
            for t in cfg.eval.targets]


def draw_yaw_deg(rng, margin_deg: float) -> float:
    """A yaw uniform on [0, 360) that is at least margin_deg from every multiple of 30 degrees
    (the hypothesis grid)."""
    from avr.aor import objects
    step = float(objects.YAW_STEP_DEG)
    k = int(rng.integers(0, int(round(360.0 / step))))
    return float((k * step + rng.uniform(margin_deg, step - margin_deg)) % 360.0)


def overview_poses(cfg: Config) -> np.ndarray:
    """Camera poses [S, 4, 4] of the overview scans, on the sphere about the table centre."""
    from avr.aor import sensor
    e = cfg.eval
    return np.stack([sensor.viewpoint_pose(np.radians(az), np.radians(e.overview_elevation_deg),
                                           e.overview_radius, (0.0, 0.0, 0.0))
                     for az in e.overview_azimuths_deg])


def scene_instance(cfg: Config, spec, seed: int, index: int) -> SceneInstance:
    """The scene of `spec` under `seed`: the target's yaw drawn off the hypothesis grid (when
    eval.random_yaw), every object one jittered instance (perception.instance_jitter, fixed for
    all scans of this seed), object positions estimated from the overview scans: the mean of the
    segment centroids (each view's centroid leans towards its camera; views from several sides
    cancel most of it)."""
    from avr.aor import features, objects
    rng = np.random.default_rng([seed, 31, index])
    spec = [tuple(o) for o in spec]
    if cfg.eval.random_yaw:
        c, x, y, _ = spec[0]
        spec[0] = (c, x, y, draw_yaw_deg(rng, cfg.eval.yaw_grid_margin_deg))
    scene = objects.make_scene([(c, x, y, np.radians(yaw)) for c, x, y, yaw in spec])
    scene = features.jitter_scene(scene, cfg.perception.instance_jitter, rng)
    settings = dataclasses.replace(perception_settings(cfg), instance_jitter=0.0)
    found = [features.locate_objects(scene, pose, settings, rng) for pose in overview_poses(cfg)]
    gate = cfg.perception.segment_gate
    estimate = np.zeros((len(spec), 2))
    for i, (c, x, y, _) in enumerate(spec):
        # Which segment of the first overview is object i (scoring identity only: the nearest to
        # its true position); the other overviews' segments are matched to that segment, and the
        # planner and test scans use the mean, never (x, y).
        anchor = None
        picks = []
        for k, f in enumerate(found):
            ref = np.array([x, y]) if anchor is None else anchor
            gaps = np.hypot(f[:, 0] - ref[0], f[:, 1] - ref[1]) if len(f) else np.array([np.inf])
            if gaps.min() <= gate:
                picks.append(f[int(np.argmin(gaps))])
                anchor = picks[0]
        if not picks:
            raise ConfigError(f"seed {seed}, scene {index}: no overview scan (eval.overview_*) "
                              f"finds a segment within perception.segment_gate of {c} at ({x}, {y})")
        estimate[i] = np.mean(picks, 0)
    return SceneInstance(seed, index, scene, tuple(spec), estimate)


def plan_key(cfg: Config, xy) -> tuple:
    """The planning position of an object estimated at xy: xy snapped to eval.plan_grid_m."""
    g = cfg.eval.plan_grid_m
    return tuple(round(float(np.round(v / g) * g), 6) + 0.0 for v in xy)   # + 0.0: no -0.0


def scene_digest(scene) -> list:
    return [[po.class_idx, po.x, po.y, po.yaw, po.radial_scale, po.height_scale]
            for po in scene.objects]


def test_scans(cfg: Config, rec, om, inst: SceneInstance, obj_index: int, views,
               progress: bool) -> dict:
    """Stage 4: M fresh noisy scans of the whole scene instance from each viewpoint `views`
    [Vr] (grid indices) of the hemisphere about the object's *estimated* position, the object's
    segment picked by that estimate: observation id, segment centroid, seen flag."""
    from avr.aor import features, viewgrid
    est = inst.estimate[obj_index]
    poses = planning_grid(cfg).poses(tuple(est))[views]
    m = cfg.eval.test_scans
    settings = dataclasses.replace(rec.settings, instance_jitter=0.0)   # the instance is fixed

    def compute():
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(views) * m, desc=f"test scans seed {inst.seed} scene {inst.index} "
                       f"object {obj_index}", mininterval=5.0, file=sys.stderr)
        obs = np.zeros((len(views), m), np.int64)
        cent = np.zeros((len(views), m, 3))
        seen = np.zeros((len(views), m), bool)
        for i, pose in enumerate(poses):
            az = viewgrid.camera_azimuth(pose[:3, 3], est)
            for j in range(m):
                rng = np.random.default_rng([inst.seed, 77, inst.index, obj_index, int(views[i]), j])
                ob = features.observe(inst.scene, pose, est, settings, rng)
                c, yaw = rec.classify(ob, az)
                obs[i, j] = int(om.observation(c, yaw))
                seen[i, j] = ob.seen
                cent[i, j] = ob.centroid if ob.seen else 0.0
                if bar is not None:
                    bar.update(1)
        if bar is not None:
            bar.close()
        return dict(obs=obs, centroid=cent, seen=seen)

    inputs = dict(scene=scene_digest(inst.scene), obj=obj_index, est=est, views=np.asarray(views),
                  m=m, seed=inst.seed, index=inst.index, settings=settings,
                  grid=planning_grid(cfg),
                  tree=float(rec.vp_tree.tree.centroids.sum()), docs=rec.vp_tree.num_docs,
                  layout=[om.layout.offset, om.layout.size, om.layout.yaw_bins])
    from avr.aor.cache import PERCEPTION_MODULES
    return cached_npz(cfg.cache_dir, "testscans", inputs, compute,
                      modules=tuple(f"avr/aor/{n}.py" for n in PERCEPTION_MODULES + ("obsmodel",)))


# ---------------------------------------------------------------------------------------------
# Planners

@dataclasses.dataclass(frozen=True)
class PlanningModel:
    """The pieces of the task MOMDP for the reachable viewpoints of one object position."""
    views: np.ndarray        # [Vr] grid indices of the reachable viewpoints
    obs_prob: np.ndarray     # [Vr, H, O]
    move_cost: np.ndarray    # [Vr, Vr] (x -> v')
    decision: np.ndarray     # [G, H]
    j_m: np.ndarray          # [Vr]
    j_e: np.ndarray          # [Vr]
    offset: np.ndarray       # [Vr, H, 3]
    yaw_period: np.ndarray   # [K]
    positions: np.ndarray = None   # [Vr, 3] sensor positions (table frame)
    centre: np.ndarray = None      # [3] hemisphere centre


def planning_model(cfg: Config, om, table: dict, key=None) -> PlanningModel:
    from avr.aor import objects, task
    views = np.flatnonzero(table["reachable"])
    periods = [objects.catalogue()[c].yaw_period for c in om.class_ids]
    decision = task.decision_cost(om.hyps.hyp_class, om.hyps.hyp_yaw, periods,
                                  cfg.cost.wrong_class, cfg.cost.orientation_weight)
    dist = task.viewpoint_distances(table["positions"][views])
    move = cfg.cost.move_fixed + cfg.cost.move_per_m * dist
    centre = planning_grid(cfg).centre(key if key is not None else (0.0, 0.0))
    return PlanningModel(views=views, obs_prob=om.obs_prob[views], move_cost=move,
                         decision=decision, j_m=table["j_m"][views], j_e=table["j_e"][views],
                         offset=om.offset[views], yaw_period=task.periods_array(periods),
                         positions=table["positions"][views], centre=centre)


def view_cost(cfg: Config, pm: PlanningModel, method: str, lambda_scale: float = 1.0) -> np.ndarray:
    """lambda1 J_M / mean J_M + lambda2 J_E / mean J_E per viewpoint for `proposed` (both weights
    times lambda_scale), 0 for the NVP variants."""
    from avr.aor import task
    lam_m, lam_e = ((cfg.proposed.lambda_m * lambda_scale, cfg.proposed.lambda_e * lambda_scale)
                    if method == "proposed" else (0.0, 0.0))
    return task.view_costs(pm.j_m, pm.j_e, lam_m, lam_e, float(np.mean(pm.j_m)),
                           float(np.mean(pm.j_e)))


@dataclasses.dataclass(frozen=True)
class PlannerSpec:
    """One solved planner. kind: proposed (eq. 1 with lambda_scale times the configured weights),
    nvp_lambda0 (avr's planner without lambda terms, plus a constant scan_cost per scan), nvp
    (Atanasov et al.)."""
    name: str
    kind: str
    lambda_scale: float = 1.0
    scan_cost: float = 0.0


def planner_arrays(cfg: Config, pm: PlanningModel, spec: PlannerSpec) -> dict:
    """move [V, V], view [V], decision [G, H], timeout, lookahead of a planner."""
    from avr.aor import task
    if spec.kind == "proposed":
        return dict(move=pm.move_cost, view=view_cost(cfg, pm, "proposed", spec.lambda_scale),
                    decision=pm.decision, timeout=cfg.solver.timeout, lookahead=cfg.solver.lookahead)
    if spec.kind == "nvp_lambda0":
        return dict(move=pm.move_cost, view=np.full(len(pm.views), float(spec.scan_cost)),
                    decision=pm.decision, timeout=cfg.solver.timeout, lookahead=cfg.solver.lookahead)
    if spec.kind == "nvp":
        move = task.nvp_scan_cost(pm.positions, pm.centre, cfg.viewpoints.radius,
                                  cfg.nvp.measurement_cost)
        return dict(move=move, view=np.zeros(len(pm.views)),
                    decision=task.flat_decision_cost(pm.decision.shape[1], cfg.nvp.wrong_cost),
                    timeout=cfg.nvp.timeout, lookahead=False)
    raise ValueError(f"unknown planner kind {spec.kind!r}")


def solve_planner(cfg: Config, pm: PlanningModel, spec, tag: str) -> tuple:
    """Stage 5: solve the MOMDP of a planner (a PlannerSpec, or "proposed" / "nvp_lambda0");
    cached alpha vectors. Returns (AlphaPolicy, solver info)."""
    from avr.aor import planner, task
    from avr.pomdp.model import AlphaVectors
    if isinstance(spec, str):
        spec = PlannerSpec(spec, spec)
    arr = planner_arrays(cfg, pm, spec)

    def compute():
        model = task.build_momdp(pm.obs_prob, arr["move"], arr["view"], arr["decision"],
                                 cfg.solver.discount)
        log(f"solving {spec.name} ({tag}): A={model.num_actions} X={model.num_x} "
            f"Y={model.num_y} O={model.num_observations}, timeout {arr['timeout']:g} s")
        res = planner.solve_policy(model, timeout=arr["timeout"], precision=cfg.solver.precision,
                                   seed=cfg.seed)
        log(f"  {spec.name}: lower {res.lower:.4f} upper {res.upper:.4f} ({res.num_alpha} "
            f"vectors, {res.time_s:.1f} s)")
        return dict(values=np.asarray(res.alphas.values), action=np.asarray(res.alphas.action),
                    x=np.asarray(res.alphas.x), lower=np.float64(res.lower),
                    upper=np.float64(res.upper), time_s=np.float64(res.time_s))

    inputs = dict(obs=hashlib.sha256(np.ascontiguousarray(pm.obs_prob).tobytes()).hexdigest(),
                  move=arr["move"], view=arr["view"], decision=arr["decision"],
                  solver=cfg.solver, timeout=arr["timeout"], seed=cfg.seed)
    out = cached_npz(cfg.cache_dir, "policy", inputs, compute, modules=_PLANNING_MODULES)
    alphas = pad_alphas(AlphaVectors(values=out["values"], action=out["action"], x=out["x"]))
    policy = planner.make_alpha_policy(alphas, pm.obs_prob, arr["move"], arr["view"],
                                       arr["decision"], cfg.solver.discount,
                                       lookahead=arr["lookahead"])
    info = dict(lower=float(out["lower"]), upper=float(out["upper"]), time_s=float(out["time_s"]),
                num_alpha=int(out["values"].shape[0]), timeout=float(arr["timeout"]))
    return policy, info


def pad_alphas(alphas):
    """Alpha vectors padded to the next power of two with vectors owned by no viewpoint (owner
    -1, never selected), so that policies of similar size share one compiled episode kernel."""
    from avr.pomdp.model import AlphaVectors
    n = int(alphas.values.shape[0])
    size = 1 << max(n - 1, 1).bit_length()
    pad = size - n
    return AlphaVectors(
        values=np.concatenate([alphas.values, np.zeros((pad, alphas.values.shape[1]))]),
        action=np.concatenate([alphas.action, np.zeros(pad, np.asarray(alphas.action).dtype)]),
        x=np.concatenate([alphas.x, np.full(pad, -1, np.asarray(alphas.x).dtype)]))


# ---------------------------------------------------------------------------------------------
# Episodes

PLANNER_KINDS = {"proposed": "proposed", "nvp": "nvp", "nvp_lambda0": "nvp_lambda0",
                 "nvp_matched": "nvp_lambda0"}


def method_kernel(cfg: Config, method: str, pm: PlanningModel, policies: dict, om):
    import jax.numpy as jnp
    from avr.aor import baselines, planner
    if method in policies:
        return planner.alpha_choose, policies[method]
    if method == "greedy":
        return baselines.greedy_choose, baselines.GreedyParams(
            obs_prob=jnp.asarray(pm.obs_prob, jnp.float32),
            move_cost=jnp.asarray(pm.move_cost, jnp.float32), beta=cfg.greedy.beta)
    if method == "random":
        return baselines.random_choose, baselines.RandomParams(
            hyp_class=jnp.asarray(om.hyps.hyp_class, jnp.int32), num_views=len(pm.views),
            num_classes=len(om.class_ids), stop_belief=cfg.random.stop_belief,
            max_steps=cfg.random.max_steps)
    if method == "static":
        return baselines.static_choose, baselines.StaticParams(num_views=len(pm.views))
    raise ValueError(method)


def initial_views(num_views: int, split: str) -> np.ndarray:
    """Initial viewpoints (indices into the reachable views) of a split: tuning starts from the
    even indices, evaluation from the odd ones (all of them when fewer than 2 views)."""
    idx = np.arange(num_views)
    if num_views < 2:
        return idx
    return idx[0::2] if split == "tune" else idx[1::2]


def run_object(cfg: Config, om, pm: PlanningModel, policies: dict, scans: dict,
               true_class: int, true_yaw_deg: float, true_xy, runs: int, seed: int,
               methods, split: str = "eval") -> dict:
    """Every method's runs on one object (the same initial viewpoints and scan offsets). A
    planner answers by its own decision cost (NVP's flat loss: the MAP hypothesis)."""
    import jax
    import jax.numpy as jnp
    from avr.aor import evaluate
    k_true = om.class_ids.index(true_class)
    tables = evaluate.EpisodeTables(
        obs_prob=jnp.asarray(pm.obs_prob, jnp.float32),
        decision=jnp.asarray(pm.decision, jnp.float32),
        torque=jnp.asarray(pm.j_e, jnp.float32),
        test_obs=jnp.asarray(scans["obs"], jnp.int32),
        test_centroid=jnp.asarray(scans["centroid"], jnp.float32),
        test_seen=jnp.asarray(scans["seen"]),
        centroid_offset=jnp.asarray(pm.offset, jnp.float32),
        hyp_class=jnp.asarray(om.hyps.hyp_class, jnp.int32),
        hyp_yaw=jnp.asarray(om.hyps.hyp_yaw, jnp.float32),
        yaw_period=jnp.asarray(pm.yaw_period, jnp.float32),
        true_class=jnp.asarray(k_true), true_yaw=jnp.asarray(np.radians(true_yaw_deg), jnp.float32),
        true_position=jnp.asarray([true_xy[0], true_xy[1], 0.0], jnp.float32),
        num_classes=len(om.class_ids), horizon=cfg.eval.horizon)
    rng = np.random.default_rng([seed, 5])
    vr, m = scans["obs"].shape
    starts = initial_views(vr, split)
    x0 = jnp.asarray(rng.choice(starts, size=runs), jnp.int32)
    offsets = jnp.asarray(rng.integers(0, m, size=(runs, vr)), jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    out = {}
    for method in methods:
        choose, params = method_kernel(cfg, method, pm, policies, om)
        t = tables
        if method in policies:
            t = tables.replace(decision=policies[method].decision)
        res = evaluate.run_batch_jit(choose, params, t, keys, x0, offsets)
        out[method] = {k: np.asarray(v) for k, v in res.items()}
        out[method]["x0"] = np.asarray(x0)
    return out


def scan_terms(view_cost_arr, trace_views) -> np.ndarray:
    """The lambda-term paid at every scan after the first: trace_views [R, T + 1] -> [R, T] (NaN
    where no scan was taken)."""
    v = np.asarray(trace_views)[:, 1:]
    return np.where(v >= 0, np.asarray(view_cost_arr)[np.maximum(v, 0)], np.nan)


# ---------------------------------------------------------------------------------------------
# Summaries

RUN_FIELDS = ("belief", "steps", "torque", "correct", "guess", "e_loc_cm", "e_ori_deg", "x0")


def pool(results: list) -> dict:
    """Concatenate per-run arrays of several run_object outputs for one method."""
    return {k: np.concatenate([np.asarray(r[k]) for r in results]) for k in results[0]}


def method_row(metrics: dict) -> dict:
    """One method's row: the paper's columns, totals and per-scan energy, final belief."""
    from avr.aor import evaluate
    row = {k: _clean(v) for k, v in evaluate.summarise(metrics).items()}
    steps = np.asarray(metrics["steps"], np.float64)
    torque = np.asarray(metrics["torque"], np.float64)
    row.update(final_belief=row["belief"], torque_total=float(torque.sum()),
               steps_total=float(steps.sum()), torque_per_scan=float(torque.sum() / steps.sum()),
               runs=int(steps.size))
    if "trace_energy" in metrics:
        # The scans the method chose (the initial one, common to all methods, left out).
        first = np.asarray(metrics["trace_energy"], np.float64)[:, 0]
        chosen = steps.sum() - steps.size
        row["torque_per_chosen_scan"] = (float((torque.sum() - first.sum()) / chosen)
                                         if chosen > 0 else None)
    return row


def paired(a: dict, b: dict) -> dict:
    """Paired tests of method a against b on the same runs (avr.stats): McNemar on class
    accuracy, paired differences with CIs of scans, energy and energy per scan."""
    from avr import stats
    per_scan = lambda m: np.asarray(m["torque"], np.float64) / np.asarray(m["steps"], np.float64)
    return dict(accuracy=stats.mcnemar(a["correct"], b["correct"]),
                steps=stats.paired_diff(a["steps"], b["steps"]),
                torque=stats.paired_diff(a["torque"], b["torque"]),
                torque_per_scan=stats.paired_diff(per_scan(a), per_scan(b)),
                final_belief=stats.paired_diff(a["belief"], b["belief"]))


def goal(rows: dict, reference: str = "nvp_matched") -> dict:
    """The issue's test: proposed's energy per scan at least 10 % below `reference`'s, with
    class accuracy no lower (pooled over the targets)."""
    p, r = rows["proposed"], rows[reference]
    below = 1.0 - p["torque_per_scan"] / r["torque_per_scan"]
    return dict(reference=reference, per_scan_saving=float(below),
                accuracy_proposed=p["accuracy"], accuracy_reference=r["accuracy"],
                met=bool(below >= 0.10 and p["accuracy"] >= r["accuracy"]))


def _fmt(v, digits=2):
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def _clean(v):
    return None if isinstance(v, float) and not np.isfinite(v) else v


def write_tables(out: Path, summary: dict) -> None:
    rows1 = ["| Object | Approach | Belief | # steps | Torque [N²m²] |", "|---|---|---|---|---|"]
    rows2 = ["| Object | Approach | Acc | e_loc [cm] | e_ori [deg] |", "|---|---|---|---|---|"]
    csv1 = ["object,method,belief,steps,torque"]
    csv2 = ["object,method,accuracy,e_loc_cm,e_ori_deg"]
    for obj, per in summary.items():
        for method, s in per.items():
            rows1.append(f"| {obj} | {method} | {_fmt(s['belief'])} | {_fmt(s['steps'])} | "
                         f"{_fmt(s['torque'], 1)} |")
            rows2.append(f"| {obj} | {method} | {_fmt(s['accuracy'])} | {_fmt(s['e_loc_cm'])} | "
                         f"{_fmt(s['e_ori_deg'], 1)} |")
            csv1.append(f"{obj},{method},{s['belief']},{s['steps']},{s['torque']}")
            csv2.append(f"{obj},{method},{s['accuracy']},{s['e_loc_cm']},{s['e_ori_deg']}")
    (out / "table1.md").write_text("\n".join(rows1) + "\n")
    (out / "table2.md").write_text("\n".join(rows2) + "\n")
    (out / "table1.csv").write_text("\n".join(csv1) + "\n")
    (out / "table2.csv").write_text("\n".join(csv2) + "\n")


def comparison(summary: dict) -> dict:
    """Proposed vs NVP averaged over the objects: energy saving and accuracy difference."""
    objs = [o for o in summary if "proposed" in summary[o] and "nvp" in summary[o]]
    if not objs:
        return {}
    tp = np.mean([summary[o]["proposed"]["torque"] for o in objs])
    tn = np.mean([summary[o]["nvp"]["torque"] for o in objs])
    ap = np.mean([summary[o]["proposed"]["accuracy"] for o in objs])
    an = np.mean([summary[o]["nvp"]["accuracy"] for o in objs])
    per = {o: dict(saving=1.0 - summary[o]["proposed"]["torque"] / summary[o]["nvp"]["torque"],
                   accuracy_diff=summary[o]["proposed"]["accuracy"] - summary[o]["nvp"]["accuracy"])
           for o in objs}
    return dict(torque_proposed=float(tp), torque_nvp=float(tn), saving=float(1.0 - tp / tn),
                accuracy_proposed=float(ap), accuracy_nvp=float(an),
                goal_met=bool(1.0 - tp / tn >= 0.25 and ap >= an), per_object=per)


def carry_forward(trace: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per-step traces [R, T+1] where entries after a run stopped hold its final value."""
    t = np.arange(trace.shape[1])[None, :]
    last = np.take_along_axis(trace, (steps - 1)[:, None], 1)
    return np.where(t < steps[:, None], trace, last)


def plot_fig2(path: Path, name: str, results: dict, methods=("proposed", "nvp")) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(5.5, 5.5), sharex=True)
    labels = {"proposed": "ours (λ1, λ2 > 0)", "nvp": "NVP (Atanasov: 1 + great circle, flat loss)",
              "nvp_lambda0": "NVP (λ1 = λ2 = 0)", "nvp_matched": "NVP + matched scan cost",
              "greedy": "greedy IG", "random": "random", "static": "static"}
    max_steps = max(int(results[m]["steps"].max()) for m in methods)
    for m in methods:
        r = results[m]
        # Values after the scan at step t (steps counted from 1 = the initial scan).
        belief = carry_forward(r["trace_belief"][:, :max_steps], r["steps"])
        energy = carry_forward(r["trace_energy"][:, :max_steps], r["steps"])
        t = np.arange(1, belief.shape[1] + 1)
        ax1.plot(t, belief.mean(0), marker="o", label=labels[m])
        ax2.plot(t, energy.mean(0), marker="o", label=labels[m])
    ax1.set_ylabel("belief of the true class")
    ax1.set_ylim(0, 1.02)
    ax1.legend(loc="lower right")
    ax1.set_title(f"{name}: mean over {results[methods[0]]['steps'].shape[0]} runs")
    ax2.set_ylabel("cumulative ||g(q)||² [N²m²]")
    ax2.set_xlabel("step (viewpoints visited)")
    from matplotlib.ticker import MaxNLocator
    ax2.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------

def prepare_stages(cfg: Config, progress: bool = True) -> None:
    """Stages 1-4 only (perception, viewpoint tables, test scans): fills the cache, solves nothing
    (e.g. to run the perception on one machine and the solves on another)."""
    rec, om = build_perception(cfg, progress)
    for seed, split in [(s, "tune") for s in cfg.tune.seeds] + [(s, "eval") for s in cfg.eval.seeds]:
        for si, spec in enumerate(scenes(cfg)):
            inst = scene_instance(cfg, spec, seed, si)
            for oi in range(len(spec) if split == "eval" else 1):
                table = robot_table(cfg, plan_key(cfg, inst.estimate[oi]))
                test_scans(cfg, rec, om, inst, oi, np.flatnonzero(table["reachable"]), progress)


class Planners:
    """Viewpoint tables, planning models and solved planners per planning position (lazy)."""

    def __init__(self, cfg: Config, om):
        self.cfg, self.om = cfg, om
        self.models, self.policies, self.info = {}, {}, {}

    def model(self, key) -> PlanningModel:
        if key not in self.models:
            table = robot_table(self.cfg, key)
            self.models[key] = planning_model(self.cfg, self.om, table, key)
            log(f"object position {key}: {len(self.models[key].views)} of "
                f"{len(table['reachable'])} viewpoints reachable")
        return self.models[key]

    def policy(self, key, spec: PlannerSpec):
        k = (key, spec)
        if k not in self.policies:
            self.policies[k], self.info[f"{spec.name}@{key}"] = solve_planner(
                self.cfg, self.model(key), spec, f"object at {key}")
        return self.policies[k]


def run_split(cfg: Config, rec, om, planners: Planners, seeds, split: str, specs_for, runs: int,
              progress: bool, all_objects: bool) -> dict:
    """Episodes of the methods specs_for(key) (name -> PlannerSpec or None for a baseline) on every
    scene instance of `seeds`. Returns {(seed, scene, object): {method: per-run arrays}} plus the
    truth of each entry under "_truth"."""
    from avr.aor import objects
    out = {}
    for seed in seeds:
        for si, spec in enumerate(scenes(cfg)):
            inst = scene_instance(cfg, spec, seed, si)
            for oi in (range(len(spec)) if all_objects else (0,)):
                c, x, y, yaw = inst.spec[oi]
                key = plan_key(cfg, inst.estimate[oi])
                pm = planners.model(key)
                methods = specs_for(key, oi)
                policies = {name: planners.policy(key, s) for name, s in methods.items()
                            if s is not None}
                scans = test_scans(cfg, rec, om, inst, oi, pm.views, progress)
                res = run_object(cfg, om, pm, policies, scans, objects.class_index(c), yaw, (x, y),
                                 runs, seed * 1000 + si * 10 + oi, list(methods), split)
                for name, s in methods.items():
                    if s is not None:
                        res[name]["scan_term"] = scan_terms(planner_arrays(cfg, pm, s)["view"],
                                                            res[name]["trace_views"])
                res["_truth"] = dict(cls=c, yaw_deg=yaw, xy=(x, y), est=inst.estimate[oi].tolist(),
                                     key=key)
                out[(seed, si, oi)] = res
    return out


def matched_constant(tuning: dict, name: str) -> tuple:
    """nvp_matched's scan cost: the mean lambda-term over the scans (after the initial one) that
    planner `name` took in the tuning runs. Returns (mean, number of scans); NaN when none."""
    terms = np.concatenate([np.asarray(r[name]["scan_term"], np.float64).reshape(-1)
                            for r in tuning.values()])
    terms = terms[np.isfinite(terms)]
    return (float(terms.mean()) if terms.size else float("nan")), int(terms.size)


def choose_lambda(cfg: Config, tuning: dict) -> dict:
    """lambda scale with the least mean energy on the tuning runs among those whose class accuracy
    is no lower than nvp_lambda0's there (else the most accurate, then the cheapest)."""
    rows = {}
    names = [f"proposed_x{s:g}" for s in cfg.tune.lambda_scales] + ["nvp_lambda0"]
    for name in names:
        m = pool([r[name] for r in tuning.values()])
        rows[name] = method_row(m)
    ref = rows["nvp_lambda0"]["accuracy"]
    cands = [(s, rows[f"proposed_x{s:g}"]) for s in cfg.tune.lambda_scales]
    ok = [(s, r) for s, r in cands if r["accuracy"] >= ref]
    if ok:
        best = min(ok, key=lambda sr: (sr[1]["torque"], sr[0]))[0]
        rule = "least mean energy with accuracy >= nvp_lambda0's"
    else:
        best = max(cands, key=lambda sr: (sr[1]["accuracy"], -sr[1]["torque"]))[0]
        rule = "no scale reached nvp_lambda0's accuracy: the most accurate"
    return dict(scale=float(best), lambda_m=cfg.proposed.lambda_m * best,
                lambda_e=cfg.proposed.lambda_e * best, rule=rule, tuning_rows=rows,
                seeds=list(cfg.tune.seeds), runs_per_target=cfg.tune.runs)


def run(cfg: Config, out: Path, progress: bool = True, command: str = "") -> dict:
    import jax
    jax.config.update("jax_compilation_cache_dir", str(REPO / ".cache" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from avr.aor import objects, task
    t_start = time.perf_counter()
    timings = {}
    out.mkdir(parents=True, exist_ok=True)
    commit = _commit()                                  # the code this run started from
    rec, om = build_perception(cfg, progress)
    timings["perception_s"] = time.perf_counter() - t_start
    planners = Planners(cfg, om)

    # 1. lambda on held-out seeds and initial viewpoints (target objects only).
    t = time.perf_counter()
    sweep = {f"proposed_x{s:g}": PlannerSpec(f"proposed_x{s:g}", "proposed", lambda_scale=s)
             for s in cfg.tune.lambda_scales}
    base = PlannerSpec("nvp_lambda0", "nvp_lambda0")
    if cfg.tune.seeds:
        tuning = run_split(cfg, rec, om, planners, cfg.tune.seeds, "tune",
                           lambda key, oi: dict(sweep, nvp_lambda0=base), cfg.tune.runs,
                           progress, all_objects=False)
        lam = choose_lambda(cfg, tuning)
        chosen = f"proposed_x{lam['scale']:g}"
        matched, count = matched_constant(tuning, chosen)
        matched_source = f"mean lambda-term of {chosen}'s {count} scans in the tuning runs"
    else:
        lam = dict(scale=1.0, lambda_m=cfg.proposed.lambda_m, lambda_e=cfg.proposed.lambda_e,
                   rule="no tuning seeds: the configured weights")
        matched = float("nan")
    if not np.isfinite(matched):
        # Nothing to average (no tuning, or proposed never moved there): the hemisphere mean,
        # which is lambda1 + lambda2 since each term is divided by its hemisphere mean.
        matched = lam["lambda_m"] + lam["lambda_e"]
        matched_source = "hemisphere mean of the lambda-term (lambda1 + lambda2)"
    lam.update(matched_scan_cost=matched, matched_source=matched_source)
    log(f"lambda scale {lam['scale']:g} ({lam['rule']}); nvp_matched scan cost {matched:.4f} "
        f"({matched_source})")
    timings["tuning_s"] = time.perf_counter() - t

    # 2. Evaluation: every method on every object; the Pareto sweeps on the targets.
    t = time.perf_counter()
    main = dict(proposed=PlannerSpec("proposed", "proposed", lambda_scale=lam["scale"]),
                nvp=PlannerSpec("nvp", "nvp"), nvp_lambda0=base,
                nvp_matched=PlannerSpec("nvp_matched", "nvp_lambda0", scan_cost=matched),
                greedy=None, random=None, static=None)
    front = dict(sweep)
    for c in cfg.pareto.scan_costs:
        front[f"nvp_c{c:g}"] = PlannerSpec(f"nvp_c{c:g}", "nvp_lambda0", scan_cost=float(c))

    def specs_for(key, oi):
        return dict(main, **front) if oi == 0 else dict(main)

    evaluation = run_split(cfg, rec, om, planners, cfg.eval.seeds, "eval", specs_for,
                           cfg.eval.runs, progress, all_objects=True)
    timings["evaluation_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    summary = write_outputs(cfg, out, om, evaluation, lam, main, front, planners, timings, command,
                            commit)
    log(f"done in {timings['total_s']:.1f} s -> {out}")
    return summary


def write_outputs(cfg, out: Path, om, evaluation: dict, lam: dict, main: dict, front: dict,
                  planners: Planners, timings: dict, command: str, commit: str = "") -> dict:
    from avr.aor import objects
    targets = [(k, v) for k, v in evaluation.items() if k[2] == 0]
    methods = list(main)
    per_object, pooled_runs = {}, {}
    for name in methods:
        for (seed, si, oi), res in targets:
            per_object.setdefault(res["_truth"]["cls"], {}).setdefault(name, []).append(res[name])
    summary_objects = {c: {m: method_row(pool(v)) for m, v in per.items()}
                       for c, per in per_object.items()}
    all_runs = {m: pool([res[m] for _, res in targets]) for m in list(main) + list(front)}
    all_rows = {m: method_row(all_runs[m]) for m in methods}
    tests = {f"proposed_vs_{b}": paired(all_runs["proposed"], all_runs[b])
             for b in ("nvp_matched", "nvp", "nvp_lambda0", "greedy", "random", "static")}
    tests_per_object = {c: {f"proposed_vs_{b}": paired(pool(per["proposed"]), pool(per[b]))
                            for b in ("nvp_matched", "nvp", "nvp_lambda0")}
                        for c, per in per_object.items()}
    pareto = []
    for name in list(front) + ["proposed", "nvp_matched", "nvp_lambda0", "nvp"]:
        spec = main.get(name) or front[name]
        r = method_row(all_runs[name])
        pareto.append(dict(name=name, kind=spec.kind, lambda_scale=spec.lambda_scale
                           if spec.kind == "proposed" else 0.0, scan_cost=spec.scan_cost,
                           torque=r["torque"], torque_per_scan=r["torque_per_scan"],
                           final_belief=r["final_belief"], accuracy=r["accuracy"],
                           steps=r["steps"]))
    others = {}
    for (seed, si, oi), res in evaluation.items():
        if oi == 0:
            continue
        for m in methods:
            others.setdefault(res["_truth"]["cls"], {}).setdefault(m, []).append(res[m])
    objects_rows = {c: {m: method_row(pool(v)) for m, v in per.items()} for c, per in others.items()}
    truth = [dict(seed=k[0], scene=k[1], object=k[2], **{a: (list(b) if isinstance(b, tuple) else b)
                                                         for a, b in res["_truth"].items()})
             for k, res in evaluation.items()]
    est_err = [float(np.hypot(*(np.array(t["est"]) - np.array(t["xy"])))) for t in truth]
    summary = dict(
        objects=summary_objects, all_targets=all_rows, goal=goal(all_rows),
        paired=tests, paired_per_object=tests_per_object, lambda_selection=lam, pareto=pareto,
        other_objects=objects_rows,
        protocol=dict(eval_seeds=list(cfg.eval.seeds), runs_per_target_and_seed=cfg.eval.runs,
                      tune_seeds=list(cfg.tune.seeds), tune_runs=cfg.tune.runs,
                      instance_jitter=cfg.perception.instance_jitter,
                      random_yaw=cfg.eval.random_yaw, yaw_grid_margin_deg=cfg.eval.yaw_grid_margin_deg,
                      target_yaws_deg=[t["yaw_deg"] for t in truth if t["object"] == 0],
                      position_estimate_error_cm=dict(mean=100 * float(np.mean(est_err)),
                                                      max=100 * float(np.max(est_err))),
                      plan_positions=sorted({str(t["key"]) for t in truth})),
        solver=planners.info, timings=timings, command=command, commit=commit,
        model=dict(hypotheses=om.hyps.num, observations=om.num_observations,
                   classes=[objects.class_names()[c] for c in om.class_ids]))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=json_default))
    write_tables(out, summary_objects)
    write_pareto(out, pareto)
    runs_out = {f"{k[0]}/{k[1]}/{k[2]}": dict(truth=res["_truth"], **{
        m: {f: np.asarray(res[m][f]).tolist() for f in RUN_FIELDS + ("trace_views",)}
        for m in methods}) for k, res in evaluation.items()}
    (out / "runs.json").write_text(json.dumps(runs_out, default=json_default))
    for c, per in per_object.items():
        plot_fig2(out / f"fig2_{c}.png", c, {m: pool(per[m]) for m in ("proposed", "nvp_matched", "nvp")},
                  methods=("proposed", "nvp_matched", "nvp"))
    g = summary["goal"]
    log(f"energy per scan: proposed {all_rows['proposed']['torque_per_scan']:.1f}, nvp_matched "
        f"{all_rows['nvp_matched']['torque_per_scan']:.1f} ({100 * g['per_scan_saving']:.1f} % "
        f"lower); accuracy {g['accuracy_proposed']:.3f} vs {g['accuracy_reference']:.3f}; "
        f"met: {g['met']}")
    return summary


def _commit() -> str:
    """HEAD of the checkout (AVR_COMMIT when set: a run from an exported copy of a commit)."""
    import os
    import subprocess
    if os.environ.get("AVR_COMMIT"):
        return os.environ["AVR_COMMIT"]
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def write_pareto(out: Path, pareto: list) -> None:
    """pareto.csv and pareto.png: mean energy per run against mean final belief of the true class."""
    cols = ("name", "kind", "lambda_scale", "scan_cost", "torque", "torque_per_scan",
            "final_belief", "accuracy", "steps")
    lines = [",".join(cols)] + [",".join(str(p[c]) for c in cols) for p in pareto]
    (out / "pareto.csv").write_text("\n".join(lines) + "\n")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4.2))
    # "proposed" is one of the lambda-scale points (the chosen one): drawn once, labelled so.
    chosen = {p["lambda_scale"] for p in pareto if p["name"] == "proposed"}
    for kind, label, marker in (("proposed", "proposed (λ scale)", "o"),
                                ("nvp_lambda0", "NVP λ=0 + scan cost c", "s"),
                                ("nvp", "NVP (Atanasov)", "^")):
        pts = sorted([p for p in pareto if p["kind"] == kind and p["name"] != "proposed"],
                     key=lambda p: p["torque"])
        if not pts:
            continue
        ax.plot([p["torque"] for p in pts], [p["final_belief"] for p in pts], marker=marker,
                linestyle="-" if len(pts) > 1 else "none", label=label)
        for p in pts:
            tag = {"proposed": f"λ×{p['lambda_scale']:g}", "nvp_lambda0": f"c={p['scan_cost']:.2g}",
                   "nvp": "NVP"}[kind]
            if kind == "proposed" and p["lambda_scale"] in chosen:
                tag += " (chosen)"
            if p["name"] == "nvp_matched":
                tag = f"matched c={p['scan_cost']:.2g}"
            ax.annotate(tag, (p["torque"], p["final_belief"]), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("energy: mean Σ ||g(q)||² per run [N²m²]")
    ax.set_ylabel("mean final belief of the true class")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "pareto.png", dpi=110)
    plt.close(fig)


def replot(out: Path) -> None:
    """Redraw pareto.png (and pareto.csv) of a finished run from its summary.json."""
    write_pareto(out, json.loads((out / "summary.json").read_text())["pareto"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.aor", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="YAML config (configs/aor_small.yaml)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key, e.g. eval.runs=50 (repeatable)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    ap.add_argument("--prepare-only", action="store_true",
                    help="run the perception, viewpoint-table and test-scan stages only (cache)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    command = "python -m experiments.aor " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        if args.prepare_only:
            prepare_stages(cfg, progress=not args.no_progress)
        else:
            run(cfg, Path(args.out), progress=not args.no_progress, command=command)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
