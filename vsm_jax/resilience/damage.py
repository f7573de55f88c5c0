"""Resilience: damage scenarios, and detecting, identifying and recovering from them with
the self-model.

- Scenarios: `BrokenMotor(joint, angle_rad)` (one joint stays at one angle whatever is
  commanded) and `ExtendedLink()` (a 10 cm stick on the end effector: a topology change).
  `observe(scenario, commands)` renders what the cameras see of the changed body.
- Detect: the model's prediction error on observations at the COMMANDED angles, against a
  threshold calibrated on intact held-out poses (`calibrate`, `detect`).
- Identify: for one observed cloud, a batched random search over joint angles with shrinking
  refinement boxes for the angles that best explain it (`identify_pose`); over a few
  observations, `diagnose` tells a stuck joint (inferred angle fixed while commanded angles
  move) from a topology change (inferred angles follow the commands, error stays high).
- Recover: fine-tune the self-model on new observations of the changed body (`recover`):
  from the pretrained model, or for a broken motor from its repair `clamp_params`; targets
  focused on where the observations disagree with the starting model, a truncated
  distillation towards it at random poses, optional frozen layers, and a validation split
  of the new observations that selects and stops (the held-out changed poses are only logged).

A "model" is either self-model params (a dict from `load_checkpoint`) or any pure SDF
`sdf(x f32[3], a f32[J]) -> f32[]` (e.g. `robot.make_gt_sdf`, the oracle of the tests).
The cores are pure JAX; jit happens here at the entry points, cached per model kind and
config so repeated calls do not recompile.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.losses import LossConfig, sdf_loss_terms
from vsm_jax.core.model import PAPER_SCENE_BOX, kinematic_features, sdf_from_features
from vsm_jax.data import pipeline as data
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt

KINDS = ("broken-motor", "topology-change", "none")

# --------------------------------------------------------------------------- scenarios


@functools.cache
def scene_robot(scene: str) -> R.Robot:
    """One loaded Robot per scene name (cached: MJX/JIT caches are keyed on it)."""
    return R.load_robot(scene)


@dataclasses.dataclass(frozen=True)
class Intact:
    """The undamaged robot (the control)."""

    kind: ClassVar[str] = "none"
    scene: ClassVar[str] = "widowx200"

    def validate(self, robot: R.Robot) -> None:
        pass

    def actual(self, robot: R.Robot, commands) -> np.ndarray:
        return R.check_qpos(robot, commands, "commands")


@dataclasses.dataclass(frozen=True)
class BrokenMotor:
    """Joint `joint` stays at `angle_rad` whatever is commanded (the paper: 90 degrees)."""

    joint: str
    angle_rad: float
    kind: ClassVar[str] = "broken-motor"
    scene: ClassVar[str] = "widowx200"

    def validate(self, robot: R.Robot) -> int:
        if self.joint not in robot.joint_names:
            raise ValueError(
                f"unknown joint {self.joint!r}; the moved joints are {robot.joint_names}"
            )
        j = robot.joint_names.index(self.joint)
        a = float(self.angle_rad)
        if not math.isfinite(a) or not (robot.lower[j] - 1e-6 <= a <= robot.upper[j] + 1e-6):
            raise ValueError(
                f"stuck angle {a:.4f} rad ({math.degrees(a):.1f} deg) of {self.joint!r} is outside its "
                f"limits [{math.degrees(robot.lower[j]):.1f}, {math.degrees(robot.upper[j]):.1f}] deg"
            )
        return j

    def actual(self, robot: R.Robot, commands) -> np.ndarray:
        j = self.validate(robot)
        q = R.check_qpos(robot, commands, "commands").copy()
        q[..., j] = self.angle_rad
        return q


@dataclasses.dataclass(frozen=True)
class ExtendedLink:
    """The arm with a 10 cm stick on the end-effector link (assets/.../robot_extended.xml)."""

    kind: ClassVar[str] = "topology-change"
    scene: ClassVar[str] = "widowx200_extended"

    def validate(self, robot: R.Robot) -> None:
        pass

    def actual(self, robot: R.Robot, commands) -> np.ndarray:
        return R.check_qpos(robot, commands, "commands")


Scenario = Intact | BrokenMotor | ExtendedLink


def make_scenario(name: str, joint: str | None = None, angle_deg: float | None = None) -> Scenario:
    """Scenario from its command-line name ("intact", "broken-motor", "extended-link")."""
    if name == "broken-motor":
        if joint is None or angle_deg is None:
            raise ValueError("broken-motor needs a joint name and a stuck angle")
        s = BrokenMotor(joint, math.radians(angle_deg))
        s.validate(scene_robot(s.scene))
        return s
    if name == "extended-link":
        return ExtendedLink()
    if name == "intact":
        return Intact()
    raise ValueError(f"unknown scenario {name!r}; choose broken-motor, extended-link or intact")


@dataclasses.dataclass
class Observation:
    """What the robot knows after moving: its commands and the fused depth clouds."""

    commands: np.ndarray  # (n, J) radians, what was commanded
    actual: np.ndarray  # (n, J) radians, where the joints really were (simulation truth)
    points: np.ndarray  # (n, P, 3) metres, base frame
    normals: np.ndarray  # (n, P, 3)
    off_points: np.ndarray | None  # (n, M, 3) observed free-space samples
    off_sdf: np.ndarray | None  # (n, M) their observation-derived signed distances
    scene: str
    method: str  # "cameras" (five-camera pipeline) or "exact" (exact-geometry sampling)

    def __len__(self) -> int:
        return len(self.commands)

    def take(self, idx) -> Observation:
        sel = lambda a: None if a is None else a[idx]  # noqa: E731
        return dataclasses.replace(
            self,
            commands=self.commands[idx],
            actual=self.actual[idx],
            points=self.points[idx],
            normals=self.normals[idx],
            off_points=sel(self.off_points),
            off_sdf=sel(self.off_sdf),
        )


def _render_cameras(
    robot: R.Robot, q: np.ndarray, n_points: int, n_off: int, seed: int, **render_kw
):
    # the dataset's own five-camera pipeline
    obs = data.render_observation(
        robot, q, points=n_points, off_points=n_off, seed=seed, return_depth=False, **render_kw
    )
    return obs["points"], obs["normals"], obs.get("off_points"), obs.get("off_sdf")


def _render_exact(robot: R.Robot, q: np.ndarray, n_points: int, n_off: int, seed: int):
    """Exact-geometry stand-in for the cameras (tests, and before the pipeline exists): the
    true outer surface, its normals from the exact SDF, and near + uniform free samples."""
    gt = R.make_gt_sdf(robot)
    grad = _cached_grad(robot, gt)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(PAPER_SCENE_BOX[0]), np.asarray(PAPER_SCENE_BOX[1])
    pts, nrm, offp, offd = [], [], [], []
    for i, qi in enumerate(q):
        p, _ = R.sample_surface(robot, qi, n_points, seed=seed + 7919 * i)
        g = np.asarray(grad(jnp.asarray(p), jnp.asarray(qi)))
        pts.append(p)
        nrm.append(g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-9))
        near = p[rng.integers(0, n_points, n_off // 2)] + rng.normal(size=(n_off // 2, 3)) * 0.03
        uni = lo + rng.random((n_off - n_off // 2, 3)) * (hi - lo)
        o = np.concatenate([near, uni]).astype(np.float32)
        offp.append(o)
        offd.append(R.gt_sdf_numpy(robot, o, qi))
    return (
        np.stack(pts),
        np.stack(nrm).astype(np.float32),
        np.stack(offp),
        np.stack(offd).astype(np.float32),
    )


_GRAD_CACHE: dict = {}


def _cached_grad(robot, gt):
    if id(robot) not in _GRAD_CACHE:
        _GRAD_CACHE[id(robot)] = (robot, jax.jit(jax.vmap(jax.grad(gt), in_axes=(0, None))))
    return _GRAD_CACHE[id(robot)][1]


def cameras_available() -> bool:
    return hasattr(data, "render_observation")


def observe(
    scenario: Scenario,
    commands,
    n_points: int = 2048,
    n_off: int = 2048,
    method: str = "auto",
    seed: int = 0,
    **render_kw,
) -> Observation:
    """Commands the (possibly damaged) robot and observes it. A broken motor renders the body
    at the ACTUAL angles (the stuck joint at its stuck angle); the extended link renders the
    extended scene at the commanded angles. `method`: "cameras" (the dataset's five-camera
    pipeline; `render_kw` such as width, height, noise go to `data.render_observation`), "exact"
    (exact-geometry surface samples) or "auto" (cameras when available)."""
    robot = scene_robot(scenario.scene)
    scenario.validate(robot)
    commands = R.check_qpos(robot, np.atleast_2d(np.asarray(commands, np.float32)), "commands")
    actual = scenario.actual(robot, commands)
    if method == "auto":
        method = "cameras" if cameras_available() else "exact"
    if method == "cameras":
        pts, nrm, offp, offd = _render_cameras(robot, actual, n_points, n_off, seed, **render_kw)
    elif method == "exact":
        pts, nrm, offp, offd = _render_exact(robot, actual, n_points, n_off, seed)
    else:
        raise ValueError(f"method must be 'auto', 'cameras' or 'exact'; got {method!r}")
    asf = lambda a: None if a is None else np.asarray(a, np.float32)  # noqa: E731
    return Observation(
        commands, actual, asf(pts), asf(nrm), asf(offp), asf(offd), scenario.scene, method
    )


# --------------------------------------------------------------------------- the model, two-stage


def _stages(model, matmul_dtype: str | None = None):
    """(encode(p, a), decode(p, x, k), p, cache key): the model as pose features then points,
    so a batch of candidate poses runs the (costly) pose stage once per candidate."""
    if isinstance(model, dict) and "net" in model:
        return (
            lambda p, a: kinematic_features(p, a, matmul_dtype),
            lambda p, x, k: sdf_from_features(p, x, k, matmul_dtype),
            model,
            ("params", matmul_dtype),
        )
    if callable(model):
        return (lambda p, a: a), (lambda p, x, k: model(x, k)), None, ("fn", id(model))
    raise ValueError("model must be self-model params (a dict with 'net') or a function sdf(x, a)")


def _check_cloud(points, name="points") -> np.ndarray:
    p = np.asarray(points, np.float32)
    if p.ndim != 2 or p.shape[-1] != 3:
        raise ValueError(f"{name} must be one point cloud of shape (P, 3) in metres; got {p.shape}")
    if len(p) == 0:
        raise ValueError(
            f"{name} is empty: nothing was observed (check the cameras and the scene box)"
        )
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return p


def subsample(points, n: int, seed: int = 0) -> np.ndarray:
    """n points of a cloud, without replacement when it has enough (fixed shapes for jit)."""
    p = _check_cloud(points)
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(p))[:n] if len(p) >= n else rng.integers(0, len(p), n)
    return p[idx]


# --------------------------------------------------------------------------- detect


@dataclasses.dataclass(frozen=True)
class DetectConfig:
    points: int = 2048  # cloud points per pose the error is measured on
    tail: float = 0.1  # the "tail" error: mean |SDF| of the worst 10% of points
    stat: str = "tail"  # which per-pose error the flag uses: "tail" (local damage shows) or "mean"
    margin: float = 1.5  # threshold = margin x the worst intact set's mean (see `calibrate`)
    chunk: int = 8  # poses per jitted call


def _pose_errors_core(encode, decode, p, pts, a, tail: float):
    """Mean and tail-mean |SDF| of the model at one cloud's points for joint angles a."""
    k = encode(p, a)
    d = jnp.abs(jax.vmap(decode, in_axes=(None, 0, None))(p, pts, k))
    n_tail = max(1, int(round(tail * pts.shape[0])))
    worst = jax.lax.top_k(d, n_tail)[0]
    return jnp.mean(d), jnp.mean(worst)


_JIT: dict = {}


def _jitted(key, make):
    if key not in _JIT:
        _JIT[key] = make()
    return _JIT[key]


def _off_error_core(encode, decode, p, x, d_obs, a):
    """Mean |f - d| at observed free-space samples: a field near zero everywhere scores well
    on surface points alone, not here."""
    k = encode(p, a)
    return jnp.mean(jnp.abs(jax.vmap(decode, in_axes=(None, 0, None))(p, x, k) - d_obs))


def _batched(fn, arrays, chunk):
    """fn over the leading axis in fixed-size chunks (last one padded): a few compiled shapes."""
    n = len(arrays[0])
    pad = (-n) % chunk
    arrays = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in arrays]
    outs = [fn(*[jnp.asarray(a[i : i + chunk]) for a in arrays]) for i in range(0, n + pad, chunk)]
    return jax.tree_util.tree_map(lambda *o: np.concatenate([np.asarray(x) for x in o])[:n], *outs)


def pose_errors(
    model,
    points,
    angles,
    cfg: DetectConfig = DetectConfig(),
    seed: int = 0,
    off_points=None,
    off_sdf=None,
) -> dict:
    """Per-pose prediction errors (metres) of the model on clouds (n, P, 3) for angles (n, J):
    {"mean": (n,), "tail": (n,)} of |SDF| at the cloud points, and "off": (n,) mean |f - d| at
    observed free-space samples when they are given."""
    encode, decode, p, key = _stages(model)
    points = np.asarray(points, np.float32)
    angles = np.asarray(angles, np.float32)
    if points.ndim != 3 or len(points) != len(angles):
        raise ValueError(
            f"points must be (n, P, 3) with one pose per cloud; got {points.shape}, angles {angles.shape}"
        )
    fn = _jitted(
        ("err", key, cfg.tail),
        lambda: jax.jit(
            jax.vmap(
                lambda p, x, a: _pose_errors_core(encode, decode, p, x, a, cfg.tail),
                in_axes=(None, 0, 0),
            )
        ),
    )
    clouds = np.stack([subsample(c, cfg.points, seed + i) for i, c in enumerate(points)])
    mean, tailv = _batched(functools.partial(fn, p), [clouds, angles], cfg.chunk)
    out = {"mean": mean, "tail": tailv}
    if off_points is not None:
        off = _jitted(
            ("off", key),
            lambda: jax.jit(
                jax.vmap(
                    lambda p, x, d, a: _off_error_core(encode, decode, p, x, d, a),
                    in_axes=(None, 0, 0, 0),
                )
            ),
        )
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, off_points.shape[1], cfg.points)
        out["off"] = _batched(
            functools.partial(off, p),
            [
                np.asarray(off_points, np.float32)[:, idx],
                np.asarray(off_sdf, np.float32)[:, idx],
                angles,
            ],
            cfg.chunk,
        )
    return out


def observation_errors(
    model, obs: Observation, cfg: DetectConfig = DetectConfig(), angles=None
) -> dict:
    """`pose_errors` of one Observation at its commands (or at `angles`)."""
    return pose_errors(
        model,
        obs.points,
        obs.commands if angles is None else angles,
        cfg,
        off_points=obs.off_points,
        off_sdf=obs.off_sdf,
    )


def summary_error(e: dict) -> float:
    """The recovery metric (metres): surface mean |SDF| plus, when observed, free-space |f - d|."""
    return float(np.mean(e["mean"]) + (np.mean(e["off"]) if "off" in e else 0.0))


@dataclasses.dataclass
class Calibration:
    stat: str
    margin: float
    intact_errors: dict  # per-pose {"mean", "tail"} on the intact held-out poses
    set_poses: int = 8  # the detection set's size, for which `threshold` is given

    @property
    def threshold(self) -> float:
        """Metres, on the mean error `stat` of a set of `set_poses` poses."""
        return self.threshold_for(self.set_poses)

    def threshold_for(self, n: int) -> float:
        """The threshold for a set of n poses: margin x the mean of the n worst intact poses,
        i.e. of the worst set of that size among the calibration poses. Like with like: the
        flag compares a set's mean, and one bad intact pose alone should not set the bar for
        a mean over eight (the max of single poses grows with every pose calibrated on)."""
        v = np.sort(np.asarray(self.intact_errors[self.stat]))[::-1]
        return float(self.margin * np.mean(v[: max(1, min(int(n), len(v)))]))

    def to_dict(self) -> dict:
        e = self.intact_errors
        return {
            "threshold_m": self.threshold,
            "set_poses": self.set_poses,
            "stat": self.stat,
            "margin": self.margin,
            "intact_mean_m": float(np.mean(e["mean"])),
            "intact_tail_m": float(np.mean(e["tail"])),
            "intact_max_m": float(np.max(e[self.stat])),
            "intact_per_pose_m": np.asarray(e[self.stat]).tolist(),
            "poses": int(len(e["mean"])),
        }


def calibrate(
    model, intact: Observation, cfg: DetectConfig = DetectConfig(), set_poses: int = 8
) -> Calibration:
    """Threshold from intact held-out poses for sets of `set_poses` poses (the detection set's
    size; `Calibration.threshold_for` gives it for any size): margin x the mean error of the
    worst `set_poses` intact poses. An intact set is flagged only if its mean beats the worst
    intact set of its size by the margin."""
    if cfg.stat not in ("mean", "tail"):
        raise ValueError(f"stat must be 'mean' or 'tail'; got {cfg.stat!r}")
    e = pose_errors(model, intact.points, intact.commands, cfg)
    return Calibration(cfg.stat, cfg.margin, e, int(set_poses))


def detect(
    model,
    current: Observation,
    calib: Calibration,
    original: Observation | None = None,
    cfg: DetectConfig = DetectConfig(),
) -> dict:
    """Damage flag: the model's error on the current observations (at the commanded angles),
    averaged over the set, above the calibrated threshold. `original` (the intact
    observations for the same commands, when the robot has them) is reported beside it."""
    e = pose_errors(model, current.points, current.commands, cfg)
    score = float(np.mean(e[calib.stat]))
    threshold = calib.threshold_for(len(current))
    out = {
        "detected": bool(score > threshold),
        "score_m": score,
        "threshold_m": threshold,
        "stat": calib.stat,
        "current_mean_m": e["mean"].tolist(),
        "current_tail_m": e["tail"].tolist(),
    }
    if original is not None:
        e0 = pose_errors(model, original.points, original.commands, cfg)
        out.update(
            original_mean_m=e0["mean"].tolist(),
            original_tail_m=e0["tail"].tolist(),
            original_score_m=float(np.mean(e0[calib.stat])),
        )
    return out


# --------------------------------------------------------------------------- identify


@dataclasses.dataclass(frozen=True)
class IdentifyConfig:
    elites: int = 16  # independent searches (multi-start), seeded by the coarse stage
    samples: int = 512  # candidates per elite per step: a step scores elites x samples poses
    coarse_steps: int = 16  # steps of uniform candidates over the joint box (16 x 8192 = 131k)
    rounds: int = 16  # refinement steps around each elite, box shrunk when it fails
    points: int = 256  # cloud points every candidate is scored on
    init_width: float | None = None  # first box half-width / joint range; None: ~ coarse spacing
    shrink: float = 0.6  # box scale after a round with no improvement
    grad_steps: int = 0  # optional Adam polish of the elites through the model
    grad_lr: float = 3e-3
    clip: float = 0.05  # metres: |SDF| clipped so unexplained parts (a stick) cannot dominate
    chunk: int = 8192  # candidates per vmapped block (memory: chunk x points x width)
    matmul_dtype: str | None = None  # "bfloat16" for the network's matmuls on GPU

    @property
    def candidates(self) -> int:
        return self.elites * self.samples * (self.coarse_steps + self.rounds)


def _cloud_cost(encode, decode, p, pts, a, clip):
    k = encode(p, a)
    d = jax.vmap(decode, in_axes=(None, 0, None))(p, pts, k)
    return jnp.mean(jnp.minimum(jnp.abs(d), clip))


def _identify_core(encode, decode, cfg: IdentifyConfig, p, pts, lower, upper, key):
    """Pure: best joint angles for one cloud pts (P, 3).

    One lax.scan of equal steps, each scoring elites x samples candidates (one call site of
    the model, so it compiles once): the first `coarse_steps` draw uniformly over the joint
    box and keep the best `elites` seen; the next `rounds` search around each elite on its
    own (no collapse onto one basin) in a box that shrinks only when a round fails to
    improve; half the local samples move one joint only, so a joint that moves little of
    the body (the wrist) is still refined. Optional gradient polish at the end."""
    J = lower.shape[0]
    E, M = cfg.elites, cfg.samples
    span = upper - lower
    n0 = E * M * cfg.coarse_steps
    w0 = cfg.init_width if cfg.init_width is not None else 1.5 * max(n0, 1) ** (-1.0 / J)

    def costs(A):
        return jax.lax.map(
            lambda a: _cloud_cost(encode, decode, p, pts, a, cfg.clip),
            A,
            batch_size=min(cfg.chunk, A.shape[0]),
        )

    def step(carry, t):
        elite, elite_c, width, key = carry
        key, ku, kl, kj = jax.random.split(key, 4)
        coarse = t < cfg.coarse_steps
        uni = lower + jax.random.uniform(ku, (E, M, J)) * span
        one = jax.nn.one_hot(jax.random.randint(kj, (E, M), 0, J), J)
        mask = jnp.where((jnp.arange(M) < M // 2)[None, :, None], one, 1.0)
        loc = (
            elite[:, None]
            + jax.random.uniform(kl, (E, M, J), minval=-1.0, maxval=1.0)
            * mask
            * width[:, None, None]
            * span
        )
        cand = jnp.where(coarse, uni, jnp.clip(loc, lower, upper))
        cc = costs(cand.reshape(-1, J)).reshape(E, M)
        # coarse: the best E of (elites | this batch)
        pool = jnp.concatenate([elite, cand.reshape(-1, J)])
        pool_c = jnp.concatenate([elite_c, cc.reshape(-1)])
        top = jax.lax.top_k(-pool_c, E)[1]
        # refine: each elite keeps its own best
        best = jnp.argmin(cc, axis=1)
        bc = jnp.take_along_axis(cc, best[:, None], 1)[:, 0]
        bx = jnp.take_along_axis(cand, best[:, None, None], 1)[:, 0]
        better = bc < elite_c
        r_elite = jnp.where(better[:, None], bx, elite)
        r_c = jnp.minimum(bc, elite_c)
        r_w = jnp.where(better, width, width * cfg.shrink)
        new = (
            jnp.where(coarse, pool[top], r_elite),
            jnp.where(coarse, pool_c[top], r_c),
            jnp.where(coarse, width, r_w),
            key,
        )
        return new, None

    init = (
        jnp.broadcast_to((lower + upper) / 2, (E, J)),
        jnp.full((E,), jnp.inf),
        jnp.full((E,), w0),
        key,
    )
    (elite, elite_c, _, _), _ = jax.lax.scan(step, init, jnp.arange(cfg.coarse_steps + cfg.rounds))

    if cfg.grad_steps:
        import optax

        opt = optax.adam(cfg.grad_lr)
        f = jax.vmap(jax.value_and_grad(lambda a: _cloud_cost(encode, decode, p, pts, a, cfg.clip)))

        def gstep(carry, _):
            a, s, ba, bc = carry
            c, g = f(a)
            keep = c < bc  # the best point seen along each descent
            ba, bc = jnp.where(keep[:, None], a, ba), jnp.minimum(c, bc)
            u, s = opt.update(g, s)
            return (jnp.clip(a + u, lower, upper), s, ba, bc), None

        (_, _, elite, elite_c), _ = jax.lax.scan(
            gstep, (elite, opt.init(elite), elite, elite_c), None, length=cfg.grad_steps
        )

    i = jnp.argmin(elite_c)
    return elite[i], elite_c[i], elite, elite_c


def make_identify(model, cfg: IdentifyConfig = IdentifyConfig()):
    """jit(identify)(p, pts (cfg.points, 3), lower, upper, key) for this model kind; also the
    unjitted pure core, for benchmarks that lower/compile it themselves."""
    encode, decode, p, key = _stages(model, cfg.matmul_dtype)
    core = functools.partial(_identify_core, encode, decode, cfg)
    return _jitted(("id", key, cfg), lambda: jax.jit(core)), p


def identify_pose(
    model, points, robot: R.Robot, cfg: IdentifyConfig = IdentifyConfig(), seed: int = 0
) -> dict:
    """The joint angles (radians) that best explain ONE observed cloud (P, 3) under the model,
    and the cost (clipped mean |SDF| at the cloud's points, metres)."""
    pts = subsample(points, cfg.points, seed)
    fn, p = make_identify(model, cfg)
    a, c, elites, elite_c = fn(
        p,
        jnp.asarray(pts),
        jnp.asarray(robot.lower),
        jnp.asarray(robot.upper),
        jax.random.PRNGKey(seed),
    )
    return {
        "angles": np.asarray(a),
        "cost_m": float(c),
        "elites": np.asarray(elites),
        "elite_cost_m": np.asarray(elite_c),
    }


def angle_diff(robot: R.Robot, a, b) -> np.ndarray:
    """a - b per joint; wrapped to (-pi, pi] on joints whose range is a full turn (the waist)."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    full = (robot.upper - robot.lower) >= 2 * np.pi - 1e-3
    return np.where(full, (d + np.pi) % (2 * np.pi) - np.pi, d)


@dataclasses.dataclass(frozen=True)
class DiagnoseConfig:
    follow_tol_deg: float = 6.0  # an inferred angle within this of its command follows it
    fixed_tol_deg: float = 6.0  # inferred angles within this spread (max - min) stay fixed


def diagnose(
    robot: R.Robot,
    commands,
    inferred,
    detected: bool,
    cfg: DiagnoseConfig = DiagnoseConfig(),
    hypothesis: dict | None = None,
) -> dict:
    """Which damage explains the inferred angles of several observations (n, J)?
    Not detected -> "none". A joint that does not follow its commands and whose inferred angle
    stays fixed -> "broken-motor" at the median inferred angle. All joints follow (the body
    moves as commanded yet the model cannot explain it) -> "topology-change"."""
    commands = np.atleast_2d(np.asarray(commands))
    inferred = np.atleast_2d(np.asarray(inferred))
    dev = np.abs(np.degrees(angle_diff(robot, inferred, commands)))  # (n, J)
    med = np.array([_circ_median(robot, inferred[:, j], j) for j in range(robot.num_joints)])
    spread = (
        np.degrees(np.max(np.abs(angle_diff(robot, inferred, med[None])), axis=0)) * 2
    )  # ~ max - min
    cmd_spread = np.degrees(np.max(np.abs(angle_diff(robot, commands, med[None])), axis=0))
    follows = np.max(dev, axis=0) <= cfg.follow_tol_deg
    fixed = (spread <= cfg.fixed_tol_deg) & (cmd_spread > cfg.follow_tol_deg)
    out = {
        "max_deviation_deg": dict(zip(robot.joint_names, np.max(dev, axis=0).round(3).tolist())),
        "inferred_spread_deg": dict(zip(robot.joint_names, spread.round(3).tolist())),
        "identified": "none",
        "joint": None,
        "angle_deg": None,
        "angle_rad": None,
    }
    if not detected:
        return out
    if hypothesis is not None:  # the pooled stuck-joint fit (`fit_stuck_joint`) decides
        stuck_free = np.nonzero(~follows & fixed)[0]
        out["free_search_joint"] = (
            robot.joint_names[int(stuck_free[np.argmax(np.max(dev, axis=0)[stuck_free])])]
            if len(stuck_free)
            else None
        )
        if hypothesis["explained"]:
            out.update(
                identified="broken-motor",
                joint=hypothesis["joint"],
                angle_rad=float(hypothesis["angle_rad"]),
                angle_deg=float(hypothesis["angle_deg"]),
            )
        else:
            out["identified"] = "topology-change"
        return out
    stuck = np.nonzero(~follows & fixed)[0]
    if len(stuck):
        j = int(stuck[np.argmax(np.max(dev, axis=0)[stuck])])  # the one that disobeys most
        out.update(
            identified="broken-motor",
            joint=robot.joint_names[j],
            angle_rad=float(med[j]),
            angle_deg=float(np.degrees(med[j])),
        )
    else:
        out["identified"] = "topology-change"
    return out


def _circ_median(robot, x, j):
    full = robot.upper[j] - robot.lower[j] >= 2 * np.pi - 1e-3
    if not full:
        return float(np.median(x))
    c = np.angle(np.mean(np.exp(1j * x)))  # median of the offsets about the circular mean
    return float(
        (c + np.median((x - c + np.pi) % (2 * np.pi) - np.pi) + np.pi) % (2 * np.pi) - np.pi
    )


# --------------------------------------------------------------------------- stuck-joint hypotheses


@dataclasses.dataclass(frozen=True)
class HypothesisConfig:
    coarse_deg: float = 3.0  # grid step of the shared stuck angle over each joint's range
    fine_deg: float = 0.5  # then this step within +-coarse_deg of each joint's best
    points: int = 512  # cloud points per observation
    off_points: int = 256  # observed free-space samples per observation (0: surface only)
    clip: float = 0.05  # metres, as in the search
    chunk: int = 128  # candidates per vmapped block


def _hyp_cost_core(encode, decode, clip, p, pts, offx, offd, A):
    """Clipped surface |SDF| + clipped free-space |f - d| of one observation at candidates A."""

    def one(a):
        k = encode(p, a)
        f = jax.vmap(decode, in_axes=(None, 0, None))
        c = jnp.mean(jnp.minimum(jnp.abs(f(p, pts, k)), clip))
        if offx.shape[0]:
            c = c + jnp.mean(jnp.minimum(jnp.abs(f(p, offx, k) - offd), clip))
        return c

    return jax.lax.map(one, A, batch_size=min(128, A.shape[0]))


def fit_stuck_joint(
    model,
    obs: Observation,
    robot: R.Robot,
    calib: Calibration | None = None,
    cfg: HypothesisConfig = HypothesisConfig(),
    detect_cfg: DetectConfig = DetectConfig(),
    seed: int = 0,
) -> dict:
    """The broken-motor hypothesis, fitted jointly over several observations: for each joint j,
    the ONE angle theta that, with every other joint at its command, best explains all the
    clouds (a 1-D grid search then a finer one around the best; the cost is the search's
    clipped |SDF| plus the free-space |f - d|, so a part hidden from the cameras cannot be put
    where they saw empty space). The best hypothesis is then re-scored with the detection
    statistic: if it brings the set back under the calibrated threshold, a stuck joint
    explains the damage; if no joint does, the body itself changed.
    Returns {"joint", "angle_rad", "angle_deg", "score_m", "explained", "per_joint": {...}}."""
    encode, decode, p, key = _stages(model)
    n, J = obs.commands.shape
    fn = _jitted(
        ("hyp", key, cfg.clip),
        lambda: jax.jit(functools.partial(_hyp_cost_core, encode, decode, cfg.clip)),
    )
    rng = np.random.default_rng(seed)
    clouds = [subsample(c, cfg.points, seed + i) for i, c in enumerate(obs.points)]
    if obs.off_points is not None and cfg.off_points:
        oi = [rng.integers(0, obs.off_points.shape[1], cfg.off_points) for _ in range(n)]
        offs = [(obs.off_points[i][oi[i]], obs.off_sdf[i][oi[i]]) for i in range(n)]
    else:
        offs = [(np.zeros((0, 3), np.float32), np.zeros((0,), np.float32))] * n

    def pooled(j, thetas):
        th = np.asarray(thetas, np.float32)
        tot = np.zeros(len(th))
        for i in range(n):
            A = np.repeat(obs.commands[i][None], len(th), 0).astype(np.float32)
            A[:, j] = th
            tot += np.asarray(fn(p, clouds[i], offs[i][0], offs[i][1], jnp.asarray(A)))
        return tot / n

    per = {}
    for j, name in enumerate(robot.joint_names):
        lo, hi = float(robot.lower[j]), float(robot.upper[j])
        g = np.arange(lo, hi + 1e-9, math.radians(cfg.coarse_deg))
        c = pooled(j, g)
        b = g[int(np.argmin(c))]
        f = np.clip(
            b + np.arange(-cfg.coarse_deg, cfg.coarse_deg + 1e-9, cfg.fine_deg) * math.pi / 180,
            lo,
            hi,
        )
        cf = pooled(j, f)
        per[name] = {"angle_rad": float(f[int(np.argmin(cf))]), "cost_m": float(np.min(cf))}
    base = float(
        np.mean(
            [
                np.asarray(fn(p, clouds[i], *offs[i], jnp.asarray(obs.commands[i][None])))[0]
                for i in range(n)
            ]
        )
    )
    name = min(per, key=lambda k: per[k]["cost_m"])
    j = robot.joint_names.index(name)
    A = obs.commands.copy()
    A[:, j] = per[name]["angle_rad"]
    e = pose_errors(model, obs.points, A, detect_cfg)
    stat = calib.stat if calib is not None else detect_cfg.stat
    score = float(np.mean(e[stat]))
    for v in per.values():
        v["angle_deg"] = math.degrees(v["angle_rad"])
    return {
        "joint": name,
        "angle_rad": per[name]["angle_rad"],
        "angle_deg": per[name]["angle_deg"],
        "cost_m": per[name]["cost_m"],
        "commanded_cost_m": base,
        "score_m": score,
        "stat": stat,
        "explained": None if calib is None else bool(score <= calib.threshold_for(n)),
        "per_joint": per,
    }


# --------------------------------------------------------------------------- recover


@dataclasses.dataclass
class ObservationDataset:
    """Observations of the changed body as a training dataset (the `train()` interface).
    qpos are the COMMANDS: the self-model keeps mapping what the robot commands to the body it
    then has, which is what planning with commands needs (see the README, "Resilience")."""

    qpos: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    off_points: np.ndarray | None
    off_sdf: np.ndarray | None
    split: dict  # name -> pose ids
    joint_names: tuple
    index: np.ndarray  # pose id of each row
    scene_box: tuple = PAPER_SCENE_BOX
    path: Path = Path("<damage observations>")
    meta: dict = dataclasses.field(default_factory=dict)

    def split_indices(self, name):
        return np.asarray(self.split.get(name, []), np.int64)

    @classmethod
    def from_observation(
        cls, obs: Observation, joint_names, scene_box=PAPER_SCENE_BOX
    ) -> ObservationDataset:
        n = len(obs)
        return cls(
            obs.commands,
            obs.points,
            obs.normals,
            obs.off_points,
            obs.off_sdf,
            {"train": list(range(n)), "val": [], "test": []},
            tuple(joint_names),
            np.arange(n),
            scene_box,
            meta={"robot": obs.scene, "observation": obs.method},
        )


@dataclasses.dataclass(frozen=True)
class RecoverConfig:
    steps: int = 3000  # most fine-tuning steps
    batch_poses: int = 8  # new-observation poses per step
    surface_points: int = 1024
    offsurface_points: int = 1024
    lr: float = 1e-4
    schedule: str = "constant"  # after the warm-up: "constant" or "cosine" (to 2% at `steps`)
    warmup_steps: int = 0  # linear lr warm-up: fresh Adam moments on a SIREN can jolt the field
    steps_per_call: int = 50
    eval_every: int = 100  # steps between validation / held-out errors (the recovery curve)
    patience: int = 4  # stop after this many evaluations without `min_rel_gain` improvement
    min_rel_gain: float = 0.02
    target_m: float | None = None  # stop as soon as the validation error reaches this
    max_seconds: float | None = None  # stop once fine-tuning has run this long (wall clock)
    seed: int = 0
    # Which layers move: prefixes of the net's layer names ("coord", "kin", "head", "out");
    # None: all. The others keep their pretrained weights.
    trainable: tuple | None = None
    # Distillation towards the starting model (the robot's own pretrained self-model, or its
    # clamp_joint repair): at `distill_poses` random poses per step, `distill_points` points
    # (half uniform in the scene box, half near where the body is seen) the student's SDF is
    # pulled to the teacher's with a truncated L1 (|f - f_t| beyond `distill_clip` metres costs
    # no more), so a real local change (a stick) is free to depart from it while the rest of
    # the field stays where it was. Weight on the normalised-units term, as the losses' weights.
    distill_weight: float = 0.0
    distill_poses: int = 8
    distill_points: int = 1024
    distill_clip: float = 0.01
    # New observations kept apart for model selection and early stopping (never the held-out
    # changed poses): the params returned are those of the best validation error.
    val_poses: int = 0
    # Overrides of the loss weights (LossConfig field, value), e.g. (("w_normal", 0.0),):
    # the observed normals of a low-resolution cloud are noisier than the training data's.
    loss_weights: tuple = ()
    # Change-focused targets: a new observation's point keeps its observed target only where
    # the starting model disagrees with it by more than this (metres: |f| at surface points,
    # |f - d| at free-space samples); elsewhere the target is the starting model's own value
    # there, so the fine-tuning fits the change and not the observations' noise. None: off.
    residual_tau: float | None = None
    # Adam's epsilon: well above the typical gradient's scale, weights that the change barely
    # involves (tiny, noisy gradients) are not moved by a full lr each step as plain Adam does.
    adam_eps: float = 1e-8


def clamp_params(params: dict, joint_index: int, angle_rad: float) -> dict:
    """`clamp_joint` as weights: the first kinematic layer's input row of the joint is folded
    into its bias at the stuck angle (sin(w0 (W a + b)) with a_j fixed), so the network no
    longer reads that joint's command. Exact; a starting point for fine-tuning."""
    net = dict(params["net"])
    k0 = dict(net["kin_0"])
    W = jnp.asarray(k0["kernel"])
    a_n = jnp.float32(angle_rad) * params["norm"]["angle_scale"]
    k0["bias"] = jnp.asarray(k0["bias"]) + a_n * W[joint_index]
    k0["kernel"] = W.at[joint_index].set(0.0)
    net["kin_0"] = k0
    return {**params, "net": net}


def _update_mask(net: dict, trainable, frozen_joints) -> dict:
    """1/0 per weight: the layers that move and, for a clamped joint, a zero kin_0 input row."""

    def layer_mask(name, leaves):
        on = trainable is None or any(name.startswith(t) for t in trainable)
        m = {k: jnp.full(jnp.shape(v), 1.0 if on else 0.0) for k, v in leaves.items()}
        if name == "kin_0" and frozen_joints:
            m["kernel"] = m["kernel"].at[jnp.asarray(frozen_joints)].set(0.0)
        return m

    return {name: layer_mask(name, leaves) for name, leaves in net.items()}


def _lr_schedule(cfg: RecoverConfig):
    import optax

    warm = max(int(cfg.warmup_steps), 0)
    if cfg.schedule == "constant":
        after = optax.constant_schedule(cfg.lr)
    elif cfg.schedule == "cosine":
        after = optax.cosine_decay_schedule(cfg.lr, max(cfg.steps - warm, 1), alpha=0.02)
    else:
        raise ValueError(f"schedule must be 'constant' or 'cosine'; got {cfg.schedule!r}")
    if not warm:
        return after
    return optax.join_schedules([optax.linear_schedule(0.0, cfg.lr, warm), after], [warm])


def _make_recover_step(cfg: RecoverConfig, loss_cfg, optimizer, mask, has_teacher: bool):
    """jit(scan of cfg.steps_per_call fine-tuning steps); batches drawn on the device."""
    import optax

    B, S, F = cfg.batch_poses, cfg.surface_points, cfg.offsurface_points
    DP, DX = cfg.distill_poses, cfg.distill_points

    def draw(key, d):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        pose = d["train"][jax.random.randint(k1, (B,), 0, d["train"].shape[0])]
        sidx = jax.random.randint(k2, (B, S), 0, d["points"].shape[1])
        oidx = jax.random.randint(k4, (B, F), 0, d["off_points"].shape[1])
        return {
            "qpos": d["qpos"][pose],
            "surf_x": d["points"][pose[:, None], sidx],
            "surf_n": d["normals"][pose[:, None], sidx],
            "surf_t": d["surf_t"][pose[:, None], sidx],
            "free_x": jax.random.uniform(k3, (B, F, 3), minval=d["lo"], maxval=d["hi"]),
            "obs_x": d["off_points"][pose[:, None], oidx],
            "obs_d": d["off_sdf"][pose[:, None], oidx],
        }

    def distill(net, teacher, norm, key, d):
        """Truncated-L1 distance of the student's field from the teacher's at random poses."""
        k1, k2, k3, k4, k5 = jax.random.split(key, 5)
        a = d["lower"] + jax.random.uniform(k1, (DP, d["lower"].shape[0])) * (
            d["upper"] - d["lower"]
        )
        n_uni = DX // 2
        uni = jax.random.uniform(k2, (DP, n_uni, 3), minval=d["lo"], maxval=d["hi"])
        src = jax.random.randint(k3, (DP, DX - n_uni), 0, d["points"].shape[1])
        srcp = jax.random.randint(k4, (DP, 1), 0, d["points"].shape[0])
        near = d["points"][srcp, src] + 0.02 * jax.random.normal(k5, (DP, DX - n_uni, 3))
        x = jnp.concatenate([uni, near], axis=1)

        field = jax.vmap(_pose_field, in_axes=(None, 0, 0))
        fs = field({"net": net, "norm": norm}, a, x)
        ft = jax.lax.stop_gradient(field({"net": teacher, "norm": norm}, a, x))
        return jnp.mean(jnp.minimum(jnp.abs(fs - ft), cfg.distill_clip)) * norm["scale"]

    w = loss_cfg.weights()

    def pose_terms(p, a, sx, sn, st, fx, ox, ot):
        """The training loss terms of one pose (`losses.sdf_loss_terms`), with targets st at
        the surface points: 0, or the starting model's value where it explains the point."""
        k = kinematic_features(p, a)
        return sdf_loss_terms(
            lambda x: sdf_from_features(p, x, k),
            loss_cfg,
            sx,
            sn,
            fx,
            ox,
            ot,
            p["norm"]["scale"],
            surf_t=st,
        )

    def loss_fn(net, teacher, norm, key, d):
        kb, kd = jax.random.split(key)
        b = draw(kb, d)
        terms = jax.vmap(pose_terms, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))(
            {"net": net, "norm": norm},
            b["qpos"],
            b["surf_x"],
            b["surf_n"],
            b["surf_t"],
            b["free_x"],
            b["obs_x"],
            b["obs_d"],
        )
        terms = {k: jnp.mean(v) for k, v in terms.items()}
        total = sum(w[k] * v for k, v in terms.items())
        if has_teacher:
            dl = distill(net, teacher, norm, kd, d)
            total = total + cfg.distill_weight * dl
            terms = {**terms, "distill": dl}
        return total, terms

    def multi(net, opt_state, key, teacher, norm, d):
        def one(carry, _):
            net, opt_state, key = carry
            key, k = jax.random.split(key)
            (loss, terms), g = jax.value_and_grad(loss_fn, has_aux=True)(net, teacher, norm, k, d)
            g = jax.tree_util.tree_map(jnp.multiply, g, mask)
            terms = {**terms, "grad_norm": optax.tree.norm(g)}
            upd, opt_state = optimizer.update(g, opt_state, net)
            return (optax.apply_updates(net, upd), opt_state, key), {"loss": loss, **terms}

        (net, opt_state, key), m = jax.lax.scan(
            one, (net, opt_state, key), None, length=cfg.steps_per_call
        )
        return net, opt_state, key, m

    return jax.jit(multi)


def recover(
    params: dict,
    train_obs: Observation,
    heldout: Observation,
    out_dir,
    robot: R.Robot,
    cfg: RecoverConfig = RecoverConfig(),
    detect_cfg: DetectConfig = DetectConfig(),
    loss_kind: str | None = None,
    progress: bool = False,
    log=print,
    frozen_joints: tuple = (),
) -> dict:
    """Fine-tunes the self-model on observations of the changed body (at the commanded angles).

    `params` is where fine-tuning starts and what the distillation term keeps it close to:
    the pretrained model, or for an identified broken motor `clamp_params(...)` (then pass
    `frozen_joints=(j,)` so the stuck joint's command stays unread). `cfg.val_poses` of the
    new observations are kept apart: their error picks the returned params and stops
    training (patience). The held-out changed poses' error (`summary_error`) is only logged,
    every `eval_every` steps: it is never used for training or selection. `out_dir` (or
    None) receives the recovered model. Returns {"params", "curve", "time_s", "steps", ...}."""
    import optax

    if not (isinstance(params, dict) and "net" in params):
        raise ValueError("recover needs self-model params to fine-tune (not a fixed SDF function)")
    if len(train_obs) == 0 or len(heldout) == 0:
        raise ValueError("recover needs at least one training and one held-out observation")
    if train_obs.off_points is None and loss_kind == "metric":
        raise ValueError("loss 'metric' needs observed free-space samples (off_points)")
    if not 0 <= cfg.val_poses < len(train_obs):
        raise ValueError(
            f"val_poses={cfg.val_poses} must leave training poses of the {len(train_obs)} observations"
        )
    for j in frozen_joints:
        if not 0 <= int(j) < robot.num_joints:
            raise ValueError(f"frozen joint index {j} out of range for {robot.num_joints} joints")
    kind = loss_kind or ("metric" if train_obs.off_points is not None else "paper")
    loss_cfg = LossConfig(kind=kind, **dict(cfg.loss_weights))
    n = len(train_obs)
    perm = np.random.default_rng(cfg.seed).permutation(n)
    val_idx, tr_idx = np.sort(perm[: cfg.val_poses]), np.sort(perm[cfg.val_poses :])
    val = train_obs.take(val_idx) if cfg.val_poses else None

    copy = lambda t: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), t)  # noqa: E731
    net0, norm = copy(params["net"]), params["norm"]
    teacher = copy(params["net"])
    frozen = tuple(sorted(int(j) for j in frozen_joints))
    mask = _update_mask(net0, cfg.trainable, frozen)
    optimizer = optax.adam(_lr_schedule(cfg), eps=cfg.adam_eps)
    offp = train_obs.off_points
    d = {
        "train": jnp.asarray(tr_idx, jnp.int32),
        "qpos": jnp.asarray(train_obs.commands),
        "points": jnp.asarray(train_obs.points),
        "normals": jnp.asarray(train_obs.normals),
        "off_points": jnp.asarray(offp if offp is not None else train_obs.points),
        "off_sdf": jnp.asarray(
            train_obs.off_sdf if offp is not None else np.zeros(train_obs.points.shape[:2])
        ),
        "lo": jnp.asarray(PAPER_SCENE_BOX[0], jnp.float32),
        "hi": jnp.asarray(PAPER_SCENE_BOX[1], jnp.float32),
        "lower": jnp.asarray(robot.lower, jnp.float32),
        "upper": jnp.asarray(robot.upper, jnp.float32),
    }
    d["surf_t"] = jnp.zeros(train_obs.points.shape[:2], jnp.float32)
    changed = None
    if cfg.residual_tau is not None:
        f_s, f_o = _fields_at(params, train_obs.commands, train_obs.points, d["off_points"])
        keep_s = np.abs(f_s) <= cfg.residual_tau  # the starting model explains these points
        keep_o = np.abs(f_o - np.asarray(d["off_sdf"])) <= cfg.residual_tau
        d["surf_t"] = jnp.asarray(np.where(keep_s, f_s, 0.0), jnp.float32)
        d["off_sdf"] = jnp.asarray(np.where(keep_o, f_o, np.asarray(d["off_sdf"])), jnp.float32)
        changed = {"surface": float(1 - keep_s.mean()), "free_space": float(1 - keep_o.mean())}
    spc = max(1, math.gcd(cfg.steps_per_call, cfg.eval_every))
    scfg = dataclasses.replace(cfg, steps_per_call=spc)
    step_fn = _jitted(
        ("recover", scfg, loss_cfg, frozen, jax.tree_util.tree_structure(net0)),
        lambda: _make_recover_step(scfg, loss_cfg, optimizer, mask, cfg.distill_weight > 0),
    )  # the cached step holds its optimizer and mask: keyed by everything they depend on

    eval_s = [0.0]  # host time spent on the logged errors (not fine-tuning)

    def point(step, p, t, **kw):
        te = time.perf_counter()
        e = observation_errors(p, heldout, detect_cfg)
        out = {
            "step": int(step),
            "time_s": t,
            "error_m": summary_error(e),
            "surface_m": float(np.mean(e["mean"])),
            "tail_m": float(np.mean(e["tail"])),
            **({"off_m": float(np.mean(e["off"]))} if "off" in e else {}),
        }
        if val is not None:
            out["val_error_m"] = summary_error(observation_errors(p, val, detect_cfg))
        eval_s[0] += time.perf_counter() - te
        return {**out, **kw}

    curve = [point(0, {"net": net0, "norm": norm}, 0.0)]
    eval_s[0] = 0.0
    # Selection and stopping: the validation error when there is a validation split, else the
    # training loss (stopping only); the held-out changed poses never decide anything.
    sel = "val_error_m" if val is not None else "loss"
    score = lambda c: c.get(sel, math.inf)  # noqa: E731
    best = (score(curve[0]), 0, jax.device_get(net0))
    net, opt_state, key = net0, optimizer.init(net0), jax.random.PRNGKey(cfg.seed)
    t0 = time.perf_counter()
    step, first_call_s = 0, None
    while step < cfg.steps:
        net, opt_state, key, m = step_fn(net, opt_state, key, teacher, norm, d)
        step += spc
        last = {k: float(v[-1]) for k, v in jax.device_get(m).items()}
        if first_call_s is None:
            first_call_s = time.perf_counter() - t0  # includes the compile
        out_of_time = cfg.max_seconds is not None and time.perf_counter() - t0 > cfg.max_seconds
        if not math.isfinite(last["loss"]):
            raise FloatingPointError(f"recovery loss became {last['loss']} at step {step}")
        if step % cfg.eval_every and step < cfg.steps and not out_of_time:
            continue
        curve.append(point(step, {"net": net, "norm": norm}, time.perf_counter() - t0, **last))
        if progress:
            log(f"recover step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in curve[-1].items()))
        if score(curve[-1]) < best[0]:
            best = (score(curve[-1]), step, jax.device_get(net))
        if val is not None and cfg.target_m is not None and score(curve[-1]) <= cfg.target_m:
            break
        best_before = min(score(c) for c in curve[: -cfg.patience] or curve[:1])
        recent = min(score(c) for c in curve[-cfg.patience :])
        if len(curve) > cfg.patience and recent > best_before * (1 - cfg.min_rel_gain):
            break
        if out_of_time:
            break
    time_s = time.perf_counter() - t0
    if val is None:
        best = (None, step, jax.device_get(net))
    chosen = {"net": best[2], "norm": jax.device_get(norm)}
    if out_dir is not None:
        ckpt.export_model(chosen, Path(out_dir) / "model", {"recover": dataclasses.asdict(cfg)})
    at = next(c for c in reversed(curve) if c["step"] == best[1])
    return {
        "params": chosen,
        "curve": curve,
        "time_s": time_s,
        "eval_s": eval_s[0],
        "first_call_s": first_call_s,
        "steps_per_call": spc,
        "steps": curve[-1]["step"],
        "loss_kind": kind,
        "selected_by": "validation split of the new observations"
        if val is not None
        else "none (last)",
        "selected_step": best[1],
        "selected_error_m": at["error_m"],
        "final_error_m": curve[-1]["error_m"],
        "best_error_m": min(c["error_m"] for c in curve),
        "val_poses": [int(i) for i in val_idx],
        "changed_fraction": changed,
    }


def _pose_field(p, a, x):
    """The self-model's SDF at points x (P, 3) for one pose a: the kinematic branch once."""
    k = kinematic_features(p, a)
    return jax.vmap(sdf_from_features, in_axes=(None, 0, None))(p, x, k)


def _fields_at(params, angles, *clouds):
    """The model's SDF (numpy) at each pose's points, for several (n, P, 3) point sets."""
    fn = _jitted(("fields", "params"), lambda: jax.jit(jax.vmap(_pose_field, in_axes=(None, 0, 0))))
    f = functools.partial(fn, params)
    return [_batched(f, [np.asarray(angles, np.float32), np.asarray(c)], 8) for c in clouds]


def clamp_joint(params: dict, joint_index: int, angle_rad: float) -> Callable:
    """The zero-training repair of a broken motor once identified: an SDF function that feeds
    the model the stuck angle instead of the command for that joint."""

    def sdf(x, a):
        return sdf_from_features(
            params, x, kinematic_features(params, jnp.asarray(a).at[joint_index].set(angle_rad))
        )

    return sdf


def full_pipeline(
    model,
    scenario: Scenario,
    calib: Calibration,
    commands,
    rng_seed: int = 0,
    identify_cfg: IdentifyConfig = IdentifyConfig(),
    detect_cfg: DetectConfig = DetectConfig(),
    diagnose_cfg: DiagnoseConfig = DiagnoseConfig(),
    method: str = "auto",
    n_points: int = 2048,
) -> dict[str, Any]:
    """Observe the scenario at `commands`, detect, identify each observation, diagnose."""
    robot = scene_robot("widowx200")
    cur = observe(scenario, commands, n_points=n_points, method=method, seed=rng_seed)
    orig = observe(Intact(), commands, n_points=n_points, method=method, seed=rng_seed)
    det = detect(model, cur, calib, orig, detect_cfg)
    t0 = time.perf_counter()
    ids = [
        identify_pose(model, c, robot, identify_cfg, seed=rng_seed + i)
        for i, c in enumerate(cur.points)
    ]
    t_id = (time.perf_counter() - t0) / len(ids)
    inferred = np.stack([r["angles"] for r in ids])
    diag = diagnose(robot, cur.commands, inferred, det["detected"], diagnose_cfg)
    return {
        "observation": cur,
        "original": orig,
        "detect": det,
        "inferred": inferred,
        "identify_cost_m": [r["cost_m"] for r in ids],
        "identify_s_per_obs": t_id,
        **diag,
    }
