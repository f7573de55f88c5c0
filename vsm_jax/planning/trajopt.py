"""Task 3 on the accelerator: many joint-space trajectories optimised at once through the
self-model, then certified edge by edge before one is returned.

A trajectory is T states x_0 = start, ..., x_{T-1} = goal joined by straight segments. Seeds:
for each goal, the straight line and lines through a few sampled via-points (uniform in the
joint box, or near the straight line's middle). All seeds of all goals descend together
(Adam, one `lax.while_loop` of fixed-size chunks, stopping once a seed is feasible) on

    w_col * sum_t max(need_t - c(x_t), 0)^2  +  w_len * (T - 1) * sum_t |x_{t+1} - x_t|^2,

projected onto the joint box after every step. c(x) is the clearance (the SDF minimised over
the obstacle's surface points). need_t is what conservative advancement (`rrt` module) asks
of a state for both of its segments to be certified in one step: tau + margin plus half the
largest body displacement sum_j r_j |dq_j| of its two segments, plus a slack that keeps the
optimum off the boundary. A state meeting need_t (slack 0) certifies half of each segment
beside it, so a trajectory whose states all meet it is certified by construction; the
caller still runs the certifier on the chosen one. The energy term spreads the states evenly
and shortens the path; near the obstacle the collision term pulls states together, where
short segments are what certification needs.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vsm_jax.core.safemath import safe_norm
from vsm_jax.planning.targets import cube_surface_points


@dataclasses.dataclass(frozen=True)
class TrajOptConfig:
    waypoints: int = 16  # T, states per trajectory including start and goal
    via_seeds: int = 3  # seeds through a sampled via-point, per goal (plus the straight line)
    iters: int = 60  # most Adam steps
    check_every: int = 10  # steps between feasibility checks (the loop stops at the first)
    lr: float = 0.05  # Adam step (radians)
    w_col: float = 1e4  # collision term weight
    w_len: float = 1.0  # path energy weight
    slack: float = 0.01  # metres of clearance above what certification needs, while optimising
    via_spread: float = 0.8  # radians: std of the via-points drawn near the straight line


class TrajResult(NamedTuple):
    paths: jax.Array  # f32[N, T, J] every seed after the last step
    feasible: jax.Array  # bool[N] all states meet what certification needs (slack 0)
    length: jax.Array  # f32[N] joint-space length (radians)
    best: jax.Array  # i32[] the shortest feasible seed (or the least violating)
    steps: jax.Array  # i32[] Adam steps taken


def seed_paths(key, start, goals, lower, upper, cfg: TrajOptConfig):
    """(G * (1 + via_seeds), T, J): per goal the straight line, then via-point lines (the
    first half of the via-points uniform in the joint box, the rest near the middle)."""
    T = cfg.waypoints
    G, J = goals.shape
    t = jnp.linspace(0.0, 1.0, T)[:, None]
    straight = start + t[None] * (goals[:, None] - start)  # (G, T, J)
    if cfg.via_seeds == 0:
        return straight
    k1, k2 = jax.random.split(key)
    n_uni = (cfg.via_seeds + 1) // 2
    uni = jax.random.uniform(k1, (G, n_uni, J), minval=lower, maxval=upper)
    mid = 0.5 * (start + goals)[:, None]
    near = mid + cfg.via_spread * jax.random.normal(k2, (G, cfg.via_seeds - n_uni, J))
    via = jnp.clip(jnp.concatenate([uni, near], axis=1), lower, upper)  # (G, V, J)
    # piecewise linear start -> via -> goal, the via-point half way
    first = start + jnp.clip(2 * t, 0, 1)[None, None] * (via[..., None, :] - start)
    second = via[..., None, :] + jnp.clip(2 * t - 1, 0, 1)[None, None] * (
        goals[:, None, None] - via[..., None, :]
    )
    bent = jnp.where(t[None, None] <= 0.5, first, second)  # (G, V, T, J)
    return jnp.concatenate([straight[:, None], bent], axis=1).reshape(-1, T, J)


def make_trajopt(clearance_fn, lever, lower, upper, tau: float, margin: float, cfg: TrajOptConfig):
    """Returns the pure optimise(key, start f32[J], goals f32[G, J]) -> TrajResult.
    `clearance_fn(q f32[J]) -> f32[]` (metres); `lever` f32[J] (`rrt.lever_arms`)."""
    lever = jnp.asarray(lever, jnp.float32)
    lower = jnp.asarray(lower, jnp.float32)
    upper = jnp.asarray(upper, jnp.float32)
    batch_clear = jax.vmap(jax.vmap(clearance_fn))
    opt = optax.adam(cfg.lr)
    chunks = max(1, -(-cfg.iters // cfg.check_every))

    def need(full):
        """What each state needs for both of its segments to certify in one step."""
        speed = jnp.abs(full[:, 1:] - full[:, :-1]) @ lever  # (N, T-1) metres of body motion
        pad = jnp.zeros_like(speed[:, :1])
        half = 0.5 * jnp.maximum(jnp.concatenate([pad, speed], 1), jnp.concatenate([speed, pad], 1))
        return tau + margin + half

    def optimise(key, start, goals):
        start = jnp.asarray(start, jnp.float32)
        goals = jnp.asarray(goals, jnp.float32)
        x0 = seed_paths(key, start, goals, lower, upper, cfg)
        N, T, _ = x0.shape
        # the fixed ends' clearance, once (the goal differs per seed: G groups of seeds)
        c_start = clearance_fn(start)
        c_goal = jnp.repeat(jax.vmap(clearance_fn)(goals), N // goals.shape[0])

        def assemble(inner):
            return jnp.concatenate([x0[:, :1], inner, x0[:, -1:]], axis=1)

        def violation(inner, slack):
            full = assemble(inner)
            c = jnp.concatenate(
                [
                    jnp.broadcast_to(c_start, (N, 1)),
                    batch_clear(inner),
                    c_goal[:, None],
                ],
                axis=1,
            )
            return jnp.maximum(need(full) + slack - c, 0.0), full

        def cost(inner):
            v, full = violation(inner, cfg.slack)
            seg = full[:, 1:] - full[:, :-1]
            energy = (T - 1) * jnp.sum(seg * seg, axis=(1, 2))
            return jnp.sum(cfg.w_col * jnp.sum(v * v, axis=1) + cfg.w_len * energy)

        grad = jax.grad(cost)

        def step(carry, _):
            inner, state = carry
            g = grad(inner)
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            u, state = opt.update(g, state, inner)
            return (jnp.clip(optax.apply_updates(inner, u), lower, upper), state), None

        def feasible_of(inner):
            v, _ = violation(inner, 0.0)
            return jnp.all(v <= 0.0, axis=1)

        def cond(s):
            inner, _, k, done = s
            return (k < chunks) & ~done

        def body(s):
            inner, state, k, _ = s
            (inner, state), _ = jax.lax.scan(step, (inner, state), None, length=cfg.check_every)
            return inner, state, k + 1, jnp.any(feasible_of(inner))

        inner0 = x0[:, 1:-1]
        init = (inner0, opt.init(inner0), jnp.int32(0), jnp.any(feasible_of(inner0)))
        inner, _, k, _ = jax.lax.while_loop(cond, body, init)
        full = assemble(inner)
        v, _ = violation(inner, 0.0)
        ok = jnp.all(v <= 0.0, axis=1)
        length = jnp.sum(jnp.linalg.norm(full[:, 1:] - full[:, :-1], axis=-1), axis=1)
        score = jnp.where(ok, length, 1e6 + jnp.sum(v, axis=1))
        return TrajResult(full, ok, length, jnp.argmin(score), k * cfg.check_every)

    return optimise


def make_fast_clearance(sdf_fn, cube, per_edge: int = 4, trace_steps: int = 0):
    """clearance(q f32[J]) -> f32[] for the optimiser: the SDF minimised over a grid on the
    cube's faces (`cube_surface_points(cube, per_edge)`), whose derivative in q flows only
    through the minimising point (Danskin: the derivative of a minimum is the derivative at
    its minimiser, so every other point needs a forward pass only), then optionally
    `trace_steps` sphere-tracing steps from that point, x <- clip(x - f(x) grad_x f(x)),
    towards the body's closest point while staying in the solid cube (positions held fixed
    under the derivative in q too). The certifier keeps its own point set and threshold."""
    pts = jnp.asarray(cube_surface_points(cube, per_edge), jnp.float32)
    lo = jnp.asarray(cube.center, jnp.float32) - cube.half_size
    hi = jnp.asarray(cube.center, jnp.float32) + cube.half_size
    value_and_grad_x = jax.value_and_grad(sdf_fn, argnums=0)

    def clearance(q):
        d = jax.vmap(sdf_fn, in_axes=(0, None))(pts, jax.lax.stop_gradient(q))
        x = pts[jnp.argmin(d)]
        if trace_steps:

            def trace(x, _):
                v, g = value_and_grad_x(x, q)
                g = g / jnp.maximum(safe_norm(g), 1e-6)
                x2 = jnp.clip(x - v * g, lo, hi)
                return jnp.where(sdf_fn(x2, q) < v, x2, x), None  # never worse

            x, _ = jax.lax.scan(trace, x, None, length=trace_steps)
        return sdf_fn(jax.lax.stop_gradient(x), q)

    return clearance


def pad_goals(goals, num: int) -> np.ndarray:
    """(num, J) goals: the given ones (G >= 1, in order of preference), the first repeated to
    fill a fixed shape (one compiled optimiser whatever the count)."""
    goals = np.atleast_2d(np.asarray(goals, np.float32))
    if len(goals) == 0:
        raise ValueError("need at least one goal state")
    if len(goals) >= num:
        return goals[:num]
    return np.concatenate([goals, np.repeat(goals[:1], num - len(goals), axis=0)])
