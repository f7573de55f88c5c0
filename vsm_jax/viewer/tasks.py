"""The viewer's planning and damage runs: the library's planners and damage pipeline at sizes
that answer in seconds on a CPU, returning plain dicts of arrays a panel draws.

Every number a panel prints as "true" comes from MuJoCo (`planning.targets`, the exact
geometry), never from the self-model. Solvers are jitted once per model and size and kept in
the closure `make_planner` returns, so the second plan of a task does not compile again.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import jax
import numpy as np

from vsm_jax import resilience as D
from vsm_jax.core.model import kinematic_features, query_sdf
from vsm_jax.planning import ee_head as E
from vsm_jax.planning import ik, rrt, targets
from vsm_jax.resilience import parts as P
from vsm_jax.robot import description as R
from vsm_jax.viewer.views import Model, home_pose

TASKS = ("touch-any", "touch-ee", "avoid")


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    inits: int = 128  # parallel joint-angle initialisations of the touch solver
    iters: int = 200  # Adam steps of the touch solver
    lr: float = 0.05  # its learning rate (radians)
    radius: float = targets.SPHERE_RADIUS  # sphere radius, metres
    time_limit: float = 2.0  # avoid: seconds for the sampling planner
    goals: int = 4  # avoid: touching candidates offered to the planner as goals
    tau: float | None = None  # avoid: collision threshold in metres (None: tuned in MuJoCo)
    tune_poses: int = 300  # avoid: poses near the cube tau is tuned on
    ee_poses: int = 5000  # touch-ee without a shipped head: poses to fit one on
    frames: int = 40  # animation frames of the joint-space path
    seed: int = 0

    def __post_init__(self):
        if self.inits < 1 or self.iters < 1 or self.frames < 2:
            raise ValueError("inits and iters must be >= 1 and frames >= 2")
        if not self.radius > 0:
            raise ValueError(f"sphere radius must be positive metres; got {self.radius}")


def path_frames(path, n: int) -> np.ndarray:
    """n poses evenly spaced (by joint-space arc length) along a piecewise-linear path."""
    path = np.atleast_2d(np.asarray(path, np.float64))
    if len(path) == 1:
        return np.repeat(path, n, 0).astype(np.float32)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0:
        return np.repeat(path[:1], n, 0).astype(np.float32)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, path[:, j]) for j in range(path.shape[1])], 1).astype(
        np.float32
    )


def ee_head_for(model: Model, cfg: PlanConfig) -> tuple[dict, str]:
    """The end-effector head on the model's frozen kinematic features: the one saved beside
    the checkpoint, else one fitted here on `cfg.ee_poses` random poses (MuJoCo FK)."""
    if model.directory is not None and (model.directory / E.HEAD_FILES[0]).is_file():
        return E.load_head(model.directory)[0], f"loaded from {model.directory}"
    feats = functools.partial(kinematic_features, model.params)
    q, ee = E.ee_dataset(model.robot, cfg.ee_poses, seed=cfg.seed + 7)
    head, info = E.train_head(feats, q, ee, steps=300, seed=cfg.seed)
    return (
        head,
        f"fitted here on {cfg.ee_poses} poses (train error {100 * info['train_error_m']:.2f} cm)",
    )


def make_planner(model: Model, cfg: PlanConfig = PlanConfig(), log: Callable = print):
    """Returns plan(task, centre) -> dict for the three tasks on this model. The solvers, the
    end-effector head and Task 3's collision checker are built on first use and kept."""
    robot = model.robot
    sdf_fn = functools.partial(query_sdf, model.params)
    home = home_pose(robot)
    cube = targets.Cube()
    built: dict = {}

    def solver(kind: str):
        if kind not in built:
            if kind == "any":
                obj, gap = ik.metric_objective(sdf_fn), ik.body_gap(sdf_fn)
            else:
                ee_fn = built.setdefault("ee_fn", E.head_ee_fn(ee_head(), feats()))
                obj, gap = ik.ee_objective(sdf_fn, ee_fn), ik.ee_gap(ee_fn)
            built[kind] = jax.jit(
                ik.make_touch_solver(
                    obj, robot.lower, robot.upper, cfg.inits, cfg.iters, cfg.lr, gap, home
                )
            )
        return built[kind]

    def feats():
        return functools.partial(kinematic_features, model.params)

    def ee_head():
        if "head" not in built:
            built["head"], src = ee_head_for(model, cfg)
            log(f"end-effector head {src}")
        return built["head"]

    def checker():
        if "checker" not in built:
            built["checker"] = rrt.build_checker(
                robot, sdf_fn, cube, cfg.tau, n_tune=cfg.tune_poses, seed=cfg.seed + 1000
            )
        return built["checker"]

    def plan(task: str, centre, key_index: int = 0) -> dict:
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}; got {task!r}")
        c = targets.check_target(robot, centre, cfg.radius)
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), key_index)
        t0 = time.perf_counter()
        sol = jax.block_until_ready(
            solver("any" if task == "touch-any" else "ee")(key, (c, cfg.radius))
        )
        out = {
            "task": task,
            "target": c,
            "radius": cfg.radius,
            "predicted_distance_m": float(sol.predicted_distance),
            "obstacle": cube if task == "avoid" else None,
        }
        if task != "avoid":
            path = np.stack([home, np.asarray(sol.qpos)])
            out.update(plan_found=True, planner="touch solver", min_clearance_m=None)
        else:
            chk, rep = checker()
            if not chk.state_valid(home):
                raise ValueError("the home pose collides with the cube according to the self-model")
            goals = rrt.select_goals(
                sol.candidates,
                sol.objectives,
                chk.clearance(np.asarray(sol.candidates)),
                chk.state_threshold,
                max_goals=cfg.goals,
                order="objective",
            )
            if len(goals) == 0:
                res = {"path": None, "solved": False, "planner": None}
            else:
                res = rrt.plan_rrt(
                    chk, robot.lower, robot.upper, home, goals, cfg.time_limit, seed=cfg.seed
                )
            found = bool(res["solved"]) and res["path"] is not None
            path = np.asarray(res["path"]) if found else np.stack([home])
            ver = targets.verify_trajectory(robot, path, cube) if found else {}
            out.update(
                plan_found=found,
                planner=res["planner"],
                tau_m=chk.tau,
                min_clearance_m=ver.get("min_clearance"),
                collision_free=ver.get("collision_free"),
            )
        q_end = path[-1]
        out["seconds"] = time.perf_counter() - t0
        out["qpos"] = np.asarray(q_end, np.float32)
        out["path"] = np.asarray(path, np.float32)
        out["frames"] = path_frames(path, cfg.frames)
        out["ee_path"] = R.ee_position(robot, path_frames(path, 4 * cfg.frames))
        # The answer as MuJoCo measures it: the end effector for the EE tasks, the whole body
        # for touch-any (each beside the other).
        out["true_body_distance_m"] = targets.true_sphere_distance(robot, q_end, c, cfg.radius)
        out["true_ee_distance_m"] = targets.true_ee_distance(robot, q_end, c, cfg.radius)
        out["true_distance_m"] = (
            out["true_body_distance_m"] if task == "touch-any" else out["true_ee_distance_m"]
        )
        return out

    return plan


def plan_summary(res: dict) -> str:
    """Markdown lines of a plan's result: the MuJoCo-verified distance first."""
    mm = lambda v: "–" if v is None else f"{1e3 * v:.1f} mm"  # noqa: E731
    what = "body" if res["task"] == "touch-any" else "end effector"
    lines = [
        f"**{res['task']}**: true distance (MuJoCo), {what} to sphere: "
        f"**{mm(res['true_distance_m'])}**",
        f"predicted by the self-model: {mm(res['predicted_distance_m'])}",
    ]
    if res["task"] != "touch-any":
        lines.append(f"whole body to sphere (MuJoCo): {mm(res['true_body_distance_m'])}")
    if res["task"] == "avoid":
        if res["plan_found"]:
            free = "collision-free" if res["collision_free"] else "COLLIDES"
            lines.append(
                f"path ({res['planner']}, {len(res['path'])} waypoints): true clearance to the "
                f"cube (MuJoCo) **{mm(res['min_clearance_m'])}**, {free}; τ {mm(res['tau_m'])}"
            )
        else:
            lines.append("no collision-free path found within the time limit")
    lines.append(f"solved in {res['seconds']:.2f} s")
    return "  \n".join(lines)


# --------------------------------------------------------------------------- damage

DAMAGE_SCENARIOS = ("broken-motor", "extended-link")


@dataclasses.dataclass(frozen=True)
class DamageConfig:
    method: str = "cameras"  # how the changed body is observed: "cameras" or "exact" geometry
    width: int = 160  # camera image width (height: 3/4 of it)
    points: int = 1024  # cloud points per observation
    calib_poses: int = 8  # intact poses the detection threshold is calibrated on
    detect_poses: int = 8  # commanded poses of the detection set
    recover_poses: int = 20  # new observations recovery learns from
    val_poses: int = 4  # of those, kept apart to select the recovered model
    heldout_poses: int = 2  # changed poses the recovery is scored on
    recover_steps: int = 100  # broken motor: fine-tuning steps from the clamped repair
    part_steps: int = 200  # topology change: Adam steps per attached-part candidate
    max_capsules: int = 1  # topology change: capsules per part candidate
    recover_anyway: bool = False  # recover (as a topology change) even when nothing is detected
    seed: int = 0


def damage_scenarios(model: Model) -> tuple[tuple[str, ...], str | None]:
    """The damage scenarios offered for the model's robot, and why any other is not (None
    when all are): a broken motor at any moved joint; a stick on the end-effector link
    where the robot's travelling links start at a moved joint's body (the changed body is
    rebuilt with the same travelling links)."""
    if not isinstance(model.params, dict):
        return (), "damage runs need self-model params"
    try:
        D.ExtendedLink().validate(model.robot)
    except ValueError as e:
        return ("broken-motor",), f"extended link: not on this robot ({e})"
    return DAMAGE_SCENARIOS, None


def make_damage(scenario: str, joint: str | None, angle_rad: float | None, robot: R.Robot):
    """The scenario the panel asks for on `robot` (the model's), checked against it."""
    if scenario == "broken-motor":
        if joint is None or angle_rad is None:
            raise ValueError("a broken motor needs a joint and its stuck angle")
        s = D.BrokenMotor(joint, float(angle_rad))
    elif scenario == "extended-link":
        s = D.ExtendedLink()
    else:
        raise ValueError(f"scenario must be one of {DAMAGE_SCENARIOS}; got {scenario!r}")
    s.validate(robot)
    return s


def run_damage(
    model: Model, scen, cfg: DamageConfig = DamageConfig(), log: Callable = print
) -> dict:
    """Detect, identify and recover from one damage scenario with the self-model (the
    library's pipeline at small sizes). Returns what the damage panel shows: the observed
    cloud of one commanded pose, the commanded and actual angles, the detection, the
    diagnosis, the identified pose and the recovered params, with timings."""
    if not isinstance(model.params, dict):
        raise ValueError("damage runs need self-model params")
    robot = model.robot
    kw = dict(
        n_points=cfg.points,
        n_off=cfg.points,
        method=cfg.method,
        robot=robot,
        scene_box=model.scene_box,
    )
    if cfg.method == "cameras":
        kw.update(width=cfg.width, height=cfg.width * 3 // 4)
    seeds = [int(s) for s in np.random.SeedSequence(cfg.seed).generate_state(4)]
    dcfg = D.DetectConfig(points=min(cfg.points, 512))
    t_all = time.perf_counter()

    log("observing the intact body (calibration)…")
    intact = D.observe(D.Intact(), R.sample_qpos(robot, cfg.calib_poses, seeds[0]), seed=1, **kw)
    calib = D.calibrate(model.params, intact, dcfg, set_poses=cfg.detect_poses)
    log("observing the changed body…")
    cur = D.observe(scen, R.sample_qpos(robot, cfg.detect_poses, seeds[1]), seed=2, **kw)
    det = D.detect(model.params, cur, calib, None, dcfg)
    out = {"scenario": scen, "observation": cur, "detect": det, "calibration": calib.to_dict()}
    log(f"detect: {1e3 * det['score_m']:.2f} mm vs threshold {1e3 * det['threshold_m']:.2f} mm")

    log("identifying the pose behind the first cloud…")
    icfg = D.IdentifyConfig(elites=4, samples=64, coarse_steps=4, rounds=8, points=128, chunk=256)
    t0 = time.perf_counter()
    ident = D.identify_pose(model.params, cur.points[0], robot, icfg, seed=cfg.seed)
    out["identify_s"] = time.perf_counter() - t0
    out["inferred"] = np.asarray(ident["angles"], np.float32)
    hyp = None
    if det["detected"]:
        log("fitting the stuck-joint hypothesis over the detection set…")
        hcfg = D.HypothesisConfig(coarse_deg=6.0, fine_deg=1.0, points=256, off_points=128)
        hyp = D.fit_stuck_joint(model.params, cur, robot, calib, hcfg, dcfg)
    diag = D.diagnose(
        robot, cur.commands[:1], out["inferred"][None], det["detected"], hypothesis=hyp
    )
    out["diagnosis"] = diag
    out["hypothesis"] = hyp
    out["recovery"] = None
    if diag["identified"] == "none" and not cfg.recover_anyway:
        out["seconds"] = time.perf_counter() - t_all
        return out

    log("observing the changed body for recovery…")
    held = D.observe(scen, R.sample_qpos(robot, cfg.heldout_poses, seeds[2]), seed=3, **kw)
    new = D.observe(scen, R.sample_qpos(robot, cfg.recover_poses, seeds[3]), seed=4, **kw)
    before = D.summary_error(D.observation_errors(model.params, held, dcfg))
    head_file = None if model.directory is None else model.directory / "frame_head.npz"
    if diag["identified"] == "broken-motor":
        j = robot.joint_names.index(diag["joint"])
        start = D.clamp_params(model.params, j, diag["angle_rad"])
        rcfg = D.RecoverConfig(
            steps=cfg.recover_steps,
            batch_poses=2,
            surface_points=256,
            offsurface_points=256,
            lr=3e-6,
            warmup_steps=20,
            steps_per_call=25,
            eval_every=25,
            val_poses=cfg.val_poses,
            distill_weight=1e3,
            distill_poses=2,
            distill_points=256,
            residual_tau=0.015,
            loss_weights=(("w_normal", 0.0), ("w_eikonal", 0.0)),
        )
        at = model.robot.joint_text(diag["joint"], diag["angle_rad"])
        log(f"recovering: fine-tuning from {diag['joint']} clamped at {at}…")
        rec = D.recover(
            start,
            new,
            held,
            None,
            robot,
            rcfg,
            dcfg,
            frozen_joints=(j,),
            scene_box=model.scene_box,
            log=lambda *a: None,
        )
        method = "fine-tune from the clamped repair"
    elif head_file is not None and head_file.is_file():
        head = E.load_head(model.directory, "frame_head")[0]
        pcfg = P.PartConfig(steps=cfg.part_steps, max_capsules=cfg.max_capsules)
        log("recovering: fitting a part attached to a link…")
        rec = P.recover_with_part(
            model.params, head, new, held, pcfg, cfg.val_poses, detect_cfg=dcfg
        )
        method = "attached part"
    else:
        rcfg = D.RecoverConfig(
            steps=cfg.recover_steps,
            batch_poses=2,
            surface_points=256,
            offsurface_points=256,
            lr=3e-6,
            val_poses=cfg.val_poses,
        )
        log("recovering: fine-tuning (no frame head beside this checkpoint)…")
        rec = D.recover(
            model.params,
            new,
            held,
            None,
            robot,
            rcfg,
            dcfg,
            scene_box=model.scene_box,
            log=lambda *a: None,
        )
        method = "fine-tune"
    out["recovery"] = {
        "method": method,
        "params": rec["params"],
        "before_m": before,
        "after_m": rec["selected_error_m"],
        "intact_m": D.summary_error(D.observation_errors(model.params, intact, dcfg)),
        "seconds": rec["time_s"],
        "part": rec.get("part"),
    }
    out["seconds"] = time.perf_counter() - t_all
    return out


def true_damaged_body(scen, commands, robot: R.Robot) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of `robot`'s changed body as MuJoCo poses it at the commanded
    angles: a broken motor's joint at its stuck angle, the arm with its stick."""
    intact = robot
    q = scen.actual(intact, np.atleast_2d(commands))[0]
    m = R.posed_mesh(scen.body(intact), q)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)


def damage_summary(res: dict, robot: R.Robot) -> str:
    """Markdown lines of a damage run: detection, diagnosis, recovery."""
    det, diag, scen = res["detect"], res["diagnosis"], res["scenario"]
    truth = (
        f"{scen.joint} stuck at {robot.joint_text(scen.joint, scen.angle_rad)}"
        if isinstance(scen, D.BrokenMotor)
        else f"a {100 * scen.length:.0f} cm stick on the end-effector link "
        f"({robot.body_name(robot.model.site_bodyid[robot.ee_site])})"
    )
    lines = [
        f"**truth**: {truth}",
        f"**detect**: {1e3 * det['score_m']:.2f} mm vs threshold {1e3 * det['threshold_m']:.2f} mm → "
        + ("**damage**" if det["detected"] else "no damage"),
    ]
    ident = diag["identified"]
    if ident == "broken-motor":
        lines.append(
            f"**identified**: broken motor, {diag['joint']} at "
            f"{robot.joint_text(diag['joint'], diag['angle_rad'])}"
        )
    else:
        lines.append(f"**identified**: {ident}")
    obs, inf = res["observation"], res["inferred"]
    lines.append(
        "the shown cloud's pose, commanded / actual / inferred from the cloud: "
        + ", ".join(
            f"{n} {robot.joint_text(n, a)} / {robot.joint_text(n, b)} / {robot.joint_text(n, c)}"
            for n, a, b, c in zip(robot.joint_names, obs.commands[0], obs.actual[0], inf)
        )
    )
    rec = res["recovery"]
    part = (rec or {}).get("part") or {}
    if rec is not None and "unexplained_points" in part:
        if part.get("link") is None:
            lines.append(
                f"no attached part lowered the validation error "
                f"({part['unexplained_points']} observed points the model could not explain)"
            )
        else:
            body = robot.body_name(P.link_bodies(robot)[part["link"]])
            radii = ", ".join(f"{1e3 * r:.1f}" for r in part.get("radii_m", []))
            lines.append(
                f"attached part: {part.get('capsules')} capsule(s) on {body}, radii {radii} mm"
            )
    if rec is not None:
        lines.append(
            f"**recovered** ({rec['method']}): held-out error {1e3 * rec['before_m']:.2f} → "
            f"**{1e3 * rec['after_m']:.2f} mm** (intact {1e3 * rec['intact_m']:.2f} mm) in "
            f"{rec['seconds']:.1f} s"
        )
    lines.append(f"{res['seconds']:.1f} s in all")
    return "  \n".join(lines)
