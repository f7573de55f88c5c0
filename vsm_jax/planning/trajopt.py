"""Task 3 on the accelerator: many joint-space trajectories optimised at once through the
self-model, then certified edge by edge before one is returned.

A trajectory is T states x_0 = start, ..., x_{T-1} = goal joined by straight segments. Seeds:
for each goal, the straight line and lines through the few best of a pool of one or two
via-points (the corners that turn the base joint alone, first or last; sampled ones,
uniform in the joint box or near the straight line's middle), scored in one batched
forward pass by how far their states fall inside the obstacle. All seeds of all goals descend together
(Adam, one `lax.while_loop` of fixed-size chunks, stopping once a seed is feasible) on

    w_col * sum_t max(need_t - c(x_t), 0)^2  +  w_len * (T - 1) * sum_t |x_{t+1} - x_t|^2,

projected onto the joint box after every step. c(x) is the clearance (the SDF minimised over
the obstacle's surface points). need_t comes from conservative advancement (`rrt` module): tau +
margin plus speed_factor times half the largest body displacement sum_j r_j |dq_j| of its
two segments, plus a slack that keeps the optimum off the boundary. With speed_factor 1 a
state meeting it certifies half of each segment beside it (a trajectory whose states all
meet it is certified in one step per edge); below 1 the certifier subdivides where states
are closer. The caller runs the certifier on the best seeds before returning one. The energy term spreads the states evenly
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
    speed_factor: float = 0.5  # share of the half-segment body motion a state's need includes (1: one-step certificates)
    via_spread: float = 0.8  # radians: std of the via-points drawn near the straight line
    via_pool: int = 64  # via-points scored per goal before the best via_seeds are kept
    score_states: int = 12  # states per seed path when scoring via-points
    score_grid: int = 3  # lattice points per cube edge of the scoring clearance


class TrajResult(NamedTuple):
    paths: jax.Array  # f32[N, T, J] every seed after the last step
    feasible: jax.Array  # bool[N] every state meets its need (slack 0)
    clear: jax.Array  # bool[N] every state clears tau + margin (the certifier may subdivide)
    length: jax.Array  # f32[N] joint-space length (radians)
    order: (
        jax.Array
    )  # i32[N] seeds best first: feasible, then clear, by length; then the least short
    steps: jax.Array  # i32[] Adam steps taken


def _through(start, via, goals, t):
    """Piecewise linear start -> via_1 -> via_2 -> goal at parameters 0, 1/3, 2/3, 1:
    via (G, V, 2, J), goals (G, J), t (S, 1) in [0, 1] -> (G, V, S, J)."""
    G, V = via.shape[:2]
    knots = jnp.concatenate(
        [
            jnp.broadcast_to(start, (G, V, 1, start.shape[-1])),
            via,
            jnp.broadcast_to(goals[:, None, None], (G, V, 1, goals.shape[-1])),
        ],
        axis=2,
    )  # (G, V, 4, J)
    u = 3.0 * t[:, 0]
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, 2)
    w = (u - i)[None, None, :, None]
    return knots[:, :, i] + w * (knots[:, :, i + 1] - knots[:, :, i])


def via_pool(key, start, goals, lower, upper, cfg: TrajOptConfig):
    """(G, via_pool, 2, J) via-point pairs per goal: the two corners that move the first
    joint (an arm's base rotation) alone, first or last; then random single via-points
    (both of a pair the same: half uniform in the joint box, half near the straight line's
    middle) and random pairs (uniform)."""
    G, J = goals.shape
    first = jnp.broadcast_to(start, goals.shape).at[:, 0].set(goals[:, 0])
    last = goals.at[:, 0].set(start[0])
    n_rand = max(cfg.via_pool - 2, 0)
    n_pair = n_rand // 2
    n_single = n_rand - n_pair
    k1, k2, k3 = jax.random.split(key, 3)
    n_uni = (n_single + 1) // 2
    uni = jax.random.uniform(k1, (G, n_uni, J), minval=lower, maxval=upper)
    mid = 0.5 * (start + goals)[:, None]
    near = mid + cfg.via_spread * jax.random.normal(k2, (G, n_single - n_uni, J))
    single = jnp.concatenate([first[:, None], last[:, None], uni, near], axis=1)
    pairs = jax.random.uniform(k3, (G, n_pair, 2, J), minval=lower, maxval=upper)
    pool = jnp.concatenate([jnp.repeat(single[:, :, None], 2, axis=2), pairs], axis=1)
    return jnp.clip(pool[:, : max(cfg.via_pool, 2)], lower, upper)


def seed_paths(key, start, goals, lower, upper, cfg: TrajOptConfig, score_fn=None):
    """(G * (1 + via_seeds), T, J): per goal the straight line, then the lines through the
    via_seeds best via-point pairs of `via_pool` by `score_fn(states (..., S, J)) -> (...)`
    (lower is better; e.g. how far the seed's states fall inside the obstacle; without
    one, the pool's first ones)."""
    T = cfg.waypoints
    G, J = goals.shape
    t = jnp.linspace(0.0, 1.0, T)[:, None]
    straight = start + t[None] * (goals[:, None] - start)  # (G, T, J)
    if cfg.via_seeds == 0:
        return straight
    pool = via_pool(key, start, goals, lower, upper, cfg)
    if score_fn is not None and pool.shape[1] > cfg.via_seeds:
        ts = jnp.linspace(0.0, 1.0, cfg.score_states)[:, None]
        score = score_fn(_through(start, pool, goals, ts))  # (G, V)
        _, idx = jax.lax.top_k(-score, cfg.via_seeds)
        via = jnp.take_along_axis(pool, idx[..., None, None], axis=1)
    else:
        via = pool[:, : cfg.via_seeds]
    bent = _through(start, via, goals, t)  # (G, V, T, J)
    return jnp.concatenate([straight[:, None], bent], axis=1).reshape(-1, T, J)


def make_trajopt(
    distances_fn,
    lever,
    lower,
    upper,
    tau: float,
    margin: float,
    cfg: TrajOptConfig,
    score_clearance_fn=None,
):
    """Returns the pure optimise(key, start f32[J], goals f32[G, J]) -> TrajResult.
    `distances_fn(q f32[J]) -> f32[K]`: the SDF at K obstacle points (metres; their minimum
    is the clearance, each one below what a state needs is penalised:
    `make_obstacle_distances`); `lever` f32[J] (`rrt.lever_arms`);
    `score_clearance_fn(q) -> f32[]`, a cheap clearance for scoring via-points (forward
    passes only; default: the minimum of distances_fn)."""
    lever = jnp.asarray(lever, jnp.float32)
    lower = jnp.asarray(lower, jnp.float32)
    upper = jnp.asarray(upper, jnp.float32)
    batch_dist = jax.vmap(jax.vmap(distances_fn))

    def cheap(q):
        return score_clearance_fn(q) if score_clearance_fn else jnp.min(distances_fn(q))

    def score_fn(states):
        """How far a seed's states fall short of a clear state's clearance (forward only)."""
        flat = jax.lax.stop_gradient(states.reshape(-1, states.shape[-1]))
        c = jax.vmap(cheap)(flat).reshape(states.shape[:-1])
        short = jnp.maximum(tau + margin + cfg.slack - c, 0.0)
        return jnp.sum(short * short, axis=-1)

    opt = optax.adam(cfg.lr)
    chunks = max(1, -(-cfg.iters // cfg.check_every))

    def need(full):
        """What each state needs for both of its segments to certify in one step."""
        speed = jnp.abs(full[:, 1:] - full[:, :-1]) @ lever  # (N, T-1) metres of body motion
        pad = jnp.zeros_like(speed[:, :1])
        half = 0.5 * jnp.maximum(jnp.concatenate([pad, speed], 1), jnp.concatenate([speed, pad], 1))
        return tau + margin + cfg.speed_factor * half

    def optimise(key, start, goals):
        start = jnp.asarray(start, jnp.float32)
        goals = jnp.asarray(goals, jnp.float32)
        x0 = seed_paths(key, start, goals, lower, upper, cfg, score_fn)
        N, T, _ = x0.shape
        # the fixed ends' clearance, once (the goal differs per seed: G groups of seeds)
        c_ends = jnp.min(jax.vmap(distances_fn)(jnp.concatenate([start[None], goals])), -1)
        c_start, c_goal = c_ends[0], jnp.repeat(c_ends[1:], N // goals.shape[0])

        def assemble(inner):
            return jnp.concatenate([x0[:, :1], inner, x0[:, -1:]], axis=1)

        def distances(inner):
            """(N, T, K) every state's K obstacle distances (the ends': their clearance)."""
            d = batch_dist(inner)  # (N, T - 2, K)
            K = d.shape[-1]
            return jnp.concatenate(
                [
                    jnp.broadcast_to(c_start, (N, 1, K)),
                    d,
                    jnp.broadcast_to(c_goal[:, None, None], (N, 1, K)),
                ],
                axis=1,
            )

        def cost(inner):
            """(total, feasible (N,)): one evaluation of the field serves both."""
            full = assemble(inner)
            d = distances(inner)
            n = need(full)[..., None]
            v = jnp.maximum(n + cfg.slack - d, 0.0)
            seg = full[:, 1:] - full[:, :-1]
            energy = (T - 1) * jnp.sum(seg * seg, axis=(1, 2))
            total = jnp.sum(cfg.w_col * jnp.sum(v * v, axis=(1, 2)) + cfg.w_len * energy)
            return total, jnp.all(d >= n, axis=(1, 2))

        grad = jax.grad(cost, has_aux=True)

        def step(carry, _):
            inner, state, _ = carry
            g, feasible = grad(inner)
            g = jnp.where(jnp.isfinite(g), g, 0.0)
            u, state = opt.update(g, state, inner)
            inner = jnp.clip(optax.apply_updates(inner, u), lower, upper)
            return (inner, state, jnp.any(feasible)), None

        def cond(s):
            _, _, k, done = s
            return (k < chunks) & ~done

        def body(s):
            inner, state, k, _ = s
            (inner, state, done), _ = jax.lax.scan(
                step, (inner, state, jnp.bool_(False)), None, length=cfg.check_every
            )
            return inner, state, k + 1, done

        inner0 = x0[:, 1:-1]
        init = (inner0, opt.init(inner0), jnp.int32(0), jnp.bool_(False))
        inner, _, k, _ = jax.lax.while_loop(cond, body, init)
        full = assemble(inner)
        d = distances(inner)
        c = jnp.min(d, -1)
        ok = jnp.all(c >= need(full), axis=1)
        clear = jnp.all(c >= tau + margin, axis=1)
        # not feasible: the least shortfall below one-step certificates (what the certifier,
        # which may subdivide, is least likely to reject)
        speed = jnp.abs(full[:, 1:] - full[:, :-1]) @ lever
        one_step = jnp.maximum(0.5 * (speed - (c[:, 1:] - tau) - (c[:, :-1] - tau)), 0.0)
        short = jnp.sum(one_step, axis=1) + 10.0 * jnp.sum(jnp.maximum(tau + margin - c, 0), 1)
        length = jnp.sum(jnp.linalg.norm(full[:, 1:] - full[:, :-1], axis=-1), axis=1)
        score = jnp.where(ok, length, 1e3 + short)
        return TrajResult(full, ok, clear, length, jnp.argsort(score), k * cfg.check_every)

    return optimise


def cube_lattice(cube, per_edge: int) -> np.ndarray:
    """per_edge^3 points filling the solid cube (its faces and inside), (P, 3) metres."""
    t = np.linspace(-1.0, 1.0, per_edge)
    g = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    return (np.asarray(cube.center) + cube.half_size * g).astype(np.float32)


def make_obstacle_distances(sdf_fn, cube, per_edge: int = 4, trace_steps: int = 3, k: int = 8):
    """distances(q f32[J]) -> f32[k + 1] for the optimiser: the SDF at the k points of a
    lattice filling the solid cube (`cube_lattice`) where it is lowest, and at one point
    refined from the lowest. Their minimum is the clearance over the solid cube. Penalising
    all k (not only the minimum) pushes a link that went through the cube out of all of it:
    inside a body its SDF saturates at the link's half thickness, so the minimum alone
    cannot tell a graze from a link through the middle. Which points are lowest is chosen
    on forward passes only and held fixed under the derivative in q (Danskin: the derivative
    of a minimum is its derivative at the minimiser), so only k + 1 points are
    differentiated. The refinement: `trace_steps` steps x <- clip(x - (|f(x)| + 2 mm)
    grad_x f(x)), downhill in f and kept where they lower it (outside the body a distance
    field's step reaches its closest point; inside it goes deeper). The certifier keeps its
    own point set and threshold."""
    pts = jnp.asarray(cube_lattice(cube, per_edge), jnp.float32)
    k = min(k, pts.shape[0])
    lo = jnp.asarray(cube.center, jnp.float32) - cube.half_size
    hi = jnp.asarray(cube.center, jnp.float32) + cube.half_size
    value_and_grad_x = jax.value_and_grad(sdf_fn, argnums=0)

    def distances(q):
        q_sg = jax.lax.stop_gradient(q)
        d = jax.vmap(sdf_fn, in_axes=(0, None))(pts, q_sg)
        _, idx = jax.lax.top_k(-d, k)
        x = pts[idx[0]]
        if trace_steps:

            def trace(x, _):
                v, g = value_and_grad_x(x, q_sg)
                g = g / jnp.maximum(safe_norm(g), 1e-6)
                x2 = jnp.clip(x - (jnp.abs(v) + 0.002) * g, lo, hi)
                return jnp.where(sdf_fn(x2, q_sg) < v, x2, x), None  # never worse

            x, _ = jax.lax.scan(trace, x, None, length=trace_steps)
        chosen = jax.lax.stop_gradient(jnp.concatenate([pts[idx], x[None]]))
        return jax.vmap(sdf_fn, in_axes=(0, None))(chosen, q)

    return distances


def make_fast_clearance(sdf_fn, cube, per_edge: int = 4, trace_steps: int = 3):
    """clearance(q) -> f32[]: the minimum of `make_obstacle_distances` (the solid cube)."""
    dist = make_obstacle_distances(sdf_fn, cube, per_edge, trace_steps, k=1)
    return lambda q: jnp.min(dist(q))


def pad_goals(goals, num: int) -> np.ndarray:
    """(num, J) goals: the given ones (G >= 1, in order of preference), the first repeated to
    fill a fixed shape (one compiled optimiser whatever the count)."""
    goals = np.atleast_2d(np.asarray(goals, np.float32))
    if len(goals) == 0:
        raise ValueError("need at least one goal state")
    if len(goals) >= num:
        return goals[:num]
    return np.concatenate([goals, np.repeat(goals[:1], num - len(goals), axis=0)])
