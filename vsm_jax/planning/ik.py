"""Tasks 1 and 2: touch a sphere by projected gradient descent through a frozen SDF.

The core is pure and unbatched in the target: `make_touch_solver(...)` returns
`solve(key, target) -> Solution`, optimising B candidates in parallel for `iters` Adam steps
inside one `lax.scan`; callers jit it (or vmap it over targets). `sdf_fn(x f32[3], q f32[J])`
is any signed distance field in metres: the learned `partial(query_sdf, params)` or the
exact `make_gt_sdf(robot)`; `ee_fn(q) -> f32[3]` an end-effector predictor.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vsm_jax.core.safemath import safe_norm
from vsm_jax.planning.targets import sphere_surface_points

SdfFn = Callable[[jax.Array, jax.Array], jax.Array]


def project(q, lower, upper):
    """Projection onto the joint-limit box."""
    return jnp.clip(q, lower, upper)


# --------------------------------------------------------------------------- objectives
# Each objective(q, target) -> f32[] for one candidate; target = (centre f32[3], radius f32[]).


def paper_objective(sdf_fn: SdfFn, num_points: int = 32):
    """The paper's: the SDF summed (here averaged, the same minimiser) over points on the
    sphere's surface. It is unbounded below, so it pulls the body into the sphere."""
    unit = jnp.asarray(sphere_surface_points(num_points))

    def objective(q, target):
        c, r = target
        pts = c + r * unit
        return jnp.mean(jax.vmap(sdf_fn, in_axes=(0, None))(pts, q))

    return objective


def metric_objective(sdf_fn: SdfFn):
    """What a true distance field allows: the gap sdf(centre) - radius driven to zero."""

    def objective(q, target):
        c, r = target
        return jnp.square(sdf_fn(c, q) - r)

    return objective


def ee_objective(sdf_fn: SdfFn, ee_fn, w_ee: float = 0.8, w_sdf: float = 0.2):
    """Task 2: 0.8 * (end-effector gap)^2 + 0.2 * (body gap)^2. The end-effector term puts the
    gripper tip on the sphere's surface; the SDF term keeps the rest of the body from cutting
    into it (at the optimum the body's closest point to the centre is the tip, at r)."""

    def objective(q, target):
        c, r = target
        ee_gap = safe_norm(ee_fn(q) - c) - r
        return w_ee * jnp.square(ee_gap) + w_sdf * jnp.square(sdf_fn(c, q) - r)

    return objective


def body_gap(sdf_fn: SdfFn):
    """Predicted distance between the body and the sphere (metres)."""
    return lambda q, target: sdf_fn(target[0], q) - target[1]


def ee_gap(ee_fn):
    """Predicted distance between the end effector and the sphere's surface (metres)."""
    return lambda q, target: safe_norm(ee_fn(q) - target[0]) - target[1]


# --------------------------------------------------------------------------- solver


class Solution(NamedTuple):
    qpos: jax.Array  # f32[J] the best candidate by predicted objective
    objective: jax.Array  # f32[] its objective
    predicted_distance: jax.Array  # f32[] its predicted gap (metres)
    candidates: jax.Array  # f32[B, J] all candidates after the last step
    objectives: jax.Array  # f32[B]


def make_touch_solver(
    objective,
    lower,
    upper,
    num_inits: int = 2048,
    iters: int = 500,
    lr: float = 0.05,
    gap_fn=None,
    init_qpos=None,
    init_fn=None,
    rank_fn=None,
):
    """Returns the pure solve(key, target) -> Solution. Candidates start uniform in the joint
    box (plus `init_qpos`, e.g. the home pose, as the first candidates), or where
    `init_fn(key, target, num_inits) -> (num_inits, J)` puts them (`contact.screened_init`);
    Adam with a cosine decay; every step is projected back onto the box. The answer is the
    candidate with the lowest objective, or the lowest `rank_fn(q, target)` where given."""
    lower = jnp.asarray(lower, jnp.float32)
    upper = jnp.asarray(upper, jnp.float32)
    opt = optax.adam(optax.cosine_decay_schedule(lr, iters, alpha=0.01))
    per_candidate = jax.vmap(objective, in_axes=(0, None))
    # Candidates are independent, so the gradient of the sum is each one's own gradient.
    grad_total = jax.grad(lambda q, t: jnp.sum(per_candidate(q, t)))
    fixed = None if init_qpos is None else jnp.asarray(np.atleast_2d(init_qpos), jnp.float32)

    def solve(key, target) -> Solution:
        c, r = target
        target = (jnp.asarray(c, jnp.float32), jnp.asarray(r, jnp.float32))
        if init_fn is not None:
            q0 = project(init_fn(key, target, num_inits), lower, upper)
        else:
            q0 = jax.random.uniform(key, (num_inits, lower.shape[0]), minval=lower, maxval=upper)
            if fixed is not None:
                q0 = q0.at[: fixed.shape[0]].set(fixed)

        def step(carry, _):
            q, state = carry
            g = grad_total(q, target)
            g = jnp.where(jnp.isfinite(g), g, 0.0)  # one bad candidate must not poison Adam
            updates, state = opt.update(g, state, q)
            return (project(optax.apply_updates(q, updates), lower, upper), state), None

        (q, _), _ = jax.lax.scan(step, (q0, opt.init(q0)), None, length=iters)
        obj = per_candidate(q, target)
        obj = jnp.where(jnp.isfinite(obj), obj, jnp.inf)
        rank = obj if rank_fn is None else jax.vmap(rank_fn, in_axes=(0, None))(q, target)
        best = jnp.argmin(jnp.where(jnp.isfinite(rank), rank, jnp.inf))
        gap = (gap_fn or objective)(q[best], target)
        return Solution(q[best], obj[best], gap, q, obj)

    return solve
