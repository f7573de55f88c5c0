"""The speed variants of the forward kernel and the train step, measured on one GPU in one
command: each variant in its own process under its own time limit (a hung compile or a
deadlocked kernel costs only its limit), all within one overall budget, most informative
first. Results as JSON lines in OUT/summary.jsonl (one a variant: its command, exit status,
wall time and numbers), each variant's log beside it, and a table at the end.

    python3 tools/gpu_speed.py OUT [--budget SECONDS] [--only forward,train,profile] [--list]

Forward variants run `tools/gpu_fused_probe.py` (16.8 M points of one pose; error against
the f32 field in mm, max and median, and 3 poses x 50,001 points); train variants run
`experiments.bench train` at the paper batch with one variant each (XLA flags through the
environment); `profile` runs `tools/gpu_profile.py train` on the default Pallas step (the
kernels named by their step: epilogue_sincos, epilogue_mul, ...).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# (tag, kind, argument, extra environment, time limit s): in order of what they decide.
# forward: wgmma options of tools/gpu_fused_probe.py (vsm_jax.kernels.config.WgmmaConfig)
# train: a variant of experiments.bench train (bf16-pallas = TrainConfig's default step)
CMDBUF = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
VARIANTS = [
    ("fwd-wgmma", "forward", "wgmma", {}, 90),
    ("fwd-pairs", "forward", "wgmma:cl2", {}, 90),
    ("fwd-serial-pairs", "forward", "wgmma:serial:cl2:r232", {}, 90),
    ("fwd-cross-tile", "forward", "wgmma:xt", {}, 90),
    ("fwd-serial-res2", "forward", "wgmma:serial:res2:4", {}, 90),
    ("train-default", "train", "bf16-pallas", {}, 150),
    ("train-fuselast", "train", "bf16-pallas-fuselast", {}, 150),
    ("profile-default", "profile", "bfloat16:exact:fused", {}, 150),
    ("train-flatadam-mu16", "train", "bf16-pallas-flatadam-mu16", {}, 150),
    (
        "train-cmdbuf-while",
        "train",
        "bf16-pallas",
        {"XLA_FLAGS": f"--xla_gpu_enable_command_buffer={CMDBUF}"},
        150,
    ),
    ("train-spc20", "train", "bf16-pallas@20", {}, 150),
    (
        "train-cmdbuf-off",
        "train",
        "bf16-pallas",
        {"XLA_FLAGS": "--xla_gpu_enable_command_buffer="},
        150,
    ),
    ("fwd-triton", "forward", "128:2:8:1:raw", {}, 90),
]


def command(kind: str, arg: str, out: str) -> list[str]:
    py = sys.executable
    if kind == "forward":
        return [py, f"{ROOT}/tools/gpu_fused_probe.py", out, arg]
    if kind == "train":
        variant, _, spc = arg.partition("@")
        return [py, "-m", "experiments.bench", "train", "--variants", variant,
                "--steps-per-call", spc or "5", "--out", out]  # fmt: skip
    if kind == "profile":
        return [py, f"{ROOT}/tools/gpu_profile.py", "train"]
    raise ValueError(kind)


def result(kind: str, out: str, log: str) -> dict:
    """The numbers a variant's process wrote (its JSON), or what its log says went wrong."""
    try:
        if kind == "forward":
            rows = [json.loads(x) for x in open(f"{out}/fused_probe.jsonl")]
            return rows[-1]
        if kind == "train":
            (path,) = glob.glob(f"{out}/train-*.json")
            return json.load(open(path))["results"][0]
        if kind == "profile":
            return {"profile": "see its log"}
    except (OSError, ValueError, KeyError, IndexError):
        pass
    tail = open(log, errors="replace").read()[-600:] if os.path.exists(log) else ""
    return {"error": tail}


def _why(text: str) -> str:
    """The line of a failed variant's log that names the error (else its last line)."""
    lines = [x.strip() for x in text.strip().splitlines() if x.strip()] or ["?"]
    named = [x for x in lines if "Error" in x or "error:" in x or "Exception" in x]
    return (named or lines)[-1][:110]


def line(tag: str, r: dict) -> str:
    if "error" in r:
        return f"{tag:24s} FAILED: {_why(r['error'])}"
    if "points_per_s" in r and "step_ms" not in r:
        return (
            f"{tag:24s} {r['points_per_s']:.3g} points/s ({r.get('peak_fraction', 0):.0%} of bf16"
            f" peak)  err max {r.get('max_err_mm', float('nan')):.2f} / median "
            f"{r.get('median_err_mm', float('nan')):.3f} mm, 3 poses max "
            f"{r.get('poses3_max_err_mm', float('nan')):.2f} mm"
        )
    if "step_ms" in r:
        return (
            f"{tag:24s} step {r['step_ms']:.2f} ms  ({r.get('bf16_peak_fraction', 0):.1%} of bf16 "
            f"peak)  compile+first {r['compile_and_first_call_s']:.1f} s  loss {r['loss']:.4g}"
        )
    if "error" in r.get("results", [{}])[0]:
        return f"{tag:24s} FAILED"
    return f"{tag:24s} {r}"


def main():
    p = argparse.ArgumentParser(prog="tools/gpu_speed.py")
    p.add_argument("out")
    p.add_argument("--budget", type=float, default=400, help="seconds for all variants")
    p.add_argument("--only", default="forward,train,profile", help="kinds to run")
    p.add_argument("--tags", default="", help="comma list of variant tags (default: all)")
    p.add_argument("--list", action="store_true")
    a = p.parse_args()
    kinds = set(a.only.split(","))
    todo = [v for v in VARIANTS if v[1] in kinds and (not a.tags or v[0] in a.tags.split(","))]
    if a.list:
        for tag, kind, arg, env, lim in todo:
            print(f"{tag:24s} {kind:8s} {arg:28s} {env or ''} (limit {lim} s)")
        return
    os.makedirs(a.out, exist_ok=True)
    t_end = time.monotonic() + a.budget
    table = []
    for tag, kind, arg, env, lim in todo:
        left = t_end - time.monotonic()
        if left < 30:
            table.append(f"{tag:24s} skipped: the budget was spent")
            continue
        out = f"{a.out}/{tag}"
        os.makedirs(out, exist_ok=True)
        log = f"{out}/log.txt"
        cmd = command(kind, arg, out)
        penv = {**os.environ, **env, "OUT": out, "PYTHONUNBUFFERED": "1"}
        # this tree's vsm_jax first (the tools' own folder is what a script's path adds)
        penv["PYTHONPATH"] = ROOT + (
            os.pathsep + penv["PYTHONPATH"] if penv.get("PYTHONPATH") else ""
        )
        if kind == "profile":
            penv["TRAIN_VARIANTS"] = arg
        if kind == "forward":
            penv["MOSAIC_GPU_DUMP_PTXAS"] = "1"  # registers and spills in the log
        t = time.monotonic()
        with open(log, "w") as f:
            f.write(f"+ {' '.join(cmd)}  {env}\n")
            f.flush()
            try:
                rc = subprocess.run(
                    cmd, cwd=ROOT, env=penv, stdout=f, stderr=subprocess.STDOUT,
                    timeout=min(lim, left),
                ).returncode  # fmt: skip
            except subprocess.TimeoutExpired:
                rc = "timeout"
        wall = time.monotonic() - t
        r = result(kind, out, log)
        rec = {"tag": tag, "kind": kind, "arg": arg, "env": env, "rc": rc, "wall_s": wall, **r}
        with open(f"{a.out}/summary.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        table.append(line(tag, r) + ("" if rc == 0 else f"  [rc {rc}]") + f"  ({wall:.0f} s)")
        print(table[-1], flush=True)
        if kind == "profile":  # the profile's table is the answer: show its head
            print(open(log, errors="replace").read()[-3000:], flush=True)
    print("\n== summary (" + os.path.basename(a.out) + ")")
    print("\n".join(table))


if __name__ == "__main__":
    main()
