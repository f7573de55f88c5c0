"""The self-model: a SIREN signed distance field F(C(x), K(a)) conditioned on joint angles.

`params` is a pytree {"net": Flax weights, "norm": normalisation}; `query_sdf(params, x, a)`
is the pure function other JAX code calls, in metres and radians. The architecture is read
back from the weights' shapes, so `params` alone is enough to evaluate the model.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import checkify

from vsm_jax.core.box import PAPER_SCENE_BOX as PAPER_SCENE_BOX
from vsm_jax.core.box import SceneBox
from vsm_jax.core.parts import PART_KEY, part_sdf
from vsm_jax.core.sine import sin as _sin


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    num_joints: int = 4  # J, the moved joints
    coord_width: int = 128  # coordinate net C: sine layers 3 -> coord_width
    coord_layers: int = 1
    kin_width: int = 128  # kinematic net K: sine layers J -> kin_width
    kin_layers: int = 4
    head_width: int = 256  # on concat(C, K): sine layers, then linear -> 1
    head_layers: int = 3
    omega0: float = 30.0  # SIREN frequency
    # the kinematic branch's own frequency (None: omega0, the paper's). Lower means joint-angle
    # features that vary slowly with the pose, for heads and fine-tuning that must generalise.
    kin_omega0: float | None = None
    matmul_dtype: str = "float32"  # "bfloat16" runs the matmuls in bf16 with f32 accumulation
    sine: str = (
        "exact"  # "fast": range-reduced polynomial (|error| < 2e-7), plain mul/add XLA can fuse
    )


def _siren_init(fan_in: int, first: bool, omega0: float):
    bound = 1.0 / fan_in if first else math.sqrt(6.0 / fan_in) / omega0

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _bias_init(fan_in: int):
    # PyTorch nn.Linear's default bias init, as in the SIREN reference code.
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class SineLayer(nn.Module):
    features: int
    first: bool
    omega0: float
    matmul_dtype: str = "float32"
    sine: str = "exact"

    @nn.compact
    def __call__(self, h, omega0, extra=None):
        """sin(omega0 (W [h, extra] + b)). `extra` (the pose's kinematic features) is given
        apart so that its product with W is computed once per pose, not once per point."""
        fan_in = h.shape[-1] + (0 if extra is None else extra.shape[-1])
        w = self.param(
            "kernel", _siren_init(fan_in, self.first, self.omega0), (fan_in, self.features)
        )
        b = self.param("bias", _bias_init(fan_in), (self.features,))
        # omega0 folded into the weights: one scale of W instead of one per activation.
        w = w * omega0
        bias = omega0 * b
        n = h.shape[-1]
        if extra is not None:
            bias = bias + _dot(extra, w[n:], self.matmul_dtype)
        return _sin(_dot(h, w[:n], self.matmul_dtype) + bias, self.sine)


def _dot(h, w, matmul_dtype):
    if matmul_dtype == "bfloat16":
        return jnp.dot(
            h.astype(jnp.bfloat16), w.astype(jnp.bfloat16), preferred_element_type=jnp.float32
        )
    return h @ w


class SelfModel(nn.Module):
    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        self.coord = [
            SineLayer(c.coord_width, i == 0, c.omega0, c.matmul_dtype, c.sine, name=f"coord_{i}")
            for i in range(c.coord_layers)
        ]
        kin_om = c.omega0 if c.kin_omega0 is None else c.kin_omega0
        self.kin = [
            SineLayer(c.kin_width, i == 0, kin_om, c.matmul_dtype, c.sine, name=f"kin_{i}")
            for i in range(c.kin_layers)
        ]
        self.head = [
            SineLayer(c.head_width, False, c.omega0, c.matmul_dtype, c.sine, name=f"head_{i}")
            for i in range(c.head_layers)
        ]
        self.out = nn.Dense(
            1,
            kernel_init=_siren_init(c.head_width, False, c.omega0),
            bias_init=_bias_init(c.head_width),
            name="out",
        )

    def kinematic(self, a_n, omega0):
        h = a_n
        for layer in self.kin:
            h = layer(h, omega0)
        return h

    def sdf(self, x_n, k, omega0):
        h = x_n
        for layer in self.coord:
            h = layer(h, omega0)
        h = self.head[0](h, omega0, extra=k)  # == layer(concat(C(x), k)), k's product per pose
        for layer in self.head[1:]:
            h = layer(h, omega0)
        return self.out(h)[..., 0]

    def __call__(self, x_n, a_n, omega0, kin_omega0=None):
        k = self.kinematic(a_n, omega0 if kin_omega0 is None else kin_omega0)
        return self.sdf(x_n, k, omega0)


def make_normalization(scene_box=PAPER_SCENE_BOX) -> dict:
    """Positions to [-1, 1] with ONE isotropic scale (so the output stays a true distance);
    joint angles divided by pi."""
    try:
        box = SceneBox.of(scene_box)
    except ValueError as e:
        raise ValueError(
            f"scene_box must be ((x,y,z)_min, (x,y,z)_max) with max > min; got {scene_box}"
        ) from e
    lo, hi = np.asarray(box.lo, np.float32), np.asarray(box.hi, np.float32)
    return {
        "center": jnp.asarray((lo + hi) / 2),
        "scale": jnp.asarray(2.0 / np.max(hi - lo), jnp.float32),  # 1 / largest half-extent
        "angle_scale": jnp.asarray(1.0 / np.pi, jnp.float32),
    }


def init_params(key, cfg: ModelConfig = ModelConfig(), scene_box=PAPER_SCENE_BOX) -> dict:
    """SIREN-initialised params from one dummy point and pose."""
    net = SelfModel(cfg).init(
        key, jnp.zeros((3,)), jnp.zeros((cfg.num_joints,)), cfg.omega0, cfg.kin_omega0
    )["params"]
    norm = make_normalization(scene_box)
    norm["omega0"] = jnp.asarray(cfg.omega0, jnp.float32)
    if cfg.kin_omega0 is not None:  # absent from the paper-config params (old checkpoints too)
        norm["kin_omega0"] = jnp.asarray(cfg.kin_omega0, jnp.float32)
    return {"net": net, "norm": norm}


def config_from_params(
    params: dict, matmul_dtype: str | None = None, sine: str | None = None
) -> ModelConfig:
    """Reads the architecture back from the weights' shapes (static under jit)."""
    net = params["net"]

    def count(prefix):
        return sum(1 for k in net if k.startswith(prefix + "_"))

    c, k, h = count("coord"), count("kin"), count("head")
    if min(c, k, h) == 0 or "out" not in net:
        raise ValueError(f"params do not look like a vsm_jax self-model (layers: {sorted(net)})")
    # (kin_omega0 is not read back: it is a value in params["norm"], applied at call time)
    return ModelConfig(
        num_joints=net["kin_0"]["kernel"].shape[0],
        coord_width=net["coord_0"]["kernel"].shape[1],
        coord_layers=c,
        kin_width=net["kin_0"]["kernel"].shape[1],
        kin_layers=k,
        head_width=net["head_0"]["kernel"].shape[1],
        head_layers=h,
        matmul_dtype=matmul_dtype or "float32",
        sine=sine or "exact",
    )


def num_params(params: dict) -> int:
    return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(params["net"])))


def _module(params, matmul_dtype=None, sine=None) -> SelfModel:
    return SelfModel(config_from_params(params, matmul_dtype, sine))


def kinematic_features(params: dict, a, matmul_dtype: str | None = None, sine: str | None = None):
    """The kinematic branch K(a): a f32[J] radians -> f32[kin_width]. The end-effector head
    of the planners sits on these frozen features."""
    n = params["norm"]
    return _module(params, matmul_dtype, sine).apply(
        {"params": params["net"]},
        a * n["angle_scale"],
        n.get("kin_omega0", n["omega0"]),
        method=SelfModel.kinematic,
    )


def sdf_from_features(params: dict, x, k, matmul_dtype: str | None = None, sine: str | None = None):
    """F(C(x), k) in metres for precomputed kinematic features k (one pose, any points)."""
    n = params["norm"]
    x_n = (x - n["center"]) * n["scale"]
    f_n = _module(params, matmul_dtype, sine).apply(
        {"params": params["net"]}, x_n, k, n["omega0"], method=SelfModel.sdf
    )
    f = f_n / n["scale"]
    if PART_KEY in params:  # a rigid part fitted after a topology change (resilience.parts)
        f = jnp.minimum(f, part_sdf(params[PART_KEY], x, k))
    return f


def sdf_at_points(params: dict, x, k, matmul_dtype: str | None = None, sine: str | None = None):
    """F at points x (P, 3) metres for one pose's kinematic features k -> (P,) metres."""
    return jax.vmap(lambda xi: sdf_from_features(params, xi, k, matmul_dtype, sine))(x)


def pose_field(params: dict, a, matmul_dtype: str | None = None, sine: str | None = None):
    """The field of one pose as a function of points, x (P, 3) -> (P,) metres: features
    first, then points, so the kinematic branch runs once for every point set it is
    applied to."""
    k = kinematic_features(params, a, matmul_dtype, sine)
    return lambda x: sdf_at_points(params, x, k, matmul_dtype, sine)


def query_sdf(params: dict, x, a, matmul_dtype: str | None = None, sine: str | None = None):
    """Signed distance (metres, negative inside) of the robot body at x f32[3] (metres, robot
    base frame) for joint angles a f32[J] (radians). Pure; jit/vmap/grad in x and a.
    `jax.vmap(query_sdf, in_axes=(None, 0, None))` evaluates the kinematic branch once."""
    k = kinematic_features(params, a, matmul_dtype, sine)
    return sdf_from_features(params, x, k, matmul_dtype, sine)


# The model's domain (where it was trained and may be trusted), stored in params["norm"]: the
# scene box in metres and the joint box in radians. Trained and shipped models carry it.
DOMAIN_KEYS = ("box_min", "box_max", "joint_lower", "joint_upper")
DOMAIN_TOL = 1e-4  # metres / radians of slack at the boxes' faces (float rounding, grid ends)


def with_domain(params: dict, scene_box, joint_lower, joint_upper) -> dict:
    """params with the model's domain stored in params["norm"] (read by check_query and
    query_sdf_checked): the scene box ((x,y,z)_min, (x,y,z)_max) in metres and the joint
    box (lower, upper) f32[J] in radians."""
    J = params["net"]["kin_0"]["kernel"].shape[0]
    lo, hi = (np.asarray(b, np.float32) for b in scene_box)
    jl, ju = np.asarray(joint_lower, np.float32), np.asarray(joint_upper, np.float32)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(
            f"scene box must be ((x,y,z)_min, (x,y,z)_max), max > min; got {scene_box}"
        )
    if jl.shape != (J,) or ju.shape != (J,) or not np.all(ju >= jl):
        raise ValueError(
            f"joint box must be lower, upper f32[{J}] radians with upper >= lower; got "
            f"{jl.tolist()}, {ju.tolist()}"
        )
    dom = dict(zip(DOMAIN_KEYS, (lo, hi, jl, ju)))
    return {**params, "norm": {**params["norm"], **{k: jnp.asarray(v) for k, v in dom.items()}}}


def model_domain(params: dict) -> dict | None:
    """The domain stored in params (DOMAIN_KEYS -> arrays), or None for params without one
    (e.g. fresh from init_params)."""
    n = params["norm"]
    return {k: n[k] for k in DOMAIN_KEYS} if all(k in n for k in DOMAIN_KEYS) else None


def _fmt(v) -> str:
    return "(" + ", ".join(f"{float(t):.4g}" for t in np.ravel(v)) + ")"


def check_query(params: dict, x, a) -> None:
    """The checked door to the model, eager (concrete inputs): raises ValueError naming the
    problem unless x f32[..., 3] is metres inside the model's scene box and a f32[..., J]
    radians inside its joint box, both real numbers, finite. The boxes are checked when
    params carry the domain (every trained or shipped model does). `query_sdf` itself stays
    pure and unchecked; under jit use `query_sdf_checked` with jax.experimental.checkify."""
    J = params["net"]["kin_0"]["kernel"].shape[0]
    x, a = np.asarray(x), np.asarray(a)
    for name, v in (("x", x), ("joint angles", a)):
        if v.dtype == bool or not (
            np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)
        ):
            raise ValueError(f"{name} must be real numbers (float32); got dtype {v.dtype}")
    if x.shape[-1:] != (3,):
        raise ValueError(f"x must have shape (..., 3) in metres; got {x.shape}")
    if a.shape[-1:] != (J,):
        raise ValueError(f"joint angles must have shape (..., {J}) in radians; got {a.shape}")
    for name, v in (("x", x), ("joint angles", a)):
        if not np.all(np.isfinite(v)):
            bad = np.argwhere(~np.isfinite(v))[0]
            raise ValueError(f"{name} contain NaN or infinite values (at index {tuple(bad)})")
    dom = model_domain(params)
    if dom is None:
        return
    jl, ju = np.asarray(dom["joint_lower"]), np.asarray(dom["joint_upper"])
    out = (a < jl - DOMAIN_TOL) | (a > ju + DOMAIN_TOL)
    if np.any(out):
        idx = tuple(np.argwhere(out)[0])
        j = idx[-1]
        hint = " (degrees passed as radians?)" if abs(float(a[idx])) > 2 * np.pi else ""
        raise ValueError(
            f"joint {j} angle {float(a[idx]):.4g} rad is outside the model's joint box "
            f"[{float(jl[j]):.4g}, {float(ju[j]):.4g}] rad{hint}"
        )
    lo, hi = np.asarray(dom["box_min"]), np.asarray(dom["box_max"])
    out = np.any((x < lo - DOMAIN_TOL) | (x > hi + DOMAIN_TOL), axis=-1)
    if np.any(out):
        idx = tuple(np.argwhere(out)[0])
        raise ValueError(
            f"x {_fmt(x[idx])} m is outside the model's scene box {_fmt(lo)}..{_fmt(hi)} m"
        )


def query_sdf_checked(params: dict, x, a, matmul_dtype: str | None = None, sine: str | None = None):
    """`query_sdf` with its inputs checked inside the trace (jit/vmap-able), through
    jax.experimental.checkify: shapes statically (ValueError), then finiteness, the joint box
    and the scene box as checkify checks. Run it functionalised:

        err, d = checkify.checkify(jax.jit(query_sdf_checked))(params, x, a); err.throw()
    """
    J = params["net"]["kin_0"]["kernel"].shape[0]
    x, a = jnp.asarray(x), jnp.asarray(a)
    if x.shape != (3,) or a.shape != (J,):
        raise ValueError(
            f"query_sdf takes x (3,) metres and a ({J},) radians (vmap for batches); got "
            f"{x.shape} and {a.shape}"
        )
    for name, v in (("x", x), ("joint angles", a)):
        if not (jnp.issubdtype(v.dtype, jnp.floating) or jnp.issubdtype(v.dtype, jnp.integer)):
            raise ValueError(f"{name} must be real numbers (float32); got dtype {v.dtype}")
    checkify.check(jnp.all(jnp.isfinite(x)), "x contains NaN or infinite values: {x}", x=x)
    checkify.check(
        jnp.all(jnp.isfinite(a)), "joint angles contain NaN or infinite values: {a}", a=a
    )
    dom = model_domain(params)
    if dom is not None:
        inside = (a >= dom["joint_lower"] - DOMAIN_TOL) & (a <= dom["joint_upper"] + DOMAIN_TOL)
        checkify.check(jnp.all(inside), "joint angles {a} rad outside the model's joint box", a=a)
        inside = (x >= dom["box_min"] - DOMAIN_TOL) & (x <= dom["box_max"] + DOMAIN_TOL)
        checkify.check(jnp.all(inside), "x {x} m outside the model's scene box", x=x)
    return query_sdf(params, x, a, matmul_dtype, sine)
