"""Closed-form ray casting of MuJoCo's primitive geoms, elementwise in pure JAX.

Each function takes a geom's size (floats, or arrays that broadcast with the rays: several
geoms of one type at once; a plane's size must be static) and a ray's origin and direction
in the geom's frame as separate coordinate arrays of any one broadcast shape, and returns the distance
along the direction to the first hit at or beyond the origin (inf where the ray misses).
The direction need not be unit: with rays scaled to z = 1 in a camera's frame the distance
is the z-depth. The rules are MuJoCo's `mj_ray` (and `mjx.ray`): a plane is hit from its
front side only and within its size where that is positive; a capsule is its cylinder plus
two half spheres; a cylinder its side plus two flat caps.

No matmul appears, so a GPU's TF32 cannot round anything, and a whole image of rays
against every geom of a scene can fuse into one elementwise kernel (`render.make_analytic_depth`).
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco

_MINVAL = float(mujoco.mjMINVAL)
_T = mujoco.mjtGeom


def _div(a, b):
    return a / jnp.where(jnp.abs(b) > _MINVAL, b, _MINVAL)


def _roots(p, v, w, r2):
    """Where the ray p + t v meets the quadric sum_i w_i x_i^2 = r2: the two roots (smaller
    first; inf where the ray misses or a root is negative). Solved about the ray's closest
    approach to the centre, q = p + t_c v, rather than from c = |p|^2 - r2, whose
    cancellation costs millimetres in float32 when the camera is metres away."""
    axes = [i for i in range(3) if not (isinstance(w[i], float) and w[i] == 0.0)]
    a = sum(w[i] * v[i] * v[i] for i in axes)
    b = sum(w[i] * v[i] * p[i] for i in axes)
    tc = -_div(b, a)
    qq = sum(w[i] * (p[i] + tc * v[i]) ** 2 for i in axes)
    h = _div(r2 - qq, a)  # squared half chord, in units of t
    s = jnp.sqrt(jnp.maximum(h, 0.0))
    t0, t1 = tc - s, tc + s
    miss = (h < 0) | (a <= _MINVAL)
    return jnp.where(miss | (t0 < 0), jnp.inf, t0), jnp.where(miss | (t1 < 0), jnp.inf, t1)


def ray_plane(size, p, v):
    sx, sy = float(size[0]), float(size[1])
    t = -_div(p[2], v[2])
    ok = (v[2] <= -_MINVAL) & (t >= 0)
    if sx > 0:
        ok &= jnp.abs(p[0] + t * v[0]) <= sx
    if sy > 0:
        ok &= jnp.abs(p[1] + t * v[1]) <= sy
    return jnp.where(ok, t, jnp.inf)


_ALL, _XY = (1.0, 1.0, 1.0), (1.0, 1.0, 0.0)


def ray_sphere(size, p, v):
    r = size[0]
    return jnp.minimum(*_roots(p, v, _ALL, r * r))


def ray_ellipsoid(size, p, v):
    return jnp.minimum(*_roots(p, v, tuple(1.0 / size[i] ** 2 for i in range(3)), 1.0))


def ray_capsule(size, p, v):
    r, h = size[0], size[1]
    t = jnp.minimum(*_roots(p, v, _XY, r * r))
    t = jnp.where(jnp.abs(p[2] + t * v[2]) <= h, t, jnp.inf)  # the side between the caps
    for side in (1.0, -1.0):  # each cap's half sphere only
        d = (p[0], p[1], p[2] - side * h)
        for tc in _roots(d, v, _ALL, r * r):
            t = jnp.where((side * (p[2] + tc * v[2]) >= h) & (tc < t), tc, t)
    return t


def ray_cylinder(size, p, v):
    r, h = size[0], size[1]
    t = jnp.full(jnp.broadcast_shapes(*(jnp.shape(x) for x in (*p, *v))), jnp.inf)
    for ts in _roots(p, v, _XY, r * r):
        t = jnp.minimum(t, jnp.where(jnp.abs(p[2] + ts * v[2]) <= h, ts, jnp.inf))
    flat = jnp.abs(v[2]) > _MINVAL
    for cap in (h, -h):
        tc = _div(cap - p[2], v[2])
        x, y = p[0] + tc * v[0], p[1] + tc * v[1]
        t = jnp.minimum(t, jnp.where(flat & (tc >= 0) & (x * x + y * y <= r * r), tc, jnp.inf))
    return t


def ray_box(size, p, v):
    s = size
    t = jnp.full(jnp.broadcast_shapes(*(jnp.shape(x) for x in (*p, *v))), jnp.inf)
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        for side in (1.0, -1.0):
            tf = _div(side * s[i] - p[i], v[i])
            ok = (
                (tf >= 0)
                & (jnp.abs(p[j] + tf * v[j]) <= s[j])
                & (jnp.abs(p[k] + tf * v[k]) <= s[k])
            )
            t = jnp.minimum(t, jnp.where(ok, tf, jnp.inf))
    return t


RAY_FUNCS = {
    int(_T.mjGEOM_PLANE): ray_plane,
    int(_T.mjGEOM_SPHERE): ray_sphere,
    int(_T.mjGEOM_CAPSULE): ray_capsule,
    int(_T.mjGEOM_ELLIPSOID): ray_ellipsoid,
    int(_T.mjGEOM_CYLINDER): ray_cylinder,
    int(_T.mjGEOM_BOX): ray_box,
}
