"""Damage benchmark: identification of one observation and recovery from 50 observations.

    python -m experiments.bench damage                    # full sizes (the GPU targets)
    python -m experiments.bench damage --size small       # a 2-core CPU

Identification: the jitted search is lowered and compiled first (compile time reported
apart), then timed on several observations (targets: <= 1 s per observation on one H100).
Recovery: fine-tuning on `--observations` exact-geometry observations of a broken-motor body
for `--steps` steps; compile is the first scanned call minus one call's steady time (target:
<= 60 s on one H100). Attach: the topology change's recovery (`vsm_jax.resilience.parts.fit_part`) on
exact-geometry observations of the extended arm, first fit and steady fit. The model is the
pretrained one when shipped, else a SIREN of the paper's size at its initialisation (same
cost per candidate and per step).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments._benchutil import machine_name, timed, write_json
from vsm_jax import resilience as D
from vsm_jax.resilience.experiment import PRESETS
from vsm_jax.robot import description as R

IDENTIFY = {  # the damage experiment's searches ("small": the CPU preset's, shortened)
    "full": PRESETS["gpu"].identify,
    "small": dataclasses.replace(PRESETS["cpu"].identify, coarse_steps=4, rounds=8, shrink=0.6),
}


def _recover_sizes() -> dict:
    """The recovery configuration of the damage experiment's presets ("full": its GPU size),
    run for a fixed number of steps (no early stop) so the per-step time is measured."""
    gpu = dataclasses.replace(PRESETS["gpu"].recovery, max_seconds=None, patience=10**6)
    small = dataclasses.replace(
        PRESETS["cpu"].recovery,
        batch_poses=2,
        surface_points=256,
        offsurface_points=256,
        distill_poses=2,
        distill_points=256,
        max_seconds=None,
        patience=10**6,
    )
    return {
        "full": dict(cfg=dataclasses.replace(gpu, steps=1000), points=PRESETS["gpu"].points),
        "small": dict(cfg=dataclasses.replace(small, steps=150), points=512),
    }


def _model(kind: str):
    if kind == "pretrained":
        import vsm_jax

        try:
            return vsm_jax.load_pretrained(), "pretrained"
        except (FileNotFoundError, OSError, ValueError) as e:
            print(f"no pretrained model ({e}); timing a paper-size SIREN at initialisation")
    from vsm_jax.core.model import ModelConfig, init_params

    return init_params(jax.random.PRNGKey(0), ModelConfig()), "paper-size-init"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--size", choices=("full", "small"), default="full")
    ap.add_argument("--model", choices=("pretrained", "init"), default="pretrained")
    ap.add_argument("--observations", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--matmul-dtype", choices=("float32", "bfloat16"), default="float32")
    ap.add_argument("--skip-recovery", action="store_true")
    ap.add_argument("--skip-attach", action="store_true")
    ap.add_argument("--out", default="bench")
    args = ap.parse_args(argv)

    robot = D.scene_robot("widowx200")
    params, model_name = _model(args.model)
    icfg = dataclasses.replace(IDENTIFY[args.size], matmul_dtype=args.matmul_dtype)
    rsz = _recover_sizes()[args.size]
    scen = D.BrokenMotor("elbow", 0.5)
    obs = D.observe(
        scen,
        R.sample_qpos(robot, args.observations + 1, 7),
        n_points=rsz["points"],
        n_off=rsz["points"],
        method="exact",
        seed=7,
    )

    # Identification: compile apart, then steady state per observation.
    fn, p = D.make_identify(params, icfg)
    pts = jnp.asarray(D.subsample(obs.points[0], icfg.points))
    lo, hi = jnp.asarray(robot.lower), jnp.asarray(robot.upper)
    t0 = time.perf_counter()
    compiled = fn.lower(p, pts, lo, hi, jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0
    _, steady, _ = timed(
        lambda k: compiled(p, pts, lo, hi, k), jax.random.PRNGKey(1), repeats=args.repeats
    )
    rec = {
        "model": model_name,
        "size": args.size,
        "identify": {
            "config": dataclasses.asdict(icfg),
            "candidates": icfg.candidates,
            "compile_s": compile_s,
            "seconds_per_observation": steady,
            "candidate_points_per_s": icfg.candidates * icfg.points / steady,
            "target_s_h100": 1.0,
        },
    }
    print(
        f"identify: {steady:.3f} s / observation ({icfg.candidates} candidates x {icfg.points} points), "
        f"compile {compile_s:.1f} s"
    )

    if not args.skip_recovery:
        train_obs, held = (
            obs.take(np.arange(args.observations)),
            obs.take(np.array([args.observations])),
        )
        base = rsz["cfg"]
        spc = base.steps_per_call
        with tempfile.TemporaryDirectory() as tmp:
            # one run, its error logged after every scanned call: the first call holds the compile
            full = D.recover(
                params,
                train_obs,
                held,
                tmp,
                robot,
                dataclasses.replace(base, eval_every=spc),
                log=lambda *a: None,
            )
        cv = full["curve"]
        first_call = full["first_call_s"]
        # steady: the fine-tuning calls after the first, less the host-side error logging
        steady_step = (
            cv[-1]["time_s"]
            - cv[1]["time_s"]
            - full["eval_s"] * (len(cv) - 2) / max(len(cv) - 1, 1)
        ) / max(cv[-1]["step"] - cv[1]["step"], 1)
        rec["recovery"] = {
            "observations": args.observations,
            "config": dataclasses.asdict(base),
            "points_per_pose": base.surface_points + base.offsurface_points,
            "steps": cv[-1]["step"],
            "wall_s_incl_compile": full["time_s"],
            "eval_s": full["eval_s"],
            "error_before_m": cv[0]["error_m"],
            "error_after_m": cv[-1]["error_m"],
            "first_call_s_incl_compile": first_call,
            "compile_s_est": max(first_call - spc * steady_step, 0.0),
            "steady_s_per_step": steady_step,
            "steps_in_60_s": 60.0 / steady_step,
            "target_s_h100": 60.0,
        }
        print(
            f"recover: {steady_step * 1e3:.1f} ms / step ({base.batch_poses} poses x "
            f"{base.surface_points + base.offsurface_points} points + distillation "
            f"{base.distill_poses} x {base.distill_points}); {60 / steady_step:.0f} steps in 60 s"
        )
    if not args.skip_attach:
        rec["attach"] = _bench_attach(params, robot, args.observations, rsz["points"])
    rec["machine_name"] = machine_name()
    write_json("damage", rec, args.out)
    return rec


def _bench_attach(params, robot, n_obs: int, points: int) -> dict:
    """The topology change's recovery (vsm_jax.resilience.parts.fit_part) on exact-geometry observations
    of the extended arm: the first fit (compiles) and a second, steady one."""
    from vsm_jax.planning import ee_head as E
    from vsm_jax.resilience import parts as A
    from vsm_jax.training.checkpoint import PRETRAINED

    if not isinstance(params, dict) or not (PRETRAINED / "widowx200" / "frame_head.npz").is_file():
        return {"skipped": "needs the pretrained model and its frame head"}
    head, _ = E.load_head(PRETRAINED / "widowx200", "frame_head")
    obs = D.observe(
        D.ExtendedLink(),
        R.sample_qpos(robot, n_obs, 11),
        n_points=points,
        n_off=points,
        method="exact",
        seed=11,
    )
    val = min(8, n_obs // 4)
    tr, va = obs.take(np.arange(val, n_obs)), obs.take(np.arange(val))
    cfg = A.PartConfig()
    t0 = time.perf_counter()
    rep = A.fit_part(params, head, tr, va, cfg)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    A.fit_part(params, head, tr, va, cfg)
    steady = time.perf_counter() - t0
    out = {
        "observations": n_obs,
        "points_per_pose": 2 * points,
        "candidates": len(rep["candidates"]),
        "adam_steps_each": cfg.steps,
        "first_fit_s_incl_compile": first,
        "steady_fit_s": steady,
        "link": rep.get("link"),
        "val_error_before_m": rep["base_val_error_m"],
        "val_error_after_m": rep.get("val_error_m"),
        "target_s_h100": 60.0,
    }
    print(f"attach: fit {steady:.2f} s steady ({first:.2f} s with compile), link {out['link']}")
    return out


if __name__ == "__main__":
    main()
