"""Resilience experiment: detect, identify and recover from damage (the paper's Figs. 7-8).

    python -m experiments.damage --scenario broken-motor --joint wrist_angle --angle 90 --out runs/damage-bm
    python -m experiments.damage --scenario extended-link --out runs/damage-ext
    python -m experiments.damage --scenario broken-motor --joint elbow --angle 30 --model gt --size small --out DIR

Writes DIR/results.json (detected, identified, joint, angle_deg, the errors, the recovery
curve and its time) and DIR/belief.png (Fig. 7B-C: the model's belief before and after
recovery beside the true body) and DIR/resilience.png (Fig. 8: detect / identify / recover).
`--model gt` uses the exact ground-truth SDF as a perfect self-model (detect and identify
only: it cannot be fine-tuned).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from vsm_jax.resilience import damage as D
from vsm_jax.robot import description as R

# Recovery (README, "Resilience"): fine-tune from the pretrained model (a topology change) or
# from its clamp_params repair (a broken motor), at a SIREN-sized lr with warm-up, pulled
# towards the starting model by the truncated distillation term, selecting and stopping on a
# validation split of the new observations (never the held-out changed poses).
RECOVER_LR = 3e-6
RECOVER_COMMON = dict(
    distill_weight=1e3,
    distill_clip=0.01,
    val_poses=8,
    residual_tau=0.015,
    loss_weights=(("w_normal", 0.0), ("w_eikonal", 0.0)),
)
SIZES = {
    # One H100: the full search (~262k candidates per observation) and a recovery batch near
    # the paper's, stopped at 60 s (the target) if the validation error has not converged.
    "gpu": dict(
        identify=D.IdentifyConfig(grad_steps=30),
        recover=D.RecoverConfig(
            steps=4000,
            batch_poses=16,
            surface_points=2048,
            offsurface_points=2048,
            lr=RECOVER_LR,
            schedule="cosine",
            warmup_steps=200,
            steps_per_call=100,
            eval_every=200,
            patience=5,
            max_seconds=55.0,
            **RECOVER_COMMON,
            distill_poses=16,
            distill_points=2048,
        ),
        points=4096,
    ),
    # A shared 2-core CPU with the learned model (~15 s per observation, ~0.5 s per step).
    "cpu": dict(
        identify=D.IdentifyConfig(
            elites=8, samples=64, coarse_steps=8, rounds=16, points=128, chunk=512, shrink=0.7
        ),
        recover=D.RecoverConfig(
            steps=300,
            batch_poses=4,
            surface_points=512,
            offsurface_points=512,
            lr=RECOVER_LR,
            schedule="constant",
            warmup_steps=50,
            eval_every=50,
            patience=4,
            **RECOVER_COMMON,
            distill_poses=4,
            distill_points=512,
        ),
        points=1024,
    ),
    # Small enough for a 2-core CPU (tens of seconds per observation with the exact SDF).
    "small": dict(
        identify=D.IdentifyConfig(
            elites=8, samples=128, coarse_steps=8, rounds=24, points=128, chunk=1024, shrink=0.7
        ),
        recover=D.RecoverConfig(
            steps=600, batch_poses=4, surface_points=512, offsurface_points=512
        ),
        points=1024,
    ),
}
SIZES["full"] = SIZES["gpu"]  # the name earlier runs used


def load_model(args):
    if args.model == "gt":
        return R.make_gt_sdf(D.scene_robot("widowx200"))
    import vsm_jax

    return (
        vsm_jax.load_checkpoint(args.checkpoint) if args.checkpoint else vsm_jax.load_pretrained()
    )


def frame_head(args, model, robot, out: Path) -> tuple[dict, str]:
    """The frame head of the model's links (vsm_jax.attach): the one shipped beside the
    model, else trained here on its kinematic features and saved to OUT/frame_head."""
    import functools

    from vsm_jax.core.model import kinematic_features
    from vsm_jax.planning import ee_head as E
    from vsm_jax.resilience import parts as A
    from vsm_jax.training.checkpoint import PRETRAINED

    src = Path(args.checkpoint) if args.checkpoint else PRETRAINED / "widowx200"
    if (src / "frame_head.npz").is_file():
        return E.load_head(src, "frame_head")[0], str(src / "frame_head.npz")
    print(f"no frame head beside {src}: training one on its kinematic features")
    head, rep = A.train_frame_head(functools.partial(kinematic_features, model), robot)
    E.save_head(out / "frame_head", head, {"features": "kinematic", **rep}, "frame_head")
    return head, f"trained here ({out / 'frame_head'})"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--scenario", required=True, choices=("broken-motor", "extended-link", "intact")
    )
    ap.add_argument("--joint", help="broken-motor: the stuck joint")
    ap.add_argument(
        "--angle", type=float, help="broken-motor: its stuck angle in degrees (paper: 90)"
    )
    ap.add_argument(
        "--checkpoint", help="self-model run/model directory (default: the pretrained model)"
    )
    ap.add_argument("--model", choices=("checkpoint", "gt"), default="checkpoint")
    ap.add_argument("--out", required=True)
    ap.add_argument("--size", choices=tuple(SIZES), default="full")
    ap.add_argument("--method", choices=("auto", "cameras", "exact"), default="auto")
    ap.add_argument(
        "--calib-poses", type=int, default=16, help="intact held-out poses for the threshold"
    )
    ap.add_argument(
        "--detect-poses", type=int, default=8, help="commanded poses of the detection set"
    )
    ap.add_argument(
        "--identify-poses", type=int, default=4, help="of those, observations identified"
    )
    ap.add_argument(
        "--recover-poses", type=int, default=50, help="new observations to fine-tune on"
    )
    ap.add_argument(
        "--heldout-poses", type=int, default=4, help="changed poses the recovery curve uses"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-recover", action="store_true", help="detect and identify only")
    ap.add_argument(
        "--recover-anyway",
        action="store_true",
        help="fine-tune even when nothing is identified (as for a topology change: no joint "
        "frozen), e.g. when the body is known to have changed",
    )
    # (kept so that recorded commands still run: observers now compile once per scene, the
    # sampling seed being an argument of the compiled pipeline)
    ap.add_argument("--single-observer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument(
        "--save-model", action="store_true", help="export the recovered model to DIR/recovery/model"
    )
    ap.add_argument(
        "--recover-method",
        choices=("attach", "finetune"),
        default="attach",
        help="recovery from a topology change: attach a rigid part to a link's frame "
        "(vsm_jax.attach, default) or fine-tune the whole field (damage.recover); a broken "
        "motor is always fine-tuned from its clamp_params repair",
    )
    ap.add_argument("--width", type=int, default=160, help="camera image width (height: 3/4)")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = SIZES[args.size]
    scen = D.make_scenario(args.scenario, args.joint, args.angle)
    robot = D.scene_robot("widowx200")
    model = load_model(args)
    npts = size["points"]
    dcfg = D.DetectConfig(points=min(2048, npts))
    obs_kw = dict(n_points=npts, n_off=npts, method=args.method)
    if args.method != "exact":
        obs_kw.update(width=args.width, height=args.width * 3 // 4)
    seeds = np.random.SeedSequence(args.seed).generate_state(5)

    def observe(scenario, commands, seed):
        return D.observe(scenario, commands, seed=seed, **obs_kw)

    t_all = time.perf_counter()

    # 1. Calibrate on intact held-out poses, then detect on a fresh commanded set.
    intact = observe(D.Intact(), R.sample_qpos(robot, args.calib_poses, int(seeds[0])), 1)
    calib = D.calibrate(model, intact, dcfg, set_poses=args.detect_poses)
    cmd = R.sample_qpos(robot, args.detect_poses, int(seeds[1]))
    cur = observe(scen, cmd, 2)
    orig = observe(D.Intact(), cmd, 2)
    det = D.detect(model, cur, calib, orig, dcfg)
    print(
        f"detect: score {det['score_m'] * 1e3:.2f} mm vs threshold {det['threshold_m'] * 1e3:.2f} mm "
        f"-> {'DAMAGE' if det['detected'] else 'ok'}"
    )

    # 2. Identify the pose behind each of a few observations; diagnose.
    k = min(args.identify_poses, len(cur))
    icfg = size["identify"]
    t0 = time.perf_counter()
    ids, t_each = [], []
    for i in range(k):
        ids.append(D.identify_pose(model, cur.points[i], robot, icfg, seed=i))
        t_each.append(time.perf_counter() - t0 - sum(t_each))
    t_id = (time.perf_counter() - t0) / k
    t_steady = float(np.mean(t_each[1:])) if k > 1 else None  # the first one compiles
    inferred = np.stack([r["angles"] for r in ids])
    t0 = time.perf_counter()
    hyp = D.fit_stuck_joint(model, cur, robot, calib, detect_cfg=dcfg) if det["detected"] else None
    t_hyp = time.perf_counter() - t0
    diag = D.diagnose(robot, cur.commands[:k], inferred, det["detected"], hypothesis=hyp)
    if hyp is not None:
        print(
            f"stuck-joint fit over {len(cur)} observations: {hyp['joint']} at {hyp['angle_deg']:.1f} deg, "
            f"score {hyp['score_m'] * 1e3:.2f} mm -> {'explained' if hyp['explained'] else 'not explained'} "
            f"({t_hyp:.1f} s)"
        )
    print(
        f"identify: {diag['identified']} joint={diag['joint']} angle={diag['angle_deg']} "
        f"({t_id:.2f} s per observation incl. the first compile; "
        f"{t_steady if t_steady is None else round(t_steady, 3)} s after it)"
    )

    results = {
        "scenario": args.scenario,
        "truth": dataclasses.asdict(scen)
        if isinstance(scen, D.BrokenMotor)
        else {"scene": scen.scene},
        "model": "exact-gt-sdf" if args.model == "gt" else (args.checkpoint or "pretrained"),
        "observation": cur.method,
        "size": args.size,
        "detected": det["detected"],
        "identified": diag["identified"],
        "joint": diag["joint"],
        "angle_deg": diag["angle_deg"],
        "calibration": calib.to_dict(),
        "detect": det,
        "identify": {
            "commands_deg": np.degrees(cur.commands[:k]).round(3).tolist(),
            "actual_deg": np.degrees(cur.actual[:k]).round(3).tolist(),
            "inferred_deg": np.degrees(inferred).round(3).tolist(),
            "cost_m": [r["cost_m"] for r in ids],
            "candidates_per_observation": icfg.candidates,
            "seconds_per_observation": t_id,
            "seconds_per_observation_after_first": t_steady,
            "seconds_each": t_each,
            **{k2: diag[k2] for k2 in ("max_deviation_deg", "inferred_spread_deg")},
            "free_search_joint": diag.get("free_search_joint"),
        },
        "stuck_joint_fit": None if hyp is None else {**hyp, "seconds": t_hyp},
    }
    if isinstance(scen, D.BrokenMotor) and diag["angle_deg"] is not None:
        results["identify"]["angle_error_deg"] = abs(
            diag["angle_deg"] - math.degrees(scen.angle_rad)
        )

    # 3. Recover: fine-tune on new observations of the changed body (self-model params only).
    rec = None
    held = observe(scen, R.sample_qpos(robot, args.heldout_poses, int(seeds[2])), 3)
    wanted = diag["identified"] != "none" or args.recover_anyway
    if isinstance(model, dict) and wanted and not args.no_recover:
        intact_err = D.summary_error(D.observation_errors(model, intact, dcfg))
        before_err = D.summary_error(D.observation_errors(model, held, dcfg))
        new = observe(scen, R.sample_qpos(robot, args.recover_poses, int(seeds[3])), 4)
        rcfg = dataclasses.replace(size["recover"], target_m=None)
        start, frozen, clamp_err = model, (), None
        if diag["identified"] == "broken-motor":
            # The identified stuck angle folded into the weights (the zero-training repair,
            # exact) is where fine-tuning starts; the stuck joint's command stays unread.
            j = robot.joint_names.index(diag["joint"])
            start, frozen = D.clamp_params(model, j, diag["angle_rad"]), (j,)
            clamp_err = D.summary_error(
                D.observation_errors(D.clamp_joint(model, j, diag["angle_rad"]), held, dcfg)
            )
        attach = not frozen and args.recover_method == "attach"
        if attach:
            from vsm_jax.resilience import parts as A

            rcfg = A.PartConfig()
            head, head_src = frame_head(args, model, robot, out)
            rec = A.recover_with_part(
                model,
                head,
                new,
                held,
                rcfg,
                val_poses=size["recover"].val_poses,
                detect_cfg=dcfg,
                out_dir=out / "recovery" if args.save_model else None,
            )
        else:
            rec = D.recover(
                start,
                new,
                held,
                out / "recovery" if args.save_model else None,
                robot,
                rcfg,
                dcfg,
                frozen_joints=frozen,
            )
        results["recovery"] = {
            "observations": len(new),
            "method": "attach" if attach else "finetune",
            "config": dataclasses.asdict(rcfg),
            "start": "clamp_params (identified stuck angle)" if frozen else "pretrained",
            "curve": rec["curve"],
            "time_s": rec["time_s"],
            "eval_s": rec["eval_s"],
            "steps": rec["steps"],
            "loss": rec["loss_kind"],
            "intact_error_m": intact_err,
            "before_error_m": before_err,
            "start_error_m": rec["curve"][0]["error_m"],
            "selected_by": rec["selected_by"],
            "selected_step": rec["selected_step"],
            "val_poses": rec["val_poses"],
            "after_error_m": rec["selected_error_m"],
            "final_error_m": rec["final_error_m"],
            "ratio_to_intact": rec["selected_error_m"] / intact_err,
            "target_ratio": 1.5,
        }
        if clamp_err is not None:
            results["recovery"]["clamp_error_m"] = clamp_err
        if attach:
            results["recovery"].update(part=rec["part"], frame_head=head_src)
            p = rec["part"]
            if p.get("link") is not None:
                print(
                    f"attached part: {p['capsules']} capsule(s) on {robot.body_name(A.link_bodies(robot)[p['link']])}, "
                    f"radii {np.round(np.asarray(p['radii_m']) * 1e3, 1).tolist()} mm "
                    f"({p['unexplained_points']} unexplained points; fit {p['time_s']:.1f} s)"
                )
        print(
            f"recover: {before_err * 1e3:.2f} -> {rec['selected_error_m'] * 1e3:.2f} mm "
            f"(x{rec['selected_error_m'] / intact_err:.2f} of intact {intact_err * 1e3:.2f} mm; "
            f"step {rec['selected_step']} chosen on {len(rec['val_poses'])} validation observations) "
            f"in {rec['time_s']:.1f} s"
        )
    else:
        results["recovery"] = None
    results["total_time_s"] = time.perf_counter() - t_all
    (out / "results.json").write_text(json.dumps(results, indent=2))

    try:
        belief_figure(model, rec["params"] if rec else None, robot, scen, held, out / "belief.png")
    except Exception as e:  # a figure must not lose the results
        print(f"belief figure failed: {e!r}")
    resilience_figure(results, robot, out / "resilience.png")
    print(f"wrote {out / 'results.json'}")
    return results


# --------------------------------------------------------------------------- figures


def _surface_points(model, a, res: int = 96, eps: float | None = None) -> np.ndarray:
    """Grid points near the model's zero level set (a light stand-in for a mesh)."""
    import jax
    import jax.numpy as jnp

    from vsm_jax.core.model import PAPER_SCENE_BOX, query_sdf

    lo, hi = np.asarray(PAPER_SCENE_BOX[0]), np.asarray(PAPER_SCENE_BOX[1])
    axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    f = (lambda x, q: query_sdf(model, x, q)) if isinstance(model, dict) else model
    fn = jax.jit(jax.vmap(f, in_axes=(0, None)))
    d = np.concatenate(
        [np.asarray(fn(jnp.asarray(c), jnp.asarray(a))) for c in np.array_split(g, 16)]
    )
    eps = eps or 0.6 * float(np.max(hi - lo)) / res
    return g[np.abs(d) < eps]


def belief_figure(model, recovered, robot, scen, held: D.Observation, path: Path) -> None:
    """Fig. 7B-C: the robot's belief (model at the commanded angles) before and after recovery,
    beside the true changed body, for one held-out changed pose."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cmd, truth = held.commands[0], held.points[0]
    panels = [("belief before recovery", _surface_points(model, cmd))]
    if recovered is not None:
        panels.append(("belief after recovery", _surface_points(recovered, cmd)))
    panels.append(("true body (observed)", truth))
    fig = plt.figure(figsize=(4.2 * len(panels), 4.4))
    for i, (title, p) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        p = p[np.random.default_rng(0).permutation(len(p))[:6000]]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=1, c=p[:, 2], cmap="viridis")
        ax.set(xlim=(-0.45, 0.45), ylim=(-0.45, 0.45), zlim=(0, 0.84), title=title)
        ax.set_box_aspect((1, 1, 0.93))
        ax.view_init(elev=20, azim=135)
    fig.suptitle(f"{scen.kind}: commanded {np.degrees(cmd).round(0).tolist()} deg")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def resilience_figure(results: dict, robot, path: Path) -> None:
    """Fig. 8: detect (errors vs threshold), identify (inferred vs commanded angles), recover."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    det, stat = results["detect"], results["detect"]["stat"]
    n = len(det[f"current_{stat}_m"])
    x = np.arange(n)
    ax[0].bar(
        x - 0.2, np.asarray(det[f"original_{stat}_m"]) * 1e3, 0.4, label="original (intact) body"
    )
    ax[0].bar(x + 0.2, np.asarray(det[f"current_{stat}_m"]) * 1e3, 0.4, label="current body")
    ax[0].axhline(det["threshold_m"] * 1e3, color="k", ls="--", label="threshold (intact held-out)")
    ax[0].set(
        xlabel="commanded pose",
        ylabel=f"prediction error ({stat}, mm)",
        yscale="log",
        title=f"detect: {'damage' if results['detected'] else 'no damage'}",
    )
    ax[0].legend(fontsize=8)
    idr = results["identify"]
    c, a = np.asarray(idr["commands_deg"]), np.asarray(idr["inferred_deg"])
    for j, name in enumerate(robot.joint_names):
        ax[1].scatter(c[:, j], a[:, j], label=name, s=30)
    lim = [-180, 180]
    ax[1].plot(lim, lim, "k:", lw=1)
    ax[1].set(
        xlabel="commanded angle (deg)",
        ylabel="inferred angle (deg)",
        xlim=lim,
        ylim=lim,
        title=f"identify: {results['identified']}"
        + (f" ({results['joint']} at {results['angle_deg']:.1f} deg)" if results["joint"] else ""),
    )
    ax[1].legend(fontsize=8)
    rec = results.get("recovery")
    if rec:
        cv = rec["curve"]
        ax[2].plot(
            [p["time_s"] for p in cv],
            [p["error_m"] * 1e3 for p in cv],
            "o-",
            label="held-out changed pose",
        )
        ax[2].axhline(
            rec["intact_error_m"] * 1e3, color="g", ls="--", label="intact model on intact body"
        )
        ax[2].axhline(
            1.5 * rec["intact_error_m"] * 1e3, color="g", ls=":", label="1.5 x intact (target)"
        )
        ax[2].set(
            xlabel="recovery time (s)",
            ylabel="error (mm)",
            title=f"recover ({rec.get('method', 'finetune')}): {rec['time_s']:.0f} s",
        )
        ax[2].legend(fontsize=8)
    else:
        ax[2].text(
            0.5,
            0.5,
            "no recovery run\n(fixed oracle model or nothing detected)",
            ha="center",
            va="center",
        )
        ax[2].set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
