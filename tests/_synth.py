"""A tiny oracle dataset from the exact geometry (no cameras), for model/training tests."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import PAPER_SCENE_BOX
from vsm_jax.robot import description as R


@dataclasses.dataclass
class SynthDataset:
    qpos: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    off_points: np.ndarray | None
    off_sdf: np.ndarray | None
    split: dict
    joint_names: tuple
    index: np.ndarray
    scene_box: tuple = PAPER_SCENE_BOX
    path: Path = Path("<synthetic>")
    meta: dict = dataclasses.field(default_factory=lambda: {"robot": "widowx200"})


def make_synth(robot, n_poses=6, n_points=512, n_off=512, seed=0) -> SynthDataset:
    q = R.sample_qpos(robot, n_poses, seed)
    gt = R.make_gt_sdf(robot)
    grad = jax.jit(jax.vmap(jax.grad(gt), in_axes=(0, None)))
    rng = np.random.default_rng(seed)
    pts, nrm, offp, offd = [], [], [], []
    lo, hi = np.array(PAPER_SCENE_BOX[0]), np.array(PAPER_SCENE_BOX[1])
    for i, qi in enumerate(q):
        p, _ = R.sample_surface(robot, qi, n_points, seed=seed + i)
        g = np.asarray(grad(jnp.asarray(p), jnp.asarray(qi)))
        pts.append(p)
        nrm.append(g / np.linalg.norm(g, axis=-1, keepdims=True))
        near = p[rng.integers(0, n_points, n_off // 2)] + rng.normal(size=(n_off // 2, 3)) * 0.03
        uni = lo + rng.random((n_off - n_off // 2, 3)) * (hi - lo)
        o = np.concatenate([near, uni]).astype(np.float32)
        offp.append(o)
        offd.append(R.gt_sdf_numpy(robot, o, qi))
    n = n_poses
    split = {"train": list(range(n - 2)), "val": [n - 2], "test": [n - 1]}
    return SynthDataset(
        q,
        np.stack(pts),
        np.stack(nrm).astype(np.float32),
        np.stack(offp),
        np.stack(offd).astype(np.float32),
        split,
        robot.joint_names,
        np.arange(n),
    )
