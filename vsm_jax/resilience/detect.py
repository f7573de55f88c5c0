"""Detect: the model's prediction error on observations at the COMMANDED angles, against a
threshold calibrated on intact held-out poses (`calibrate`, `detect`).

A "model" here and in the later stages is either self-model params (a dict from
`load_checkpoint`) or any pure SDF `sdf(x f32[3], a f32[J]) -> f32[]` (e.g.
`robot.make_gt_sdf`, the oracle of the tests). The cores are pure JAX; jit happens at the
entry points, cached per model kind and config so repeated calls do not recompile.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import pose_field
from vsm_jax.resilience.observe import Observation, subsample


def is_params(model) -> bool:
    return isinstance(model, dict) and "net" in model


def model_field(model, matmul_dtype: str | None = None):
    """(field, p, cache key): field(p, a) is the model's SDF of one pose as a function of
    points (P, 3) -> (P,) metres (`core.model.pose_field` for params: the pose's features
    once), p the arrays it reads (passed to jit, not baked in)."""
    if is_params(model):
        return (lambda p, a: pose_field(p, a, matmul_dtype)), model, ("params", matmul_dtype)
    if callable(model):
        return (
            (lambda p, a: lambda x: jax.vmap(model, in_axes=(0, None))(x, a)),
            None,
            ("fn", id(model)),  # the cached jit holds `model`: its id stays its own
        )
    raise ValueError("model must be self-model params (a dict with 'net') or a function sdf(x, a)")


_JIT: dict = {}


def jitted(key, make):
    """make() once per key: compiled functions shared by repeated calls."""
    if key not in _JIT:
        _JIT[key] = make()
    return _JIT[key]


def batched(fn, arrays, chunk):
    """fn over the leading axis in fixed-size chunks (last one padded): a few compiled shapes."""
    n = len(arrays[0])
    pad = (-n) % chunk
    arrays = [np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in arrays]
    outs = [fn(*[jnp.asarray(a[i : i + chunk]) for a in arrays]) for i in range(0, n + pad, chunk)]
    return jax.tree_util.tree_map(lambda *o: np.concatenate([np.asarray(x) for x in o])[:n], *outs)


@dataclasses.dataclass(frozen=True)
class DetectConfig:
    points: int = 2048  # cloud points per pose the error is measured on
    tail: float = 0.1  # the "tail" error: mean |SDF| of the worst 10% of points
    stat: str = "tail"  # which per-pose error the flag uses: "tail" (local damage shows) or "mean"
    margin: float = 1.5  # threshold = margin x the worst intact set's mean (see `calibrate`)
    chunk: int = 8  # poses per jitted call


def _pose_errors_core(field, p, pts, a, tail: float):
    """Mean and tail-mean |SDF| of the model at one cloud's points for joint angles a."""
    d = jnp.abs(field(p, a)(pts))
    n_tail = max(1, int(round(tail * pts.shape[0])))
    worst = jax.lax.top_k(d, n_tail)[0]
    return jnp.mean(d), jnp.mean(worst)


def _off_error_core(field, p, x, d_obs, a):
    """Mean |f - d| at observed free-space samples: a field near zero everywhere scores well
    on surface points alone, not here."""
    return jnp.mean(jnp.abs(field(p, a)(x) - d_obs))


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
    field, p, key = model_field(model)
    points = np.asarray(points, np.float32)
    angles = np.asarray(angles, np.float32)
    if points.ndim != 3 or len(points) != len(angles):
        raise ValueError(
            f"points must be (n, P, 3) with one pose per cloud; got {points.shape}, angles {angles.shape}"
        )
    fn = jitted(
        ("err", key, cfg.tail),
        lambda: jax.jit(
            jax.vmap(
                lambda p, x, a: _pose_errors_core(field, p, x, a, cfg.tail),
                in_axes=(None, 0, 0),
            )
        ),
    )
    clouds = np.stack([subsample(c, cfg.points, seed + i) for i, c in enumerate(points)])
    mean, tailv = batched(functools.partial(fn, p), [clouds, angles], cfg.chunk)
    out = {"mean": mean, "tail": tailv}
    if off_points is not None:
        off = jitted(
            ("off", key),
            lambda: jax.jit(
                jax.vmap(
                    lambda p, x, d, a: _off_error_core(field, p, x, d, a),
                    in_axes=(None, 0, 0, 0),
                )
            ),
        )
        rng = np.random.default_rng(seed)
        idx = rng.integers(0, off_points.shape[1], cfg.points)
        out["off"] = batched(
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
