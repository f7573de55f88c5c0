"""Extended-link recovery as a union: the frozen self-model min-combined with one learned
capsule whose endpoints are smooth functions of the joint angles.

A rigid part added to a revolute chain moves so that each of its points is a polynomial in
(cos a_j, sin a_j), first degree in each joint: the tensor basis prod_j {1, cos a_j, sin a_j}
(81 functions for 4 joints) holds every such motion exactly, without knowing where on the
body the part sits. The capsule's two endpoints are linear in that basis; its radius is one
scalar. Only the capsule is fitted (the self-model stays frozen, so nothing else is
forgotten), on the observations' surface points the frozen model cannot explain and on
their free-space samples.

    python -m experiments.analysis_union_capsule [STEPS [RIDGE [ORDER]]] [--obs PATH]
        [--checkpoint DIR]      # the logs: --checkpoint results/pretrained-kw30

Reads the observation sets of `python -m experiments.analysis_recovery_sweep observe` (the
same sets experiments.damage uses at --size cpu, 160x120). ORDER caps how many joints'
harmonics one basis function multiplies (4: the full 81-function basis). Logs in
results/damage/union/.
"""

import argparse
import itertools
import pickle
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import vsm_jax
from vsm_jax.resilience import damage as D

OBS = "runs/recovery-sweep/obs.pkl"


def make_basis(order):
    """prod_j {1, cos a_j, sin a_j} with at most `order` non-constant factors: (NB,) a pose."""
    exponents = np.array(  # 0: 1, 1: cos, 2: sin
        [e for e in itertools.product(range(3), repeat=4) if sum(x > 0 for x in e) <= order]
    )

    def basis(a):
        f = jnp.stack([jnp.ones_like(a), jnp.cos(a), jnp.sin(a)], -1)  # (4, 3)
        return jnp.prod(f[jnp.arange(4)[None, :], exponents], axis=1)

    return basis, len(exponents)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.analysis_union_capsule")
    p.add_argument("steps", nargs="?", type=int, default=2000)
    p.add_argument("ridge", nargs="?", type=float, default=1e-2)
    p.add_argument("order", nargs="?", type=int, default=4)
    p.add_argument("--obs", default=OBS)
    p.add_argument("--checkpoint", help="the frozen self-model (default: the shipped one)")
    args = p.parse_args(argv)
    steps, reg = args.steps, args.ridge
    basis, nb = make_basis(args.order)
    with open(args.obs, "rb") as f:
        obs = pickle.load(f)
    ck = args.checkpoint
    model = vsm_jax.load_checkpoint(ck) if ck else vsm_jax.load_pretrained()
    dcfg = D.DetectConfig(points=1024)
    frozen = jax.jit(jax.vmap(vsm_jax.query_sdf, in_axes=(None, 0, None)))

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
    FO = jnp.asarray(np.stack([np.asarray(frozen(model, OX[i], A[i])) for i in range(len(A))]))

    # Start: a short capsule at the centroid of the unexplained points, constant in the pose.
    c = (np.asarray(X) * unexpl[..., None]).sum((0, 1)) / unexpl.sum()
    P0 = np.zeros((3, nb), np.float32)
    P0[:, 0] = c - [0.02, 0, 0]
    Q0 = np.zeros((3, nb), np.float32)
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
        ridge = reg * (jnp.sum(theta["P"][:, 1:] ** 2) + jnp.sum(theta["Q"][:, 1:] ** 2))
        return surf + off + ridge, (surf, off)

    opt = optax.adam(optax.cosine_decay_schedule(3e-3, steps, 0.05))
    state = opt.init(theta)

    @jax.jit
    def step(theta, state):
        (loss, aux), gr = jax.value_and_grad(loss_fn, has_aux=True)(theta)
        up, state = opt.update(gr, state, theta)
        return optax.apply_updates(theta, up), state, loss, aux

    def err(theta, o):
        return D.summary_error(D.observation_errors(union(theta), o, dcfg))

    intact = D.summary_error(D.observation_errors(model, obs["intact"], dcfg))
    before = D.summary_error(D.observation_errors(model, held, dcfg))
    print(f"intact {intact * 1e3:.2f} mm; before: held {before * 1e3:.2f}")
    t = time.perf_counter()
    best = (np.inf, theta, 0)
    for s in range(1, steps + 1):
        theta, state, loss, (surf, off) = step(theta, state)
        if s % (steps // 10) == 0:
            v = err(theta, val)
            h = err(theta, held)
            if v < best[0]:
                best = (v, theta, s)
            print(
                f"step {s} loss {float(loss):.4f} surf {float(surf) * 1e3:.2f} "
                f"off {float(off) * 1e3:.2f} mm | val {v * 1e3:.2f} held {h * 1e3:.2f} mm "
                f"({h / intact:.2f}x) r {float(theta['r']) * 1e3:.1f} mm  "
                f"t {time.perf_counter() - t:.0f}s",
                flush=True,
            )
    v, th, s = best
    h = err(th, held)
    print(
        f"RESULT selected step {s}: val {v * 1e3:.2f} held {h * 1e3:.2f} mm = {h / intact:.2f}x "
        f"intact {intact * 1e3:.2f}; fit {time.perf_counter() - t:.0f} s"
    )


if __name__ == "__main__":
    main()
