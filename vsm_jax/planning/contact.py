"""Contact without penetration, judged by the self-model's field.

For a signed distance field f of the body, the signed distance between the body and a
sphere (c, r) is min over the sphere's surface of f, and f(c) - r whenever c lies outside
the body. `sphere_gap` estimates it from a few samples: the surface point facing the body, c - r n with n the field's x-gradient at c, a ring of points around
it (for bodies that are not convex there), optionally points spread over the whole
sphere (a second part coming in from another side), and the centre as a guard against a
part deep inside. The samples' positions are held fixed
under the derivative in q (stop_gradient): by Danskin's theorem the derivative of a minimum
is the derivative at its minimiser, so no second derivative of the field is needed.

Objectives (one candidate q, target = (centre f32[3], radius f32[])):
- `contact_objective` (Task 1, any body part): the gap driven to a small standoff s, with a
  stiff penalty on a negative gap (penetration);
- `ee_contact_objective` (Task 2): the end-effector head's point and an approach head's
  point put the end effector's face on the sphere along the direction it points, and the
  field keeps every other part out (or, without an approach head, a one-sided pull of the
  end effector onto the sphere with Task 1's field terms).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.safemath import safe_norm
from vsm_jax.planning.targets import sphere_surface_points


def _ring(num: int, angle: float) -> np.ndarray:
    """num unit vectors at `angle` (radians) from -z, evenly around it, (num, 3)."""
    phi = 2 * np.pi * np.arange(num) / max(num, 1)
    s = np.sin(angle)
    return np.stack([s * np.cos(phi), s * np.sin(phi), -np.cos(angle) * np.ones(num)], -1)


def _frame_from(n):
    """A rotation whose -z axis is -n (columns x, y, z; z = n), built without branches that
    break gradients: pick the reference axis least aligned with n."""
    ref = jnp.where(jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    x = jnp.cross(ref, n)
    x = x / safe_norm(x)
    y = jnp.cross(n, x)
    return jnp.stack([x, y, n], axis=-1)


def sphere_gap(
    sdf_fn,
    cap_points: int = 6,
    cap_angle: float = 0.4,
    sphere_points: int = 0,
    centre_guard: float = 0.25,
):
    """gap(q, target) -> f32[]: the predicted signed distance between the body and the sphere
    (metres): the minimum of f over the surface samples, and of f(c) - centre_guard * r.
    The centre term only catches a body part deep inside the sphere, where the facing
    samples miss it (a thin plate through the centre); it is not the contact estimate,
    because a learned field is least accurate away from the surface (module docstring)."""
    ring = jnp.asarray(_ring(cap_points, cap_angle), jnp.float32)
    spread = jnp.asarray(sphere_surface_points(sphere_points), jnp.float32)
    grad_x = jax.grad(sdf_fn, argnums=0)

    def gap(q, target):
        c, r = target
        g = jax.lax.stop_gradient(grad_x(c, q))
        gn = safe_norm(g)
        # points away from the body (the body lies along -n); any direction where f is flat
        n = jnp.where(gn > 1e-6, g / jnp.maximum(gn, 1e-6), jnp.array([0.0, 0.0, 1.0]))
        facing = _frame_from(n) @ jnp.concatenate([jnp.array([[0.0, 0.0, -1.0]]), ring]).T
        pts = jnp.concatenate([c[None], c + r * facing.T, c + r * spread])
        pts = jax.lax.stop_gradient(pts)
        d = jax.vmap(sdf_fn, in_axes=(0, None))(pts, q)
        offset = jnp.concatenate([centre_guard * r[None], jnp.zeros(pts.shape[0] - 1)])
        return jnp.min(d - offset)

    return gap


def contact_objective(gap_fn, standoff: float = 0.001, w_pen: float = 100.0):
    """Task 1: (gap - standoff)^2 + w_pen * min(gap, 0)^2."""

    def objective(q, target):
        g = gap_fn(q, target)
        return jnp.square(g - standoff) + w_pen * jnp.square(jnp.minimum(g, 0.0))

    return objective


def ee_contact_objective(
    gap_fn,
    ee_fn,
    approach_fn=None,
    standoff: float = 0.001,
    w_pen: float = 100.0,
    pen_tol: float = 0.002,
    w_ee: float = 0.8,
    w_sdf: float = 0.2,
):
    """Task 2. With `approach_fn` (the point a head predicts in front of the end effector):
    the end effector touches along the direction it points, its touch point
    ee + (r + standoff) * unit(approach - ee) pulled onto the centre (the face around the
    end-effector site meets the sphere, not an edge of the link), and the field only keeps
    every part out of the sphere beyond `pen_tol` (a learned field is least accurate on the
    small end-effector link: it must not overrule the heads there). Without it: a one-sided
    pull of the end effector onto the sphere plus Task 1's field terms (the field decides
    where the body stops; once on the sphere the head stops pulling, so its error never
    pushes the body in)."""
    field = contact_objective(gap_fn, standoff, w_pen)

    def objective(q, target):
        c, r = target
        e = ee_fn(q)
        if approach_fn is None:
            pull = jnp.maximum(safe_norm(e - c) - r - standoff, 0.0)
            return w_ee * jnp.square(pull) + w_sdf * field(q, target)
        a = approach_fn(q) - e
        touch = e + (r + standoff) * a / jnp.maximum(safe_norm(a), 1e-6)
        pen = jnp.minimum(gap_fn(q, target) + pen_tol, 0.0)
        return w_ee * jnp.sum(jnp.square(touch - c)) + w_sdf * w_pen * jnp.square(pen)

    return objective


def consistency_rank(objective, sdf_fn, gap_fn, weight: float = 1.0):
    """rank(q, target) = objective + weight * (f(c) - r - gap)^2, for choosing among the
    solved candidates. For a true distance field the centre's value minus r equals the
    surface estimate; where a learned field disagrees with itself along that ray it is not
    a distance there (squeezed or stretched), so a touch it predicts is less trustworthy."""

    def rank(q, target):
        c, r = target
        return objective(q, target) + weight * jnp.square(sdf_fn(c, q) - r - gap_fn(q, target))

    return rank


def screened_init(bank, score_fn, init_qpos=None, jitter: float = 0.0):
    """init(key, target, num) -> (num, J): the `num` poses of `bank` (N, J) with the lowest
    score_fn(bank, target) (N,) (e.g. the predicted gap of each pose to the sphere), the
    sampling-based warm start of inverse kinematics; `init_qpos` (e.g. the home pose) stays
    the first candidate; `jitter` radians of noise keep duplicates apart."""
    bank = jnp.asarray(bank, jnp.float32)
    fixed = None if init_qpos is None else jnp.asarray(np.atleast_2d(init_qpos), jnp.float32)

    def init(key, target, num):
        s = score_fn(bank, target)
        s = jnp.where(jnp.isfinite(s), s, jnp.inf)
        _, idx = jax.lax.top_k(-s, num)
        q = bank[idx] + jitter * jax.random.normal(key, (num, bank.shape[1]))
        if fixed is not None:
            q = q.at[: fixed.shape[0]].set(fixed)
        return q

    return init


def field_screen(sdf_fn):
    """Score of each bank pose for Task 1: |f(c, q) - r|, the predicted point gap."""

    def score(bank, target):
        c, r = target
        return jnp.abs(jax.vmap(lambda q: sdf_fn(c, q))(bank) - r)

    return score


def ee_screen(bank_ee):
    """Score of each bank pose for Task 2 from its precomputed end-effector positions
    (N, 3): the end effector's distance to the sphere's surface."""
    bank_ee = jnp.asarray(bank_ee, jnp.float32)

    def score(bank, target):
        c, r = target
        return jnp.abs(safe_norm(bank_ee - c) - r)

    return score
