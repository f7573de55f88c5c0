"""Nearest-distance forms on the device, one process: the matmul form the observer uses
against a broadcast-and-reduce form on component arrays, compile time apart (a GPU's
reduction compile is the question), at the collection's batch."""

import sys
import time

import jax
import jax.numpy as jnp

from vsm_jax.data.observe import nearest_distance

B, N, R = (32, 4096, 16384) if jax.default_backend() != "cpu" else (2, 1024, 2048)


def direct2(x, ref, chunk=512):
    c = jnp.mean(ref, 0)
    x, ref = x - c, ref - c
    xs = x.reshape(-1, chunk, 3)
    rx, ry, rz = ref[:, 0], ref[:, 1], ref[:, 2]

    def block(q):
        d2 = (q[:, :1] - rx) ** 2 + (q[:, 1:2] - ry) ** 2 + (q[:, 2:3] - rz) ** 2
        return jnp.min(d2, -1)

    return jnp.sqrt(jax.lax.map(block, xs).reshape(-1))


k1, k2 = jax.random.split(jax.random.key(0))
x = jax.random.uniform(k1, (B, N, 3), minval=-0.4, maxval=0.4)
ref = jax.random.uniform(k2, (B, R, 3), minval=-0.4, maxval=0.4)
forms = {"matmul": lambda a, b: nearest_distance(a, b, 512, "matmul"), "direct2": direct2}
out = {}
for name in sys.argv[1:] or list(forms):
    f = jax.jit(jax.vmap(forms[name]))
    t = time.perf_counter()
    out[name] = jax.block_until_ready(f(x, ref))
    c = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(5):
        jax.block_until_ready(f(x, ref))
    print(
        f"nearest {name}: compile and first call {c:.1f} s, {(time.perf_counter() - t) / 5 * 1e3:.2f} ms a batch of {B}",
        flush=True,
    )
if len(out) == 2:
    print("max |difference| m:", float(jnp.max(jnp.abs(out["matmul"] - out["direct2"]))))
