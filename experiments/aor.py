"""Paper 2 end to end: energy-saving active object recognition with the Panda (Tables I, II, Fig. 2).

    python -m experiments.aor --config configs/aor_small.yaml --out DIR [--set eval.runs=50]

Stages (each cached under cfg.cache_dir, keyed by a hash of its inputs and of the source of the
modules it runs, so that a rerun only redoes what changed):
  1. VP-tree recogniser: training views of every class at yaw 0 (avr.aor.classifier);
  2. observation model Pr(o | v, h) from noisy simulated scans (avr.aor.obsmodel);
  3. viewpoint table per object position: IK configuration, reachability, J_M = 1/man(q),
     J_E = ||g(q)||^2 of every planning viewpoint (avr.robot);
  4. test scans of each evaluation scene (fresh noise seeds, other objects present);
  5. the MOMDPs of the proposed planner and of NVP solved with the core solver (avr.aor.task,
     avr.aor.planner);
then episodes of every method (avr.aor.evaluate), the summary, tables and plots.

Several objects: every object of a scene is recognised object by object (its own belief, its own
hemisphere of viewpoints, its own episode); summary.json reports the target object of each scene,
objects.csv every object.

Writes DIR/summary.json {object: {method: {belief, steps, torque, accuracy, e_loc_cm,
e_ori_deg}}}, DIR/table1.{md,csv}, DIR/table2.{md,csv}, DIR/objects.csv, DIR/runs.json,
DIR/fig2_<object>.png, DIR/meta.json (config, command, timings, solver bounds).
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

METHODS = ("proposed", "nvp", "greedy", "random", "static")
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


def test_scans(cfg: Config, rec, om, scene_spec, obj_index: int, views, progress: bool) -> dict:
    """Stage 4: M fresh noisy scans of the whole scene from each reachable viewpoint of the
    object `obj_index`: observation id, segment centroid, seen flag. views [Vr] grid indices."""
    from avr.aor import objects, recognition
    scene = objects.make_scene([(c, x, y, np.radians(yaw)) for c, x, y, yaw in scene_spec])
    obj = scene.objects[obj_index]
    grid = planning_grid(cfg)
    poses = grid.poses((obj.x, obj.y))[views]
    m = cfg.eval.test_scans

    def compute():
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(views) * m, desc=f"test scans {obj.name}", mininterval=2.0,
                       file=sys.stderr)
        obs = np.zeros((len(views), m), np.int64)
        cent = np.zeros((len(views), m, 3))
        seen = np.zeros((len(views), m), bool)
        for i, pose in enumerate(poses):
            az = recognition.camera_azimuth(pose[:3, 3], (obj.x, obj.y))
            for j in range(m):
                rng = np.random.default_rng([cfg.seed, 77, obj_index, int(views[i]), j])
                ob = rec.observe(scene, pose, (obj.x, obj.y), rng)
                c, yaw = rec.classify(ob, az)
                obs[i, j] = int(om.observation(c, yaw))
                seen[i, j] = ob.seen
                cent[i, j] = ob.centroid if ob.seen else 0.0
                if bar is not None:
                    bar.update(1)
        if bar is not None:
            bar.close()
        return dict(obs=obs, centroid=cent, seen=seen)

    inputs = dict(scene=[list(s) for s in scene_spec], obj=obj_index, views=np.asarray(views),
                  m=m, seed=cfg.seed, settings=perception_settings(cfg),
                  tree=float(rec.vp_tree.tree.centroids.sum()), docs=rec.vp_tree.num_docs,
                  layout=[om.layout.offset, om.layout.size, om.layout.yaw_bins])
    return cached_npz(cfg.cache_dir, "testscans", inputs, compute,
                      modules=tuple(f"avr/aor/{n}.py" for n in ("objects", "sensor", "segmentation",
                                                               "fpfh", "vocab_tree", "recognition",
                                                               "obsmodel")))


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


def planning_model(cfg: Config, om, table: dict) -> PlanningModel:
    from avr.aor import objects, task
    views = np.flatnonzero(table["reachable"])
    periods = [objects.catalogue()[c].yaw_period for c in om.class_ids]
    decision = task.decision_cost(om.hyps.hyp_class, om.hyps.hyp_yaw, periods,
                                  cfg.cost.wrong_class, cfg.cost.orientation_weight)
    dist = task.viewpoint_distances(table["positions"][views])
    move = cfg.cost.move_fixed + cfg.cost.move_per_m * dist
    return PlanningModel(views=views, obs_prob=om.obs_prob[views], move_cost=move,
                         decision=decision, j_m=table["j_m"][views], j_e=table["j_e"][views],
                         offset=om.offset[views], yaw_period=task.periods_array(periods))


def view_cost(cfg: Config, pm: PlanningModel, method: str) -> np.ndarray:
    from avr.aor import task
    lam_m, lam_e = (cfg.proposed.lambda_m, cfg.proposed.lambda_e) if method == "proposed" else (0.0, 0.0)
    return task.view_costs(pm.j_m, pm.j_e, lam_m, lam_e, float(np.mean(pm.j_m)),
                           float(np.mean(pm.j_e)))


def solve_planner(cfg: Config, pm: PlanningModel, method: str, tag: str) -> tuple:
    """Stage 5: solve the MOMDP of `method` (proposed / nvp); cached alpha vectors."""
    from avr.aor import planner, task
    from avr.pomdp.model import AlphaVectors
    vc = view_cost(cfg, pm, method)

    def compute():
        model = task.build_momdp(pm.obs_prob, pm.move_cost, vc, pm.decision, cfg.solver.discount)
        log(f"solving {method} ({tag}): A={model.num_actions} X={model.num_x} Y={model.num_y} "
            f"O={model.num_observations}, timeout {cfg.solver.timeout:g} s")
        res = planner.solve_policy(model, timeout=cfg.solver.timeout,
                                   precision=cfg.solver.precision, seed=cfg.seed)
        log(f"  {method}: lower {res.lower:.4f} upper {res.upper:.4f} ({res.num_alpha} vectors, "
            f"{res.time_s:.1f} s)")
        return dict(values=np.asarray(res.alphas.values), action=np.asarray(res.alphas.action),
                    x=np.asarray(res.alphas.x), lower=np.float64(res.lower),
                    upper=np.float64(res.upper), time_s=np.float64(res.time_s))

    inputs = dict(obs=hashlib.sha256(np.ascontiguousarray(pm.obs_prob).tobytes()).hexdigest(),
                  move=pm.move_cost, view=vc, decision=pm.decision, solver=cfg.solver,
                  seed=cfg.seed)
    out = cached_npz(cfg.cache_dir, f"policy-{method}", inputs, compute, modules=_PLANNING_MODULES)
    alphas = AlphaVectors(values=out["values"], action=out["action"], x=out["x"])
    policy = planner.make_alpha_policy(alphas, pm.obs_prob, pm.move_cost, vc, pm.decision,
                                       cfg.solver.discount, lookahead=cfg.solver.lookahead)
    info = dict(lower=float(out["lower"]), upper=float(out["upper"]), time_s=float(out["time_s"]),
                num_alpha=int(out["values"].shape[0]))
    return policy, info


# ---------------------------------------------------------------------------------------------
# Episodes

def method_kernel(cfg: Config, method: str, pm: PlanningModel, policies: dict, om):
    import jax.numpy as jnp
    from avr.aor import baselines, planner
    if method in ("proposed", "nvp"):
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


def run_object(cfg: Config, om, pm: PlanningModel, policies: dict, scans: dict, table: dict,
               true_class: int, true_yaw_deg: float, true_xy, runs: int, seed: int) -> dict:
    """Every method's runs on one object (the same initial viewpoints and scan offsets)."""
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
    x0 = jnp.asarray(rng.integers(0, vr, size=runs), jnp.int32)
    offsets = jnp.asarray(rng.integers(0, m, size=(runs, vr)), jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    out = {}
    for method in METHODS:
        choose, params = method_kernel(cfg, method, pm, policies, om)
        res = evaluate.run_batch_jit(choose, params, tables, keys, x0, offsets)
        out[method] = {k: np.asarray(v) for k, v in res.items()}
    return out


# ---------------------------------------------------------------------------------------------
# Outputs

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
    labels = {"proposed": "ours (λ1, λ2 > 0)", "nvp": "NVP (λ1 = λ2 = 0)", "greedy": "greedy IG",
              "random": "random", "static": "static"}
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

def scenes(cfg: Config) -> list:
    """One scene per target class: [(class, x, y, yaw_deg), ...], the target first."""
    tx, ty = cfg.eval.target_position
    return [[(t, float(tx), float(ty), float(cfg.eval.target_yaw_deg))]
            + [(d[0], float(d[1]), float(d[2]), float(d[3])) for d in cfg.eval.distractors]
            for t in cfg.eval.targets]


def prepare_stages(cfg: Config, progress: bool = True) -> None:
    """Stages 1-4 only (perception, viewpoint tables, test scans): fills the cache, solves nothing
    (e.g. to run the perception on one machine and the solves on another)."""
    rec, om = build_perception(cfg, progress)
    for spec in scenes(cfg):
        for oi, (c, x, y, yaw) in enumerate(spec):
            table = robot_table(cfg, (round(x, 6), round(y, 6)))
            test_scans(cfg, rec, om, spec, oi, np.flatnonzero(table["reachable"]), progress)


def run(cfg: Config, out: Path, progress: bool = True, command: str = "") -> dict:
    import jax
    jax.config.update("jax_compilation_cache_dir", str(REPO / ".cache" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from avr.aor import objects
    t_start = time.perf_counter()
    timings = {}
    out.mkdir(parents=True, exist_ok=True)
    rec, om = build_perception(cfg, progress)
    timings["perception_s"] = time.perf_counter() - t_start

    # Per object position: viewpoint table, planning model and the two solved planners.
    positions = {}
    solver_info = {}
    t = time.perf_counter()
    for spec in scenes(cfg):
        for c, x, y, yaw in spec:
            key = (round(x, 6), round(y, 6))
            if key in positions:
                continue
            table = robot_table(cfg, key)
            pm = planning_model(cfg, om, table)
            log(f"object position {key}: {len(pm.views)} of {len(table['reachable'])} viewpoints "
                f"reachable")
            policies = {}
            for method in ("proposed", "nvp"):
                policies[method], solver_info[f"{method}@{key}"] = solve_planner(
                    cfg, pm, method, f"object at {key}")
            positions[key] = (table, pm, policies)
    timings["planning_s"] = time.perf_counter() - t

    t = time.perf_counter()
    batches = [(cfg.eval.runs, out)]
    if cfg.eval.large_runs > 0:
        batches.append((cfg.eval.large_runs, out / f"runs{cfg.eval.large_runs}"))
    results = {}
    for runs, where in batches:
        results[runs] = evaluate_and_write(cfg, rec, om, positions, runs, where, progress)
    timings["episodes_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t_start
    for runs, where in batches:
        comp = comparison(results[runs])
        meta = dict(command=command, config=dataclasses.asdict(cfg), runs_per_object=runs,
                    timings=timings, solver=solver_info, comparison=comp,
                    model=dict(hypotheses=om.hyps.num, observations=om.num_observations,
                               classes=[objects.class_names()[c] for c in om.class_ids]),
                    viewpoints={f"{k}": dict(reachable=int(len(v[1].views)),
                                             total=int(len(v[0]["reachable"])),
                                             source=str(v[0].get("source", "")))
                                for k, v in positions.items()})
        (where / "meta.json").write_text(json.dumps(meta, indent=2, default=json_default))
        if comp:
            log(f"{runs} runs per object: energy saving vs NVP {100 * comp['saving']:.1f} % "
                f"(accuracy {comp['accuracy_proposed']:.2f} vs {comp['accuracy_nvp']:.2f}); "
                f"goal met: {comp['goal_met']}")
    log(f"done in {timings['total_s']:.1f} s -> {out}")
    return results[cfg.eval.runs]


def evaluate_and_write(cfg: Config, rec, om, positions: dict, runs: int, out: Path,
                       progress: bool) -> dict:
    """Episodes of every method on every object of every scene; summary, tables, plots in out."""
    from avr.aor import evaluate, objects
    out.mkdir(parents=True, exist_ok=True)
    summary, per_object, runs_out = {}, [], {}
    for si, spec in enumerate(scenes(cfg)):
        for oi, (c, x, y, yaw) in enumerate(spec):
            table, pm, policies = positions[(round(x, 6), round(y, 6))]
            scans = test_scans(cfg, rec, om, spec, oi, pm.views, progress)
            res = run_object(cfg, om, pm, policies, scans, table, objects.class_index(c), yaw,
                             (x, y), runs, cfg.seed * 1000 + si * 10 + oi)
            rows = {m: {k: _clean(v) for k, v in evaluate.summarise(res[m]).items()}
                    for m in METHODS}
            per_object.append((spec[0][0], oi, c, rows))
            if oi == 0:
                summary[c] = rows
                runs_out[c] = {m: {k: np.asarray(v).tolist() for k, v in res[m].items()
                                   if k in ("belief", "steps", "torque", "correct", "guess",
                                            "e_loc_cm", "e_ori_deg", "trace_views",
                                            "trace_belief", "trace_energy")}
                               for m in METHODS}
                plot_fig2(out / f"fig2_{c}.png", c, res)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    write_tables(out, summary)
    lines = ["scene_target,object_index,object,method," + ",".join(METRICS)]
    for target, oi, c, rows in per_object:
        for method, s in rows.items():
            lines.append(f"{target},{oi},{c},{method}," + ",".join(str(s[k]) for k in METRICS))
    (out / "objects.csv").write_text("\n".join(lines) + "\n")
    (out / "runs.json").write_text(json.dumps(runs_out))
    return summary
    return summary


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
