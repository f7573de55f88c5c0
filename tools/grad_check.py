"""The train step's parameter gradient through one Pallas kernel configuration against
another, on the device: the shipped model, the paper batch (32 random poses x 9,600 points in
the scene box), a loss of f and g like the training loss, bf16 kernels. Prints and writes
(JSON) each weight's largest difference relative to the reference's largest entry, beside
the same for XLA's hand-written backward in bf16 (the spread bf16 rounding alone gives).

    python3 tools/grad_check.py OUT.json '{"fuse_wgrad": true}' [--reference JSON]
        [--poses 32 --points 9600]

Configs are KernelConfig fields over the gpu preset's (fuse_last, fuse_out, fuse_coord).
"""

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

import vsm_jax
from vsm_jax.bench.util import model_batch
from vsm_jax.core import model as M
from vsm_jax.core.fieldgrad import field_and_grad
from vsm_jax.kernels.fused import PallasGemm
from vsm_jax.training.presets import get_preset


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("config", type=json.loads)
    ap.add_argument("--reference", type=json.loads, default={})
    ap.add_argument("--poses", type=int, default=32)
    ap.add_argument("--points", type=int, default=9600)
    args = ap.parse_args()
    out, over, ref_over = args.out, args.config, args.reference
    p = vsm_jax.load_pretrained()
    base = get_preset("gpu").train.kernel
    kb, kw = jax.random.split(jax.random.PRNGKey(0))
    x, a = model_batch(p, args.poses, args.points, kb)
    wf = jax.random.normal(kw, x.shape[:2])

    def grads(**fg):
        def loss(net):
            q = {**p, "net": net}
            k = jax.vmap(lambda aa: M.kinematic_features(q, aa))(a)
            f, g = field_and_grad(q, x, k, "bfloat16", "bfloat16", **fg)
            return jnp.sum(wf * f) + jnp.sum((jnp.linalg.norm(g, axis=-1) - 1.0) ** 2)

        return jax.jit(jax.grad(loss))(p["net"])

    try:  # a field KernelConfig lacks, or a bad value, named in one line
        cfgs = [dataclasses.replace(base, **o) for o in (over, ref_over)]
    except (TypeError, ValueError) as e:
        ap.error(f"not a KernelConfig: {e}")
    got = grads(gemm=PallasGemm(cfgs[0]))
    ref = grads(gemm=PallasGemm(cfgs[1]))
    xla = grads()  # XLA's hand-written backward, bf16
    rec = {"device": jax.devices()[0].device_kind, "config": over, "reference": ref_over}
    for name, g, r, x_ in zip(
        [
            "/".join(str(k.key) for k in path)
            for path, _ in jax.tree_util.tree_leaves_with_path(ref)
        ],
        jax.tree_util.tree_leaves(got),
        jax.tree_util.tree_leaves(ref),
        jax.tree_util.tree_leaves(xla),
    ):
        scale = float(np.abs(np.asarray(r)).max()) or 1.0
        rec[name] = {
            "config_vs_reference": float(np.abs(np.asarray(g) - np.asarray(r)).max()) / scale,
            "xla_vs_reference": float(np.abs(np.asarray(x_) - np.asarray(r)).max()) / scale,
        }
        print(name, rec[name], flush=True)
    with open(out, "w") as f:
        json.dump(rec, f, indent=1)


if __name__ == "__main__":
    main()
