"""Identify: which joint angles explain an observed cloud, and which damage explains several.

- `identify_pose`: for one observed cloud, a batched random search over joint angles with
  shrinking refinement boxes for the angles that best explain it.
- `diagnose`: over a few observations, a stuck joint (inferred angle fixed while the
  commanded angles move) from a topology change (inferred angles follow the commands,
  the error stays high).
- `fit_stuck_joint`: the broken-motor hypothesis fitted jointly over the observations, one
  joint and one angle at a time, and re-scored with the detection statistic.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vsm_jax.resilience.detect import (
    Calibration,
    DetectConfig,
    jitted,
    model_field,
    pose_errors,
)
from vsm_jax.resilience.observe import Observation, subsample
from vsm_jax.robot import description as R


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
    grad_lr: float = 3e-3  # learning rate of that polish (radians per step)
    clip: float = 0.05  # metres: |SDF| clipped so unexplained parts (a stick) cannot dominate
    chunk: int = 8192  # candidates per vmapped block (memory: chunk x points x width)
    matmul_dtype: str | None = None  # "bfloat16" for the network's matmuls on GPU

    @property
    def candidates(self) -> int:
        return self.elites * self.samples * (self.coarse_steps + self.rounds)


def _cloud_cost(field, p, pts, a, clip):
    d = field(p, a)(pts)
    return jnp.mean(jnp.minimum(jnp.abs(d), clip))


def _identify_core(field, cfg: IdentifyConfig, p, pts, lower, upper, key):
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
            lambda a: _cloud_cost(field, p, pts, a, cfg.clip),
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
        opt = optax.adam(cfg.grad_lr)
        f = jax.vmap(jax.value_and_grad(lambda a: _cloud_cost(field, p, pts, a, cfg.clip)))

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
    field, p, key = model_field(model, cfg.matmul_dtype)
    core = functools.partial(_identify_core, field, cfg)
    return jitted(("id", key, cfg), lambda: jax.jit(core)), p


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
    # degrees (millimetres for a slide joint)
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
    sc = robot.display_scale  # radians to degrees, metres to millimetres
    dev = np.abs(angle_diff(robot, inferred, commands)) * sc  # (n, J)
    med = np.array([_circ_median(robot, inferred[:, j], j) for j in range(robot.num_joints)])
    spread = np.max(np.abs(angle_diff(robot, inferred, med[None])), axis=0) * sc * 2  # ~ max - min
    cmd_spread = np.max(np.abs(angle_diff(robot, commands, med[None])), axis=0) * sc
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
            angle_deg=float(med[j] * sc[j]),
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
    # degrees (millimetres for a slide joint)
    coarse_deg: float = 3.0  # grid step of the shared stuck angle over each joint's range
    fine_deg: float = 0.5  # then this step within +-coarse_deg of each joint's best
    points: int = 512  # cloud points per observation
    off_points: int = 256  # observed free-space samples per observation (0: surface only)
    clip: float = 0.05  # metres, as in the search
    chunk: int = 128  # candidates per vmapped block


def _hyp_cost_core(field, clip, p, pts, offx, offd, A):
    """Clipped surface |SDF| + clipped free-space |f - d| of one observation at candidates A."""

    def one(a):
        f = field(p, a)  # the pose's features once, for both point sets
        c = jnp.mean(jnp.minimum(jnp.abs(f(pts)), clip))
        if offx.shape[0]:
            c = c + jnp.mean(jnp.minimum(jnp.abs(f(offx) - offd), clip))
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
    field, p, key = model_field(model)
    n, J = obs.commands.shape
    fn = jitted(
        ("hyp", key, cfg.clip),
        lambda: jax.jit(functools.partial(_hyp_cost_core, field, cfg.clip)),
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
    sc = robot.display_scale
    for j, name in enumerate(robot.joint_names):
        lo, hi = float(robot.lower[j]), float(robot.upper[j])
        g = np.arange(lo, hi + 1e-9, cfg.coarse_deg / sc[j])
        c = pooled(j, g)
        b = g[int(np.argmin(c))]
        f = np.clip(
            b + np.arange(-cfg.coarse_deg, cfg.coarse_deg + 1e-9, cfg.fine_deg) / sc[j],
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
    for j, v in enumerate(per.values()):
        v["angle_deg"] = float(v["angle_rad"] * sc[j])  # millimetres for a slide joint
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
