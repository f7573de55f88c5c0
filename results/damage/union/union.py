"""Extended-link recovery as a union: the frozen self-model min-combined with one learned
capsule whose endpoints are smooth functions of the joint angles.

A rigid part added to a revolute chain moves so that each of its points is a polynomial in
(cos a_j, sin a_j), first degree in each joint: the tensor basis prod_j {1, cos a_j, sin a_j}
(81 functions for 4 joints) holds every such motion exactly, without knowing where on the
body the part sits. The capsule's two endpoints are linear in that basis; its radius is one
scalar. Only the capsule is fitted (the self-model stays frozen, so nothing else is
forgotten), on the observations' surface points the frozen model cannot explain and on
their free-space samples.

    PYTHONPATH=. .venv/bin/python results/damage/union/union.py [STEPS [RIDGE [ORDER]]]

Reads /tmp/dmg/obs.pkl (written by results/damage/recovery-sweep/cache.py: the same
observation sets experiments.damage uses at --size cpu, 160x120).
"""

import itertools
import pickle
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import vsm_jax
from vsm_jax.resilience import damage as D

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
REG = float(sys.argv[2]) if len(sys.argv) > 2 else 1e-2
obs = pickle.load(open("/tmp/dmg/obs.pkl", "rb"))
model = vsm_jax.load_pretrained()
dcfg = D.DetectConfig(points=1024)
frozen = jax.jit(jax.vmap(vsm_jax.query_sdf, in_axes=(None, 0, None)))

ORDER = int(sys.argv[3]) if len(sys.argv) > 3 else 4  # most non-constant factors per function
EXPONENTS = np.array(  # 0: 1, 1: cos, 2: sin
    [e for e in itertools.product(range(3), repeat=4) if sum(x > 0 for x in e) <= ORDER]
)
NB = len(EXPONENTS)


def basis(a):
    """prod_j {1, cos a_j, sin a_j}: (NB,) for one pose a (4,) radians (81 at ORDER 4)."""
    f = jnp.stack([jnp.ones_like(a), jnp.cos(a), jnp.sin(a)], -1)  # (4, 3)
    return jnp.prod(f[jnp.arange(4)[None, :], EXPONENTS], axis=1)


def capsule(theta, x, a):
    phi = basis(a)
    p, q = theta["P"] @ phi, theta["Q"] @ phi  # endpoints (3,)
    d = q - p
    t = jnp.clip(jnp.dot(x - p, d) / (jnp.dot(d, d) + 1e-9), 0.0, 1.0)
    return jnp.linalg.norm(x - (p + t * d)) - jnp.abs(theta["r"])


def union(theta):
    def f(x, a):
        return jnp.minimum(vsm_jax.query_sdf(model, x, a), capsule(theta, x, a))

    return f


new, held = obs["ext_new"], obs["ext_held"]
rng = np.random.default_rng(0)
perm = rng.permutation(len(new.commands))
val_idx, tr_idx = perm[:8], perm[8:]  # as experiments.damage: 42 train, 8 validation
tr, val = new.take(tr_idx), new.take(val_idx)

# The frozen model's residual at the training clouds: points it cannot explain (> 1 cm).
A = jnp.asarray(tr.commands)
X = jnp.asarray(tr.points)
res = np.stack([np.asarray(frozen(model, X[i], A[i])) for i in range(len(A))])
unexpl = np.abs(res) > 0.01
print("unexplained fraction", unexpl.mean())
W = jnp.asarray(unexpl, jnp.float32)
OX, OD = jnp.asarray(tr.off_points), jnp.asarray(tr.off_sdf)
fo = np.stack([np.asarray(frozen(model, OX[i], A[i])) for i in range(len(A))])
FO = jnp.asarray(fo)

# Start: a short capsule at the centroid of the unexplained points, constant in the pose.
c = (np.asarray(X) * unexpl[..., None]).sum((0, 1)) / unexpl.sum()
P0 = np.zeros((3, NB), np.float32)
P0[:, 0] = c - [0.02, 0, 0]
Q0 = np.zeros((3, NB), np.float32)
Q0[:, 0] = c + [0.02, 0, 0]
theta = {"P": jnp.asarray(P0), "Q": jnp.asarray(Q0), "r": jnp.asarray(0.01)}


def loss_fn(theta):
    cap = jax.vmap(jax.vmap(capsule, in_axes=(None, 0, None)), in_axes=(None, 0, 0))
    g = cap(theta, X, A)  # (n, P)
    # unexplained surface points lie on the capsule
    surf = jnp.sum(W * jnp.abs(g)) / jnp.sum(W)
    # free space: the union must not claim observed free space (nor miss observed distances)
    go = cap(theta, OX, A)
    off = jnp.mean(jnp.abs(jnp.minimum(FO, go) - OD))
    reg = REG * (jnp.sum(theta["P"][:, 1:] ** 2) + jnp.sum(theta["Q"][:, 1:] ** 2))
    return surf + off + reg, (surf, off)


opt = optax.adam(optax.cosine_decay_schedule(3e-3, STEPS, 0.05))
state = opt.init(theta)


@jax.jit
def step(theta, state):
    (l, aux), gr = jax.value_and_grad(loss_fn, has_aux=True)(theta)
    up, state = opt.update(gr, state, theta)
    return optax.apply_updates(theta, up), state, l, aux


def err(theta, o):
    return D.summary_error(D.observation_errors(union(theta), o, dcfg))


intact = D.summary_error(D.observation_errors(model, obs["intact"], dcfg))
print(f"intact {intact * 1e3:.2f} mm; before: held {D.summary_error(D.observation_errors(model, held, dcfg)) * 1e3:.2f}")
t = time.perf_counter()
best = (np.inf, theta, 0)
for s in range(1, STEPS + 1):
    theta, state, l, (surf, off) = step(theta, state)
    if s % (STEPS // 10) == 0:
        v = err(theta, val)
        h = err(theta, held)
        if v < best[0]:
            best = (v, theta, s)
        print(f"step {s} loss {float(l):.4f} surf {float(surf) * 1e3:.2f} off {float(off) * 1e3:.2f} mm | val {v * 1e3:.2f} held {h * 1e3:.2f} mm ({h / intact:.2f}x) r {float(theta['r']) * 1e3:.1f} mm  t {time.perf_counter() - t:.0f}s", flush=True)
v, th, s = best
h = err(th, held)
print(f"RESULT selected step {s}: val {v * 1e3:.2f} held {h * 1e3:.2f} mm = {h / intact:.2f}x intact {intact * 1e3:.2f}; fit {time.perf_counter() - t:.0f} s")
