"""The paper's three planning tasks end to end: configuration, the self-model and its robot,
targets, heads, solvers, Task 3's planners and their verification in MuJoCo.

    model = load_self_model("runs/cpu")                 # the robot from its config.json
    cfg = PRESETS["cpu"]
    result = run_task("touch-ee", model, cfg, out="runs/plan-ee")

`PlanConfig` holds every setting (one frozen dataclass, a comment per field: the command
line is generated from it); `PRESETS` has sizes for a CPU, for one GPU and the paper's.
Everything a planner answers is judged by `targets` (MuJoCo, the exact geometry), never by
the self-model.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import PAPER_SCENE_BOX, kinematic_features, query_sdf
from vsm_jax.planning import contact as C
from vsm_jax.planning import ee_head as E
from vsm_jax.planning import ik, oracle, rrt, trajopt
from vsm_jax.planning import targets as T
from vsm_jax.robot.description import Robot, load_robot, posed_geom_meshes, sample_qpos
from vsm_jax.training.checkpoint import (
    DEFAULT_ROBOT,
    PRETRAINED,
    checkpoint_config,
    checkpoint_robot,
    load_checkpoint,
    load_pretrained,
)

TASKS = ("touch-any", "touch-ee", "avoid")
SHIPPED_HEADS = PRETRAINED / "widowx200"
APPROACH_HEAD = "ee_approach_head"


@dataclasses.dataclass(frozen=True)
class PlanConfig:
    num_targets: int = 100  # seeded sphere targets (when no targets file is given)
    radius: float = T.SPHERE_RADIUS  # sphere radius (metres)
    seed: int = 0  # seed of targets, initial candidates and planners
    objective: str = "contact"  # touch objective: contact (learned SDF on the sphere), metric (centre's gap), paper (SDF summed over sphere points)
    inits: int = 128  # candidates optimised in parallel per target (B)
    iters: int = 100  # Adam steps of Tasks 1 and 2
    lr: float = 0.02  # Adam step of Tasks 1 and 2 (radians)
    init: str = "screened"  # initial candidates: screened (best poses of a random bank) or uniform (the paper's)
    bank: int = 8192  # random poses screened for the initial candidates
    standoff: float = 0.001  # contact objective: the gap aimed at (metres)
    w_pen: float = 100.0  # contact objective: weight of a negative gap (penetration)
    cap_points: int = (
        6  # contact objective: samples on a ring around the sphere point facing the body
    )
    sphere_points: int = 4  # contact objective: samples spread over the whole sphere
    sphere_points_paper: int = 32  # paper objective: points on the sphere
    consistency: float = (
        1.0  # Task 1: weight of the field's self-consistency when choosing the answer
    )
    approach: bool = (
        True  # Task 2: touch along the end effector's pointing direction (approach head)
    )
    ee_poses: int = 50000  # random poses the end-effector heads train on
    ee_test_poses: int = 2000  # held-out poses for the heads' error
    ee_steps: int = 1000  # full-batch L-BFGS steps per head
    ee_activation: str = "sin"  # hidden activation of the heads on the self-model's features
    ee_omega: float = 0.5  # their hidden layer sin(omega * ...)
    scratch_baseline: bool = (
        True  # Task 2: also plan with the from-scratch head (the paper's baseline)
    )
    scratch_activation: str = "sin"  # the from-scratch head's hidden activation
    scratch_omega: float = 0.5  # the from-scratch head's omega
    planner: str = "trajopt"  # Task 3: trajopt (batched trajectories, RRT* fallback) or rrt (straight edge, then RRT*)
    tau: float | None = (
        None  # Task 3: certified clearance along edges (metres; default: tuned in MuJoCo)
    )
    tune_poses: int = 1000  # Task 3: held-out poses tau is tuned on
    goals: int = 4  # Task 3: goal states (clear Task 2 candidates) planned to at once
    waypoints: int = 32  # Task 3 trajopt: states per trajectory
    via_seeds: int = 7  # Task 3 trajopt: via-point seeds per goal (besides the straight line)
    via_pool: int = 512  # Task 3 trajopt: via-points scored per goal for those seeds
    score_states: int = 16  # Task 3 trajopt: states per scored via-point path
    score_grid: int = 3  # Task 3 trajopt: lattice points per cube edge when scoring
    traj_iters: int = 60  # Task 3 trajopt: most Adam steps
    traj_check_every: int = 10  # Task 3 trajopt: steps between feasibility checks
    traj_lr: float = 0.05  # Task 3 trajopt: Adam step (radians)
    slack: float = 0.01  # Task 3 trajopt: clearance kept above what certification needs (metres)
    speed_factor: float = 0.5  # Task 3 trajopt: share of a segment's half body motion a state must clear (1: one-step certificates)
    certify: int = (
        3  # Task 3 trajopt: best trajectories certified (in one call) before falling back
    )
    clearance_grid: int = (
        4  # Task 3 trajopt: lattice points per cube edge (filling the cube) of its clearance
    )
    obstacle_k: int = 8  # Task 3 trajopt: lowest lattice points penalised per state
    trace_steps: int = 3  # Task 3 trajopt: steps refining the lowest point
    fast_field: bool = False  # Task 3 trajopt: bf16 matmuls and the fast sine while optimising (the certifier stays float32)
    rrt_time_limit: float = 1.0  # Task 3: seconds per plan for OMPL's RRT* (fallback and baseline)
    fallback: bool = True  # Task 3 trajopt: run RRT* when no trajectory is certified
    num_pngs: int = 3  # solutions drawn as PNGs

    def __post_init__(self):
        choices = {
            "objective": ("contact", "metric", "paper"),
            "init": ("screened", "uniform"),
            "planner": ("trajopt", "rrt"),
            "ee_activation": ("sin", "tanh"),
            "scratch_activation": ("sin", "tanh"),
        }
        for k, allowed in choices.items():
            if getattr(self, k) not in allowed:
                raise ValueError(f"{k} must be one of {allowed}; got {getattr(self, k)!r}")
        positive = ("inits", "iters", "bank", "goals", "waypoints", "traj_iters", "ee_poses")
        for k in positive:
            if getattr(self, k) < 1:
                raise ValueError(f"{k} must be at least 1; got {getattr(self, k)}")
        if self.waypoints < 3:
            raise ValueError(f"waypoints must be at least 3; got {self.waypoints}")
        for k in ("radius", "lr", "traj_lr", "rrt_time_limit"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{k} must be a positive number; got {v}")
        if self.init == "screened" and self.bank < self.inits:
            raise ValueError(f"bank ({self.bank}) must hold at least inits ({self.inits}) poses")
        if self.num_targets < 1:
            raise ValueError(f"num_targets must be at least 1; got {self.num_targets}")

    def trajopt_config(self) -> trajopt.TrajOptConfig:
        return trajopt.TrajOptConfig(
            waypoints=self.waypoints,
            via_seeds=self.via_seeds,
            iters=self.traj_iters,
            check_every=self.traj_check_every,
            lr=self.traj_lr,
            slack=self.slack,
            speed_factor=self.speed_factor,
            via_pool=self.via_pool,
            score_states=self.score_states,
            score_grid=self.score_grid,
        )


PRESETS = {
    # One GPU: Tasks 1 and 2 for 100 targets in one vmapped call each; Task 3 per target.
    "gpu": PlanConfig(),
    # Two CPU cores: fewer, screened candidates, fewer sphere samples, shorter trajectories,
    # heads on fewer poses; the seeded targets 20.
    "cpu": PlanConfig(
        num_targets=20,
        inits=32,
        iters=80,
        bank=2048,
        cap_points=4,
        sphere_points=0,
        ee_poses=10000,
        ee_test_poses=1000,
        ee_steps=300,
        tune_poses=400,
        goals=2,
        waypoints=24,
        via_seeds=5,
        via_pool=128,
        score_states=12,
        traj_iters=60,
        clearance_grid=3,
        trace_steps=4,
    ),
    # The paper's sizes: 2048 uniform initialisations x 500 steps.
    "paper": PlanConfig(inits=2048, iters=500, init="uniform", lr=0.05),
}


def device_preset() -> tuple[str, str]:
    """(preset name, why): gpu where JAX finds an accelerator, else cpu."""
    dev = jax.devices()[0]
    if dev.platform in ("gpu", "cuda", "rocm", "tpu"):
        return "gpu", f"found {dev.platform} device {getattr(dev, 'device_kind', dev)}"
    return "cpu", "no GPU found: JAX runs on the CPU"


def describe(cfg: PlanConfig) -> str:
    return (
        f"{cfg.inits} candidates x {cfg.iters} steps ({cfg.init}), {cfg.num_targets} seeded "
        f"targets; Task 3: {cfg.planner}, {cfg.goals} goals x {1 + cfg.via_seeds} seeds x "
        f"{cfg.waypoints} states"
    )


# --------------------------------------------------------------------------- the model


class SelfModel(NamedTuple):
    """What the planners plan with: sdf(x, q) metres, the kinematic features (None for the
    exact oracle), the robot the checkpoint names, the model's domain and a description."""

    sdf_fn: object
    features_fn: object
    robot: Robot
    scene_box: tuple
    source: str
    checkpoint: str | None
    params: dict | None


def model_domain(params: dict | None, config: dict) -> tuple:
    """The self-model's domain: the scene box it was trained in (metres), from the params
    where they carry it, else from the checkpoint's config, else the paper's."""
    if params is not None and isinstance(params.get("domain"), dict):
        box = params["domain"].get("scene_box")
        if box is not None:
            return tuple(tuple(float(v) for v in np.asarray(b)) for b in box)
    if "scene_box" in config:
        return tuple(tuple(float(v) for v in b) for b in config["scene_box"])
    return PAPER_SCENE_BOX


def load_self_model(
    checkpoint: str | None = None, sdf_source: str = "model", robot: str | None = None
) -> SelfModel:
    """The self-model from `checkpoint` (default: the pretrained one) with its recorded
    robot, or the exact ground truth (`sdf_source="gt"`, on `robot`, default the WidowX)."""
    if sdf_source not in ("model", "gt"):
        raise ValueError(f"sdf source must be 'model' or 'gt'; got {sdf_source!r}")
    if sdf_source == "gt":
        r = load_robot(robot or DEFAULT_ROBOT)
        return SelfModel(
            oracle.make_fast_gt_sdf(r), None, r, None, "exact ground-truth SDF", None, None
        )
    if checkpoint:
        params = load_checkpoint(checkpoint)
        config = checkpoint_config(checkpoint)
        where = f"checkpoint {checkpoint}"
    else:
        params = load_pretrained()
        config = checkpoint_config(SHIPPED_HEADS)
        where = "the pretrained model"
    r = checkpoint_robot(config, robot, where)
    J = int(params["net"]["kin_0"]["kernel"].shape[0])
    if J != r.num_joints:
        raise ValueError(
            f"{where} takes {J} joint angles but robot {Path(r.path).name} moves "
            f"{r.num_joints} ({', '.join(r.joint_names)}): pass the robot it was trained on"
        )
    return SelfModel(
        functools.partial(query_sdf, params),
        functools.partial(kinematic_features, params),
        r,
        model_domain(params, config),
        checkpoint or "pretrained",
        checkpoint,
        params,
    )


# --------------------------------------------------------------------------- targets


def read_targets_file(path) -> np.ndarray:
    """Sphere centres (n, 3) metres from a JSON file holding a list of [x, y, z]."""
    p = Path(path)
    try:
        raw = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"targets file {p} is not valid JSON ({e})") from e
    except UnicodeDecodeError as e:
        raise ValueError(f"targets file {p} is not a text file ({e})") from e
    if not isinstance(raw, list):
        raise ValueError(
            f"targets file {p} must hold a list of sphere centres [x, y, z] in metres; "
            f"got a JSON {type(raw).__name__}"
        )
    if len(raw) == 0:
        raise ValueError(f"targets file {p} holds no targets (an empty list)")
    for i, c in enumerate(raw):
        ok = isinstance(c, list) and len(c) == 3
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in c)
        if not ok:
            raise ValueError(
                f"targets file {p}: target {i} must be [x, y, z] (three numbers, metres); got {c!r}"
            )
    return np.asarray(raw, np.float64)


def check_targets(robot: Robot, centres, radius: float, scene_box=None) -> np.ndarray:
    """Validated sphere centres (n, 3) float32: each finite, reachable, not inside the fixed
    body and, for a learned model, inside its domain (the scene box)."""
    out = []
    for i, c in enumerate(np.asarray(centres, np.float64).reshape(-1, 3)):
        c = T.check_target(robot, c, radius, f"target {i}")
        if scene_box is not None:
            T.check_in_domain(c, radius, scene_box, f"target {i}")
        out.append(c)
    return np.stack(out)


def seeded_targets(robot: Robot, cfg: PlanConfig, cube=None, scene_box=None) -> np.ndarray:
    """`cfg.num_targets` seeded sphere centres the end effector can touch (inside the
    model's domain where it has one; `targets.sample_targets`)."""
    centres, _ = T.sample_targets(robot, cfg.num_targets, cfg.seed, cfg.radius, cube, box=scene_box)
    return centres


# --------------------------------------------------------------------------- heads


class Heads(NamedTuple):
    ee_fn: object  # q -> end-effector site (3,)
    approach_fn: object  # q -> the approach point (3,) or None
    scratch_fn: object  # the from-scratch head's ee_fn, or None
    report: dict


def ee_head_poses(robot: Robot, n: int, n_test: int, seed: int):
    """(train q, train ee, test q, test ee): seeded random poses, MuJoCo end effector."""
    q, ee = E.ee_dataset(robot, n + n_test, seed=seed)
    return q[:n], ee[:n], q[n:], ee[n:]


def train_ee_heads(
    robot, features_fn, n, steps, seed, kw_k, kw_s, n_test=2000, scratch_from=None, poses=None
):
    """Both heads on the same poses with the same L-BFGS budget: (head, scratch, report).
    scratch_from: a directory whose from-scratch head was trained on these same poses;
    poses: `ee_head_poses(robot, n, n_test, seed)` when the caller has them already."""
    q, ee, _, _ = poses if poses is not None else ee_head_poses(robot, n, n_test, seed)
    t_s = None
    if scratch_from is not None:
        scratch, info_s = E.load_head(scratch_from, "ee_head_scratch")
        # the poses are recorded beside it, in the K head's metadata of the same run
        src_meta = E.load_head(scratch_from)[1]
        recorded = src_meta.get("ee_train_poses", {})
        want = {
            "seed": seed,
            "n": n,
            "lbfgs_steps": steps,
            "activation": kw_s["activation"],
            "omega": float(kw_s["omega"]),
        }
        got = {
            "seed": recorded.get("seed"),
            "n": info_s.get("num_train"),
            "lbfgs_steps": info_s.get("lbfgs_steps"),
            "activation": info_s.get("activation"),
            "omega": info_s.get("omega"),
        }
        if got != want:
            raise ValueError(
                f"{scratch_from}/ee_head_scratch was trained with {got}, not {want}: pass the "
                "same --ee-poses, --seed, --ee-steps, --scratch-activation and --scratch-omega, "
                "or train it here"
            )
        info_s = {**info_s, "loaded_from": str(scratch_from)}
        t_s = src_meta.get("scratch_train_s")  # its training time, where it was trained
    t0 = time.perf_counter()
    head, info = E.train_head(features_fn, q, ee, steps=steps, seed=seed, **kw_k)
    t_k = time.perf_counter() - t0
    if scratch_from is None:
        scratch, info_s = E.train_head(E.raw_features, q, ee, steps=steps, seed=seed, **kw_s)
        t_s = time.perf_counter() - t0 - t_k
    rep = {
        "ee_train_poses": {"sampler": "vsm_jax.robot.sample_qpos", "seed": seed, "n": n},
        "ee_test_poses": {"seed": seed, "n": n_test, "rows": f"{n}..{n + n_test - 1}"},
        "train_s": t_k,
        "scratch_train_s": t_s,
        **info,
        "scratch": info_s,
    }
    return head, scratch, rep


def train_approach_head(robot, features_fn, n, steps, seed, kw, n_test=2000):
    """The approach head: the point `oracle.APPROACH_LENGTH` in front of the end-effector
    site along its x axis, on the frozen features (MuJoCo's kinematics as the target, like
    the end-effector head). Returns (head, report with its held-out error)."""
    q, y = E.approach_dataset(robot, n + n_test, seed=seed + 1, length=oracle.APPROACH_LENGTH)
    t0 = time.perf_counter()
    head, info = E.train_head(features_fn, q[:n], y[:n], steps=steps, seed=seed, **kw)
    err = E.head_errors(head, features_fn, q[n:], y[n:])
    return head, {
        **info,
        "train_s": time.perf_counter() - t0,
        "features": "kinematic",
        "approach_length_m": oracle.APPROACH_LENGTH,
        "ee_train_poses": {"sampler": "vsm_jax.robot.sample_qpos", "seed": seed + 1, "n": n},
        "test_error_cm": float(err.mean() * 100),
        "test_error_median_cm": float(np.median(err) * 100),
        "num_test": int(n_test),
    }


def _head_dir(model: SelfModel, ee_head: str | None, train: bool) -> Path | None:
    if ee_head:
        return Path(ee_head)
    if model.checkpoint is None and not train:  # the pretrained model: its shipped heads
        return SHIPPED_HEADS if (SHIPPED_HEADS / E.HEAD_FILES[0]).is_file() else None
    return None


def load_heads(
    model: SelfModel,
    cfg: PlanConfig,
    out: Path | None,
    ee_head: str | None = None,
    train: bool = False,
    scratch_from: str | None = None,
    log=print,
    plot: bool = True,
) -> Heads:
    """The end-effector head (and the approach head, the from-scratch baseline): exact
    kinematics on the exact SDF; otherwise heads on the frozen kinematic features, loaded
    from `ee_head`, else the ones shipped with the pretrained model, else trained here for
    this robot (saved into `out`). Scored on held-out poses against MuJoCo."""
    robot = model.robot
    if model.features_fn is None:
        return Heads(
            oracle.make_exact_ee_fn(robot),
            oracle.make_exact_approach_fn(robot),
            None,
            {"ee_source": "exact forward kinematics"},
        )
    feats = model.features_fn
    kw_k = dict(activation=cfg.ee_activation, omega=cfg.ee_omega)
    kw_s = dict(activation=cfg.scratch_activation, omega=cfg.scratch_omega)
    src = _head_dir(model, ee_head, train)
    if scratch_from and src is not None:
        raise ValueError("--scratch-from applies when heads are trained here (--train-ee-head)")
    scratch = None
    if src is not None:
        head, meta = E.load_head(src)
        if (src / "ee_head_scratch.npz").is_file():
            scratch = E.load_head(src, "ee_head_scratch")[0]
        rep = {**meta, "ee_source": f"loaded from {src}"}
        tp = meta.get("ee_train_poses", {})
        n, seed = int(tp.get("n", cfg.ee_poses)), int(tp.get("seed", cfg.seed + 7))
        poses = ee_head_poses(robot, n, cfg.ee_test_poses, seed)
    else:
        n, seed = cfg.ee_poses, cfg.seed + 7
        poses = ee_head_poses(robot, n, cfg.ee_test_poses, seed)
        log(f"training the end-effector heads on {n} poses ({cfg.ee_steps} L-BFGS steps)")
        head, scratch, rep = train_ee_heads(
            robot,
            feats,
            n,
            cfg.ee_steps,
            seed,
            kw_k,
            kw_s,
            cfg.ee_test_poses,
            Path(scratch_from) if scratch_from else None,
            poses,
        )
        rep = {"ee_source": "head on frozen kinematic features, trained here", **rep}
        if out is not None:
            E.save_head(out / "ee_head", head, {"features": "kinematic", **rep})
            E.save_head(
                out / "ee_head", scratch, {"features": "raw", **rep["scratch"]}, "ee_head_scratch"
            )
    approach = None
    if cfg.approach:
        if src is not None and (src / f"{APPROACH_HEAD}.npz").is_file():
            approach, meta_a = E.load_head(src, APPROACH_HEAD)
            rep["approach_head"] = {**meta_a, "source": f"loaded from {src}"}
        else:
            log(f"training the approach head on {n} poses ({cfg.ee_steps} L-BFGS steps)")
            approach, rep_a = train_approach_head(
                robot, feats, n, cfg.ee_steps, seed, kw_k, cfg.ee_test_poses
            )
            rep["approach_head"] = {**rep_a, "source": "trained here"}
            if out is not None:
                E.save_head(out / "ee_head", approach, rep_a, APPROACH_HEAD)
    q, _, qt, et = poses
    err = E.head_errors(head, feats, qt, et)
    rep.update(
        test_error_cm=float(err.mean() * 100),
        test_error_median_cm=float(np.median(err) * 100),
        test_error_p95_cm=float(np.percentile(err, 95) * 100),
        num_test=len(qt),
    )
    errors = {"self-model features K(a)": err}
    msg = f"end-effector head ({rep['ee_source']}): test error {rep['test_error_cm']:.2f} cm"
    if scratch is not None:
        err_s = E.head_errors(scratch, E.raw_features, qt, et)
        errors["from scratch (raw angles)"] = err_s
        rep.update(
            scratch_test_error_cm=float(err_s.mean() * 100),
            scratch_test_error_median_cm=float(np.median(err_s) * 100),
            scratch_test_error_p95_cm=float(np.percentile(err_s, 95) * 100),
        )
        msg += f" (from scratch {rep['scratch_test_error_cm']:.2f} cm)"
    if plot and out is not None:
        E.plot_generalisation(out / "ee_head_generalisation.png", q, qt, errors)
    log(msg + f" on {len(qt)} held-out poses")
    return Heads(
        E.head_ee_fn(head, feats),
        None if approach is None else E.head_ee_fn(approach, feats),
        None if scratch is None else E.head_ee_fn(scratch, E.raw_features),
        rep,
    )


# --------------------------------------------------------------------------- Tasks 1 and 2


def touch_solver(task: str, model: SelfModel, heads: Heads | None, cfg: PlanConfig, ee_fn=None):
    """The pure solve(key, (centre, radius)) -> ik.Solution of Task 1 ("touch-any") or
    Task 2 ("touch-ee"; also Task 3's goals), as `cfg` says; `ee_fn` replaces the heads'
    end effector (the from-scratch baseline)."""
    robot, sdf = model.robot, model.sdf_fn
    home = T.home_qpos(robot)
    gap = C.sphere_gap(sdf, cfg.cap_points, sphere_points=cfg.sphere_points)
    rank = None
    if task == "touch-any":
        if cfg.objective == "contact":
            objective = C.contact_objective(gap, cfg.standoff, cfg.w_pen)
            if cfg.consistency > 0:
                rank = C.consistency_rank(objective, sdf, gap, cfg.consistency)
        elif cfg.objective == "metric":
            objective = ik.metric_objective(sdf)
        else:
            objective = ik.paper_objective(sdf, cfg.sphere_points_paper)
        score = C.field_screen(sdf)
        report_gap = gap if cfg.objective == "contact" else ik.body_gap(sdf)
    else:
        ee = ee_fn or heads.ee_fn
        if cfg.objective == "contact":
            # the same approach head for the from-scratch baseline: only the position differs
            appr = heads.approach_fn if cfg.approach else None
            objective = C.ee_contact_objective(gap, ee, appr, cfg.standoff, cfg.w_pen)
        else:
            objective = ik.ee_objective(sdf, ee)
        bank_ee = None
        report_gap = ik.ee_gap(ee)
        score = None
    init_fn = None
    if cfg.init == "screened":
        bank = sample_qpos(robot, cfg.bank, seed=cfg.seed + 4242)
        if score is None:
            bank_ee = jax.jit(jax.vmap(ee))(jnp.asarray(bank))
            score = C.ee_screen(bank_ee)
        init_fn = C.screened_init(bank, score, home)
    return ik.make_touch_solver(
        objective,
        robot.lower,
        robot.upper,
        cfg.inits,
        cfg.iters,
        cfg.lr,
        gap_fn=report_gap,
        init_qpos=home,
        init_fn=init_fn,
        rank_fn=rank,
    )


def solve_all(solve, centres, radius: float, seed: int) -> tuple[list, float, float]:
    """All targets in one vmapped, jitted call (compiled first, timed apart). Returns
    (solutions as (qpos, predicted gap) per target, compile seconds, seconds for all)."""
    many = jax.jit(jax.vmap(lambda k, c: solve(k, (c, jnp.float32(radius)))[:3]))
    keys = jax.random.split(jax.random.PRNGKey(seed), len(centres))
    c = jnp.asarray(centres, jnp.float32)
    t0 = time.perf_counter()
    jax.block_until_ready(many(keys, c))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    q, _, gap = jax.block_until_ready(many(keys, c))
    run_s = time.perf_counter() - t0
    return list(zip(np.asarray(q), np.asarray(gap))), compile_s, run_s


def point_summary(values, tol=T.TOUCH_TOL) -> dict:
    v = np.asarray(values, np.float64)
    return {
        "median_m": float(np.median(v)),
        "mean_m": float(np.mean(v)),
        "median_abs_m": float(np.median(np.abs(v))),
        "touch_rate": float(np.mean(v <= tol)),  # gap at most 5 mm (penetration counts)
        "contact_rate": float(np.mean(np.abs(v) <= tol)),  # within 5 mm of the surface
    }


def judge_touch(robot: Robot, task: str, qs, centres, radius: float) -> tuple[list, dict]:
    """MuJoCo's verdict on touch answers: per target the point-based distance (the body for
    Task 1, the end-effector site for Task 2) and the physical contact of `contact_measure`;
    with their summaries."""
    link = "any" if task == "touch-any" else "ee"
    links = T.robot_links(robot)
    rows = []
    for q, c in zip(qs, centres):
        m = T.contact_measure(robot, q, c, radius, link, links)
        row = {
            "true_body_distance": T.true_sphere_distance(robot, q, c, radius),
            "contact": m,
        }
        if task != "touch-any":
            row["true_ee_distance"] = T.true_ee_distance(robot, q, c, radius)
        row["true_distance"] = row[
            "true_body_distance" if task == "touch-any" else "true_ee_distance"
        ]
        rows.append(row)
    return rows, {
        "point": point_summary([r["true_distance"] for r in rows]),
        "contact": T.contact_summary([r["contact"] for r in rows]),
    }


def run_touch(task, model, heads, cfg, centres, log=print) -> dict:
    """Task 1 or 2 on every target (one vmapped call), judged in MuJoCo, with the baselines
    (home pose, random poses, for Task 2 the from-scratch head)."""
    robot, r = model.robot, float(cfg.radius)
    solve = touch_solver(task, model, heads, cfg)
    sols, compile_s, run_s = solve_all(solve, centres, r, cfg.seed)
    qs = [q for q, _ in sols]
    rows, summ = judge_touch(robot, task, qs, centres, r)
    tasks = [
        {"target": c.tolist(), "qpos": q.tolist(), "predicted_distance": float(g), **row}
        for c, (q, g), row in zip(centres, sols, rows)
    ]
    home = T.home_qpos(robot)
    rand_q = sample_qpos(robot, len(centres), np.random.default_rng(cfg.seed + 99))
    summary = {
        "num_tasks": len(tasks),
        "true_distance": summ["point"],
        "contact": summ["contact"],
        "all_targets_s": run_s,
        "time_s_mean": run_s / len(tasks),
        "compile_s": compile_s,
        "baseline_home": judge_touch(robot, task, [home] * len(centres), centres, r)[1],
        "baseline_random": judge_touch(robot, task, rand_q, centres, r)[1],
    }
    if (
        task == "touch-ee"
        and heads is not None
        and heads.scratch_fn is not None
        and cfg.scratch_baseline
    ):
        solve_s = touch_solver(task, model, heads, cfg, ee_fn=heads.scratch_fn)
        sols_s, _, _ = solve_all(solve_s, centres, r, cfg.seed)
        summary["baseline_scratch_head"] = judge_touch(
            robot, task, [q for q, _ in sols_s], centres, r
        )[1]
    return {"tasks": tasks, "summary": summary}


# --------------------------------------------------------------------------- Task 3


class AvoidPlanner:
    """Task 3 for one robot, obstacle and self-model: per target, the Task 2 goal (clear
    candidates), then a certified path from home: the straight edge to a goal, else the
    batched trajectories (`planner="trajopt"`, OMPL's RRT* as the fallback), or RRT* itself
    (`planner="rrt"`, the baseline). Every returned path is certified edge by edge by the
    checker (conservative advancement) before it is returned; `verify` replays it in MuJoCo."""

    def __init__(self, model: SelfModel, heads: Heads, cube: T.Cube, cfg: PlanConfig, log=print):
        self.robot, self.cube, self.cfg = model.robot, cube, cfg
        self.home = T.home_qpos(model.robot)
        self.checker, self.report = rrt.build_checker(
            model.robot, model.sdf_fn, cube, cfg.tau, n_tune=cfg.tune_poses, seed=cfg.seed + 1000
        )
        chk = self.checker
        log(
            f"collision threshold tau = {chk.tau * 1000:.1f} mm along edges "
            f"({'given' if cfg.tau is not None else 'tuned on held-out poses in MuJoCo'}), "
            f"states need {chk.state_threshold * 1000:.1f} mm"
        )
        if not chk.state_valid(self.home):
            raise ValueError(
                "the home pose collides with the obstacle according to the self-model "
                f"(obstacle {cube.to_json()})"
            )
        solve = touch_solver("touch-ee", model, heads, cfg)
        self._goal = jax.jit(lambda k, c: solve(k, (c, jnp.float32(cfg.radius)))[3:])
        opt_sdf = model.sdf_fn
        if cfg.fast_field and model.params is not None:
            opt_sdf = functools.partial(
                query_sdf, model.params, matmul_dtype="bfloat16", sine="fast"
            )
        dist = trajopt.make_obstacle_distances(
            opt_sdf, cube, cfg.clearance_grid, cfg.trace_steps, cfg.obstacle_k
        )
        self._trajopt = jax.jit(
            trajopt.make_trajopt(
                dist,
                chk.lever,
                model.robot.lower,
                model.robot.upper,
                chk.tau,
                chk.margin,
                cfg.trajopt_config(),
                trajopt.make_fast_clearance(opt_sdf, cube, cfg.score_grid, 0),
            )
        )
        self.report.update(obstacle=cube.to_json(), max_goals=cfg.goals)

    def compile(self, centre) -> float:
        """Compiles every jitted step on one target (returns seconds)."""
        t0 = time.perf_counter()
        cands, _ = jax.block_until_ready(self._goal(jax.random.PRNGKey(0), jnp.asarray(centre)))
        self.checker.clearance(np.asarray(cands))
        goals = trajopt.pad_goals(np.asarray(cands[:1]), self.cfg.goals)
        self.checker.edges_valid(np.repeat(self.home[None], len(goals), 0), goals)
        res = jax.block_until_ready(self._trajopt(jax.random.PRNGKey(0), self.home, goals))
        self.checker.paths_valid(np.asarray(res.paths)[: self.cfg.certify])
        return time.perf_counter() - t0

    def goals(self, centre, key) -> tuple[np.ndarray, float]:
        """(goal states (G, J), seconds): the Task 2 candidates the self-model deems clear of
        the obstacle, best objective first."""
        t0 = time.perf_counter()
        cands, objs = self._goal(key, jnp.asarray(centre, jnp.float32))
        cands, objs = np.asarray(cands), np.asarray(objs)
        clear = self.checker.clearance(cands)
        g = rrt.select_goals(
            cands,
            objs,
            clear,
            self.checker.state_threshold,
            max_goals=self.cfg.goals,
            order="objective",
        )
        return g, time.perf_counter() - t0

    def plan(self, goals, key, planner: str | None = None, seed: int = 0) -> dict:
        """A certified path from home to one of `goals`; planner "trajopt" or "rrt"."""
        planner = planner or self.cfg.planner
        chk, home = self.checker, self.home
        t0 = time.perf_counter()
        out = {"path": None, "found": False, "planner": None, "goal_index": None}
        if len(goals) == 0:
            return {**out, "plan_s": time.perf_counter() - t0}
        if planner == "rrt":
            p = rrt.plan_rrt(
                chk,
                self.robot.lower,
                self.robot.upper,
                home,
                goals,
                self.cfg.rrt_time_limit,
                seed=seed,
            )
            return {
                "path": p["path"] if p["solved"] else None,
                "found": bool(p["solved"]),
                "planner": p["planner"],
                "goal_index": p["goal_index"],
                "plan_s": time.perf_counter() - t0,
            }
        padded = trajopt.pad_goals(goals, self.cfg.goals)
        straight = chk.edges_valid(np.repeat(home[None], len(padded), 0), padded)
        if straight.any():
            gi = int(np.argmax(straight))
            path = np.stack([home, padded[gi]])
            return {
                **out,
                "path": path,
                "found": True,
                "planner": "straight edge",
                "goal_index": gi,
                "plan_s": time.perf_counter() - t0,
            }
        res = self._trajopt(key, home, padded)
        steps = int(res.steps)
        order = np.asarray(res.order)[: self.cfg.certify]
        paths = np.asarray(res.paths)[order]
        ok = chk.paths_valid(paths)
        if ok.any():
            best = int(order[int(np.argmax(ok))])
            return {
                **out,
                "path": np.asarray(res.paths[best]),
                "found": True,
                "planner": "trajopt",
                "goal_index": best // (1 + self.cfg.via_seeds),
                "trajopt_steps": steps,
                "plan_s": time.perf_counter() - t0,
            }
        if not self.cfg.fallback:
            return {**out, "trajopt_steps": steps, "plan_s": time.perf_counter() - t0}
        left = max(self.cfg.rrt_time_limit - (time.perf_counter() - t0), 0.05)
        p = rrt.plan_rrt(chk, self.robot.lower, self.robot.upper, home, goals, left, seed=seed)
        return {
            "path": p["path"] if p["solved"] else None,
            "found": bool(p["solved"]),
            "planner": None if not p["solved"] else f"fallback {p['planner']}",
            "goal_index": p["goal_index"],
            "trajopt_steps": steps,
            "plan_s": time.perf_counter() - t0,
        }

    def verify(self, plan: dict, centre) -> dict:
        """MuJoCo's replay of a found path (0.5 degree steps): collision-free or not, the
        closest approach to the cube, and the contact of the final pose with the sphere."""
        if not plan["found"]:
            return {"collision_free": False, "min_true_clearance": None}
        v = T.verify_trajectory(self.robot, plan["path"], self.cube)
        end = np.asarray(plan["path"][-1])
        return {
            "collision_free": bool(v["collision_free"]),
            "min_true_clearance": v["min_clearance"],
            "true_ee_distance": T.true_ee_distance(self.robot, end, centre, self.cfg.radius),
            "contact": T.contact_measure(self.robot, end, centre, self.cfg.radius, "ee"),
        }


def avoid_summary(rows: list[dict]) -> dict:
    """Found / collision-free counts and per-plan times (the goal included) of one planner."""
    found = [r for r in rows if r["found"]]
    times = np.array([r["time_s"] for r in rows])
    by = {}
    for r in rows:
        by[str(r["planner"])] = by.get(str(r["planner"]), 0) + 1
    contact = [r["contact"] for r in found if "contact" in r]
    return {
        "num_plans": len(rows),
        "plans_found": len(found),
        "collision_free": int(sum(r["collision_free"] for r in found)),
        "collision_free_rate": (
            float(np.mean([r["collision_free"] for r in found])) if found else None
        ),
        "time_s_median": float(np.median(times)),
        "time_s_p95": float(np.percentile(times, 95)),
        "time_s_mean": float(np.mean(times)),
        "time_s_max": float(np.max(times)),
        "goal_s_median": float(np.median([r["goal_s"] for r in rows])),
        "planners": by,
        "contact": T.contact_summary(contact) if contact else None,
        "true_ee_distance_median_m": (
            float(np.median([r["true_ee_distance"] for r in found])) if found else None
        ),
    }


def run_avoid(model, heads, cfg, centres, cube, planners=None, log=print) -> dict:
    """Task 3 on every target with each planner in `planners` (default: cfg.planner), the
    Task 2 goal shared (computed and timed once per target, counted in each plan's time)."""
    planners = tuple(planners or (cfg.planner,))
    ap = AvoidPlanner(model, heads, cube, cfg, log)
    compile_s = ap.compile(centres[0])
    rows = {p: [] for p in planners}
    key = jax.random.PRNGKey(cfg.seed + 5)
    for i, c in enumerate(centres):
        k = jax.random.fold_in(key, i)
        goals, goal_s = ap.goals(c, k)
        for p in planners:
            plan = ap.plan(goals, k, p, seed=cfg.seed + i)
            ver = ap.verify(plan, c)
            rows[p].append(
                {
                    "target": np.asarray(c).tolist(),
                    "trajectory": None
                    if plan["path"] is None
                    else np.asarray(plan["path"]).tolist(),
                    "found": plan["found"],
                    "planner": plan["planner"],
                    "num_goals": int(len(goals)),
                    "goal_s": goal_s,
                    "plan_s": plan["plan_s"],
                    "time_s": goal_s + plan["plan_s"],
                    "trajopt_steps": plan.get("trajopt_steps"),
                    **ver,
                }
            )
        msg = ", ".join(
            f"{p} {'found' if rows[p][-1]['found'] else 'none'} "
            f"({rows[p][-1]['planner']}, {rows[p][-1]['time_s'] * 1000:.0f} ms"
            f"{', collides in MuJoCo' if rows[p][-1]['found'] and not rows[p][-1]['collision_free'] else ''})"
            for p in planners
        )
        log(f"  target {i}: {len(goals)} goals; {msg}")
    return {
        "checker": ap.report,
        "compile_s": compile_s,
        "planners": {p: {"summary": avoid_summary(rows[p]), "tasks": rows[p]} for p in planners},
    }


# --------------------------------------------------------------------------- figures


def render_solution(robot, q, centre, radius, path, cube=None, title="", box=None):
    """A matplotlib 3D view of the posed robot's primitives, the sphere and the cube."""
    # matplotlib and trimesh only for figures: kept off the planners' import path
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    lo, hi = (np.asarray(b) for b in (robot.scene_box if box is None else box))
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    for m in posed_geom_meshes(robot, q):
        ax.add_collection3d(
            Poly3DCollection(m.triangles, facecolor=(0.3, 0.3, 0.35, 0.6), linewidth=0)
        )
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    ax.plot_surface(
        centre[0] + radius * np.cos(u) * np.sin(v),
        centre[1] + radius * np.sin(u) * np.sin(v),
        centre[2] + radius * np.cos(v),
        color="tab:red",
    )
    if cube is not None:
        import trimesh

        b = trimesh.creation.box(extents=[2 * cube.half_size] * 3)
        b.apply_translation(cube.center)
        ax.add_collection3d(
            Poly3DCollection(b.triangles, facecolor=(0.2, 0.5, 0.9, 0.25), linewidth=0)
        )
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]))
    ax.set(xlabel="x", ylabel="y", zlabel="z")
    ax.set_box_aspect(tuple(hi - lo))
    ax.set_title(title, fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- one task


def run_task(
    task: str,
    model: SelfModel,
    cfg: PlanConfig,
    out,
    targets=None,
    ee_head: str | None = None,
    train_ee_head: bool = False,
    scratch_from: str | None = None,
    log=print,
) -> dict:
    """One task on the targets (a (n, 3) array, or None for `cfg.num_targets` seeded ones):
    writes OUT/results.json and PNGs of a few solutions; returns the results."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}; got {task!r}")
    out = Path(out)
    robot = model.robot
    cube = T.workspace_cube(robot) if task == "avoid" else None
    if targets is not None:
        centres = check_targets(robot, targets, cfg.radius, model.scene_box)
    else:
        centres = seeded_targets(robot, cfg, cube, model.scene_box)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "task": task,
        "sdf_source": model.source,
        "robot": robot.path,
        "joint_names": list(robot.joint_names),
        "radius_m": float(cfg.radius),
        "scene_box": model.scene_box,
        "obstacle": cube.to_json() if cube else None,
        "config": dataclasses.asdict(cfg),
    }
    heads = None
    if task != "touch-any":
        heads = load_heads(model, cfg, out, ee_head, train_ee_head, scratch_from, log)
        result["ee_head"] = heads.report
    if task == "avoid":
        rep = run_avoid(model, heads, cfg, centres, cube, log=log)
        result.update(collision_checker=rep["checker"], compile_s=rep["compile_s"])
        block = rep["planners"][cfg.planner]
        result["tasks"], result["summary"] = block["tasks"], block["summary"]
    else:
        rep = run_touch(task, model, heads, cfg, centres, log)
        result["tasks"], result["summary"] = rep["tasks"], rep["summary"]
    (out / "results.json").write_text(json.dumps(result, indent=1))
    print_table(result, log)
    for i, t in enumerate(result["tasks"][: cfg.num_pngs]):
        q = t["trajectory"][-1] if t.get("trajectory") else t.get("qpos")
        if q is None:
            continue
        d = t.get("contact", {}).get("link_distance")
        render_solution(
            robot,
            np.asarray(q),
            np.asarray(t["target"]),
            cfg.radius,
            out / f"solution_{i}.png",
            cube,
            f"{task} #{i}"
            + (f": {t['contact']['link']} at {1000 * d:.1f} mm" if d is not None else ""),
            model.scene_box,
        )
    log(f"wrote {out / 'results.json'}")
    return result


def print_table(result: dict, log=print) -> None:
    s = result["summary"]
    if result["task"] == "avoid":
        log(
            f"\navoid: {s['plans_found']}/{s['num_plans']} plans found, "
            f"{s['collision_free']} collision-free in MuJoCo; per plan (goal included) "
            f"median {1000 * s['time_s_median']:.0f} ms, p95 {1000 * s['time_s_p95']:.0f} ms; "
            f"planners {s['planners']}"
        )
        if s.get("contact"):
            c = s["contact"]
            log(
                f"end pose contact (MuJoCo): {100 * c['contact_rate']:.0f}% within "
                f"+-{1000 * c['contact_tolerance_m']:.0f} mm, |gap| median "
                f"{1000 * c['link_abs_distance_median_m']:.2f} mm"
            )
        return
    rows = [("ours (" + result["sdf_source"] + ")", s["true_distance"], s["contact"])]
    rows += [
        ("home pose", s["baseline_home"]["point"], s["baseline_home"]["contact"]),
        ("random joint angles", s["baseline_random"]["point"], s["baseline_random"]["contact"]),
    ]
    if "baseline_scratch_head" in s:
        b = s["baseline_scratch_head"]
        rows.append(("from-scratch EE head", b["point"], b["contact"]))
    point = "body" if result["task"] == "touch-any" else "EE site"
    log(
        f"\n{result['task']}: {s['num_tasks']} targets, radius {result['radius_m'] * 100:.0f} cm;"
        f" point = {point} distance, contact = the touching link within +-3 mm, no other part"
        " in by > 1 mm (MuJoCo)"
    )
    log(
        f"{'method':<30}{'point med (mm)':>15}{'<=5 mm':>8}{'link |d| med':>13}"
        f"{'p90':>7}{'others in p90':>14}{'contact':>9}"
    )
    for name, p, c in rows:
        log(
            f"{name:<30}{1000 * p['median_m']:>15.2f}{100 * p['touch_rate']:>7.0f}%"
            f"{1000 * c['link_abs_distance_median_m']:>13.2f}{1000 * c['link_abs_distance_p90_m']:>7.2f}"
            f"{1000 * c['others_penetration_p90_m']:>14.2f}{100 * c['contact_rate']:>8.0f}%"
        )
    log(
        f"time per task {s['time_s_mean'] * 1000:.1f} ms ({s['num_tasks']} targets in one call "
        f"of {s['all_targets_s']:.2f} s; compile {s['compile_s']:.1f} s apart)"
    )
