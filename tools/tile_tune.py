"""Per-step tiles of the Pallas train-step kernels, timed on the card: every GEMM + epilogue
step of the train step (each kind and GEMM shape `core.fieldgrad` calls, found by tracing the
step's gradient) runs alone at the paper batch under each candidate tile layout, its outputs
checked against XLA's form of the same step, and the fastest layout per step becomes a
`KernelConfig.tiles` table.

    python3 tools/tile_tune.py OUT.json [--config JSON] [--poses 32 --points 9600]
        [--budget 300] [--reps 20]

--config: KernelConfig fields over the gpu preset's (fuse_last, fuse_out, fuse_coord). OUT
holds the card's streaming rate (XLA's y = 2 x, the same timing), every site's timings, its
bytes by count, the rate they give and its fraction of the streaming rate, and "tiles", which
`KernelConfig.tiles` / `kernels.config.load_tiles`, `vsm-jax train --kernel-tiles OUT` and
the train bench's `-tiles` variants (`--tiles OUT`) read. On a CPU the kernels run in Pallas'
interpreter: the check of each layout against XLA holds there, the timings mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import vsm_jax
from vsm_jax.bench.util import model_batch
from vsm_jax.core import fieldgrad as FG
from vsm_jax.core import model as M
from vsm_jax.kernels.config import TILE_FIELDS
from vsm_jax.kernels.fused import PallasGemm
from vsm_jax.training.presets import get_preset

# (block, block_n, block_k, num_warps, stages), the default first; the rest in the order
# worth trying when the budget runs short
CANDIDATES = (
    (64, 128, 64, 4, 3),
    (64, 128, 64, 4, 2),
    (64, 128, 64, 4, 4),
    (128, 128, 64, 8, 3),
    (64, 256, 64, 8, 3),
    (64, 64, 64, 4, 3),
    (128, 128, 64, 8, 2),
    (64, 128, 32, 4, 4),
    (128, 64, 64, 4, 3),
    (64, 128, 128, 4, 2),
    (128, 256, 64, 8, 2),
    (32, 128, 64, 4, 3),
    (64, 128, None, 4, 1),
    (128, 128, 32, 8, 4),
)


@dataclasses.dataclass(frozen=True, eq=False)
class _Recorder(PallasGemm):
    """The Pallas steps, each call's kind and operand shapes noted at trace time."""

    log: list = dataclasses.field(default_factory=list)

    def __call__(self, kind, a, w, b, ins, dt, rdt, sine):
        self.log.append(("step", kind, _specs((a, w, b, ins)), dt, rdt))
        return super().__call__(kind, a, w, b, ins, dt, rdt, sine)

    @property
    def coord(self):
        run = super().coord
        if run is None:
            return None

        def rec(x, w0, b0, w1, b1, dt, rdt):
            self.log.append(("coord", "coord", _specs((x, w0, b0, w1, b1)), dt, rdt))
            return run(x, w0, b0, w1, b1, dt, rdt)

        return rec


def _specs(tree):
    return jax.tree.map(lambda t: jax.ShapeDtypeStruct(t.shape, t.dtype), tree)


def step_sites(p, base, poses, points):
    """The train step's Pallas steps: [(kind, key "kind:KxM", operand specs, dt, rdt, calls)],
    one entry per distinct kind and shapes, calls = how often the step makes it."""
    x, a = model_batch(p, poses, points, jax.random.PRNGKey(0))
    rec = _Recorder(base)

    def loss(net):
        q = {**p, "net": net}
        k = jax.vmap(lambda aa: M.kinematic_features(q, aa))(a)
        f, g = FG.field_and_grad(q, x, k, "bfloat16", "bfloat16", gemm=rec)
        return jnp.sum(f) + jnp.sum(jnp.linalg.norm(g, axis=-1))

    jax.eval_shape(jax.grad(loss), p["net"])
    sites = {}
    for what, kind, specs, dt, rdt in rec.log:
        if what == "coord":
            k, m = specs[3].shape
        else:
            k, m = specs[1].shape
        sig = (kind, repr(specs), jnp.dtype(dt).name, jnp.dtype(rdt).name)
        if sig in sites:
            sites[sig][-1] += 1
        else:
            sites[sig] = [kind, f"{kind}:{k}x{m}", specs, dt, rdt, 1]
    return [tuple(s) for s in sites.values()]


def _operands(specs, seed):
    """Random operands of the recorded shapes: activations and adjoints ~N(0, 1/4), weights
    scaled by 1/sqrt(K), so the sines see pre-activations of a few radians."""
    leaves, tree = jax.tree.flatten(specs)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    out = []
    for key, s in zip(keys, leaves):
        t = 0.5 * jax.random.normal(key, s.shape, jnp.float32)
        if len(s.shape) == 2:  # a weight (K, M)
            t = t * (2.0 / math.sqrt(s.shape[0]))
        out.append(t.astype(s.dtype))
    return jax.tree.unflatten(tree, out)


def _coord_ref(x, w0, b0, w1, b1, dt, rdt):
    """The coordinate kernel's outputs in XLA: sin, cos of z0 = x W0 + b0 and of
    z1 = sin z0 W1 + b1 (b1 a row per pose)."""
    z0 = FG._coord_mm(x.astype(jnp.float32), w0) + b0
    s0, c0 = jnp.sin(z0), jnp.cos(z0)
    z1 = FG._mm(s0, w1, dt) + b1[:, None, :]
    return tuple(t.astype(rdt) for t in (s0, c0, jnp.sin(z1), jnp.cos(z1)))


def _reference(kind, dt, rdt):
    """XLA's form of a step (`core.fieldgrad.XlaGemm`; the coordinate kernel's: _coord_ref)."""
    if kind == "coord":
        return jax.jit(lambda *o: _coord_ref(*o, dt, rdt))
    return jax.jit(lambda a, w, b, ins: FG.XlaGemm()(kind, a, w, b, ins, dt, rdt, "exact"))


def _runner(gemm, kind, dt, rdt):
    if kind == "coord":
        return jax.jit(lambda *o: gemm.coord(*o, dt, rdt))
    return jax.jit(lambda a, w, b, ins: gemm(kind, a, w, b, ins, dt, rdt, "exact"))


def _max_rel_err(got, ref):
    """The largest |got - ref| over the outputs both return, relative to ref's largest entry."""
    err = 0.0
    for g, r in zip(got, ref):
        if g is None or r is None:
            continue
        g, r = np.asarray(g, np.float32), np.asarray(r, np.float32)
        err = max(err, float(np.abs(g - r).max()) / (float(np.abs(r).max()) or 1.0))
    return err


def _seconds(fn, ops, reps, rounds=3):
    out = fn(*ops)
    jax.block_until_ready(out)
    best = math.inf
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(reps):
            out = fn(*ops)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t) / reps)
    return best, out


def _nbytes(tree):
    return sum(int(np.prod(t.shape)) * jnp.dtype(t.dtype).itemsize for t in jax.tree.leaves(tree))


def stream_rate(nbytes, reps):
    """The card's streaming rate by the same timing: bytes read and written a second by XLA's
    y = 2 x over nbytes of bf16 (one read, one write), the reference for the kernels' rates."""
    x = jnp.ones((nbytes // 2,), jnp.bfloat16)
    sec, _ = _seconds(jax.jit(lambda t: t * 2), (x,), reps)
    return 2 * nbytes / sec


def tune(p, base, poses, points, budget, reps, tol, log=print, stream_bytes=1 << 30):
    """The record tools/tile_tune.py writes (see the module docstring)."""
    t_end = time.perf_counter() + budget
    stream = stream_rate(stream_bytes, reps)
    log(f"streaming rate (XLA, y = 2 x over {stream_bytes / 1e9:.2f} GB): {stream / 1e9:.0f} GB/s")
    sites = step_sites(p, base, poses, points)
    rows, tiles = [], []
    for i, (kind, key, specs, dt, rdt, calls) in enumerate(sites):
        ops = _operands(specs, seed=i)
        ref = _reference(kind, dt, rdt)(*ops)
        row = {"key": key, "calls": calls, "candidates": []}
        best = None
        # an even share of what is left of the budget a site, so the last ones get theirs
        t_site = time.perf_counter() + (t_end - time.perf_counter()) / (len(sites) - i)
        for j, cand in enumerate(CANDIDATES):
            if j and time.perf_counter() > t_site:
                row["budget_cut"] = True
                break
            entry = dict(zip(TILE_FIELDS, cand))
            cfg = dataclasses.replace(base, tiles=((key, *cand),))
            try:
                sec, out = _seconds(_runner(PallasGemm(cfg), kind, dt, rdt), ops, reps)
                err = _max_rel_err(out, ref)
            except Exception as e:  # a layout that does not compile (shared memory, blocks)
                entry["error"] = f"{type(e).__name__}: {str(e)[:200]}"
                row["candidates"].append(entry)
                log(f"{key:18s} {cand}  failed: {entry['error'][:120]}")
                continue
            if "bytes" not in row:
                row["bytes"] = _nbytes(ops) + _nbytes(out)
            entry.update(ms=sec * 1e3, rel_err=err, ok=err <= tol)
            entry["gb_per_s"] = row["bytes"] / sec / 1e9
            entry["of_stream"] = row["bytes"] / sec / stream
            row["candidates"].append(entry)
            log(
                f"{key:18s} {cand}  {sec * 1e3:7.3f} ms  {entry['gb_per_s']:7.0f} GB/s by "
                f"count  err {err:.1e}{'' if entry['ok'] else '  REJECTED'}"
            )
            if entry["ok"] and (best is None or sec < best[0]):
                best = (sec, cand)
        if best is not None:
            row["best"] = dict(zip(TILE_FIELDS, best[1]), ms=best[0] * 1e3)
            default = row["candidates"][0].get("ms")
            if default:
                row["best"]["ratio_to_default"] = default / (best[0] * 1e3)
            tiles.append([key, *best[1]])
        rows.append(row)
    total = lambda pick: sum(  # noqa: E731
        r["calls"] * pick(r) for r in rows if r["candidates"] and "ms" in r["candidates"][0]
    )
    return {
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "poses": poses,
        "points_per_pose": points,
        "base": {k: v for k, v in dataclasses.asdict(base).items() if k != "tiles"},
        "stream_gb_per_s": stream / 1e9,
        "sites": rows,
        "kernels_ms_default": total(lambda r: r["candidates"][0]["ms"]),
        "kernels_ms_tuned": total(lambda r: r.get("best", r["candidates"][0])["ms"]),
        "tiles": tiles,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--config", type=json.loads, default={})
    ap.add_argument("--poses", type=int, default=32)
    ap.add_argument("--points", type=int, default=9600)
    ap.add_argument("--budget", type=float, default=300.0, help="seconds for the whole search")
    ap.add_argument("--reps", type=int, default=20, help="calls a timed round")
    ap.add_argument("--tol", type=float, default=0.03, help="largest error relative to XLA's")
    a = ap.parse_args()
    try:
        base = dataclasses.replace(get_preset("gpu").train.kernel, **a.config)
    except (TypeError, ValueError) as e:
        ap.error(f"not a KernelConfig: {e}")
    if base.fuse_wgrad or base.sweeps:
        ap.error(
            "the tuner covers the per-layer GEMM + epilogue kernels: fuse_wgrad and sweeps off"
        )
    parent = os.path.dirname(os.path.abspath(a.out))
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK):
        ap.error(f"{a.out}: cannot write there (no such directory, or not writable)")
    rec = tune(vsm_jax.load_pretrained(), base, a.poses, a.points, a.budget, a.reps, a.tol)
    with open(a.out, "w") as f:
        json.dump(rec, f, indent=1)
    print(
        f"kernels {rec['kernels_ms_default']:.3f} ms a step with the default tiles, "
        f"{rec['kernels_ms_tuned']:.3f} ms tuned; tiles: {json.dumps(rec['tiles'])}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
