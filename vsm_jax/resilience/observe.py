"""What the robot sees after moving under a damage scenario: `observe` commands the
(possibly changed) body and fuses its depth views, or samples its exact geometry."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import vsm_jax.data as data
from vsm_jax.resilience.scenarios import Scenario, scene_robot
from vsm_jax.robot import description as R

METHODS = ("auto", "cameras", "exact")


@dataclasses.dataclass
class Observation:
    """What the robot knows after moving: its commands and the fused depth clouds."""

    commands: np.ndarray  # (n, J) radians, what was commanded
    actual: np.ndarray  # (n, J) radians, where the joints really were (simulation truth)
    points: np.ndarray  # (n, P, 3) metres, base frame
    normals: np.ndarray  # (n, P, 3)
    off_points: np.ndarray | None  # (n, M, 3) observed free-space samples
    off_sdf: np.ndarray | None  # (n, M) their observation-derived signed distances
    scene: str  # the file of the body observed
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
    robot: R.Robot, q, n_points: int, n_off: int, seed: int, progress, batch: int = 16, **kw
):
    """The dataset's own camera pipeline, one batch of poses at a time (the pose ids, not the
    batches, seed the sampling: the same clouds as in one call)."""
    outs = []
    for s in range(0, len(q), batch):
        idx = np.arange(s, min(s + batch, len(q)))
        outs.append(
            data.render_observation(
                robot,
                q[idx],
                points=n_points,
                off_points=n_off,
                seed=seed,
                index=idx,
                batch=batch,
                return_depth=False,
                **kw,
            )
        )
        progress(len(idx))
    obs = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    return obs["points"], obs["normals"], obs.get("off_points"), obs.get("off_sdf")


def _render_exact(robot: R.Robot, q, n_points: int, n_off: int, seed: int, box, progress):
    """Exact-geometry stand-in for the cameras (tests, oracles): the true outer surface, its
    normals from the exact SDF, and near + uniform (in the scene box) free-space samples."""
    grad = _cached_grad(robot)
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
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
        progress(1)
    return (
        np.stack(pts),
        np.stack(nrm).astype(np.float32),
        np.stack(offp),
        np.stack(offd).astype(np.float32),
    )


_GRAD_CACHE: dict = {}


def _cached_grad(robot: R.Robot):
    """jit(vmap(grad of the exact SDF)) over points, one per robot."""
    hit = _GRAD_CACHE.get(id(robot))
    if hit is None or hit[0] is not robot:
        gt = R.make_gt_sdf(robot)
        hit = _GRAD_CACHE[id(robot)] = (robot, jax.jit(jax.vmap(jax.grad(gt), in_axes=(0, None))))
    return hit[1]


def observe(
    scenario: Scenario,
    commands,
    n_points: int = 2048,
    n_off: int = 2048,
    method: str = "auto",
    seed: int = 0,
    robot: R.Robot | None = None,
    scene_box=None,
    progress=None,
    **render_kw,
) -> Observation:
    """Commands the (possibly damaged) `robot` (default: the default robot) and observes it.
    A broken motor renders the body at the ACTUAL angles (the stuck joint at its stuck
    angle); the extended link renders the extended body at the commanded angles. `method`:
    "cameras" (the dataset's camera pipeline; `render_kw` such as width, height, noise go to
    `data.render_observation`), "exact" (exact-geometry surface samples, free-space samples
    in `scene_box`, default the robot's) or "auto" (cameras). `progress(n)` is called as n more poses are seen."""
    if method not in METHODS:
        raise ValueError(f"method must be 'auto', 'cameras' or 'exact'; got {method!r}")
    robot = robot if robot is not None else scene_robot()
    scene_box = robot.scene_box if scene_box is None else scene_box
    scenario.validate(robot)
    commands = R.check_qpos(robot, np.atleast_2d(np.asarray(commands, np.float32)), "commands")
    actual = scenario.actual(robot, commands)
    body = scenario.body(robot)
    method = "cameras" if method == "auto" else method
    progress = progress or (lambda n: None)
    if method == "cameras":
        pts, nrm, offp, offd = _render_cameras(
            body, actual, n_points, n_off, seed, progress, **render_kw
        )
    else:
        pts, nrm, offp, offd = _render_exact(
            body, actual, n_points, n_off, seed, scene_box, progress
        )
    asf = lambda a: None if a is None else np.asarray(a, np.float32)  # noqa: E731
    return Observation(
        commands, actual, asf(pts), asf(nrm), asf(offp), asf(offd), body.path, method
    )


def check_cloud(points, name="points") -> np.ndarray:
    """One observed cloud (P, 3) in metres, finite and not empty, as float32."""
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
    p = check_cloud(points)
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(p))[:n] if len(p) >= n else rng.integers(0, len(p), n)
    return p[idx]
