"""The damage experiment: calibrate, detect, identify and recover on one scenario, as the
paper's resilience study (its Figs. 7-8), for any robot a checkpoint was trained on.

`DamageConfig` holds the sizes of every stage; `PRESETS` names them per machine ("cpu": a
shared 2-core CPU with the learned model; "gpu": one H100; "small": a 2-core CPU with the
exact SDF standing in for the model) and `default_preset()` picks by the device found.
`run_damage` runs the stages and writes OUT/results.json and the figures.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from vsm_jax.core.box import SceneBox
from vsm_jax.core.model import config_from_params, kinematic_features
from vsm_jax.planning import ee_head as E
from vsm_jax.resilience import figures
from vsm_jax.resilience import parts as A
from vsm_jax.resilience.detect import (
    DetectConfig,
    calibrate,
    detect,
    is_params,
    observation_errors,
    summary_error,
)
from vsm_jax.resilience.identify import (
    HypothesisConfig,
    IdentifyConfig,
    diagnose,
    fit_stuck_joint,
    identify_pose,
)
from vsm_jax.resilience.observe import METHODS, observe
from vsm_jax.resilience.recover import RecoverConfig, clamp_joint, clamp_params, recover
from vsm_jax.resilience.scenarios import BrokenMotor, Intact, Scenario
from vsm_jax.robot import description as R
from vsm_jax.training import checkpoint as ckpt

RECOVER_METHODS = ("attach", "finetune")


@dataclasses.dataclass(frozen=True)
class DamageConfig:
    points: int = 4096  # cloud points and free-space samples per observation
    calib_poses: int = 16  # intact held-out poses the detection threshold is calibrated on
    detect_poses: int = 8  # commanded poses of the detection set
    identify_poses: int = 4  # of those, the observations whose pose is searched for
    recover_poses: int = 50  # new observations of the changed body to recover from
    heldout_poses: int = 4  # changed poses the recovery curve is logged on (never trained on)
    width: int = 160  # camera image width in pixels (height: 3/4 of it)
    method: str = "auto"  # observations: "cameras", "exact" (exact geometry) or "auto" (cameras)
    seed: int = 0  # commanded poses and observation sampling
    recover: bool = True  # recover once damage is identified (--no-recover: detect, identify)
    recover_anyway: bool = False  # recover even when nothing is identified (as a topology change)
    recover_method: str = "attach"  # topology change: "attach" a rigid part or "finetune"
    save_model: bool = False  # export the recovered model to OUT/recovery/model
    belief_res: int = 96  # grid points per axis of the belief figure's level sets
    detect: DetectConfig = DetectConfig()
    identify: IdentifyConfig = IdentifyConfig()
    hypothesis: HypothesisConfig = HypothesisConfig()
    recovery: RecoverConfig = RecoverConfig()
    part: A.PartConfig = A.PartConfig()

    def validate(self) -> None:
        for name in (
            "points",
            "calib_poses",
            "detect_poses",
            "identify_poses",
            "width",
            "belief_res",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1; got {getattr(self, name)}")
        if self.recover_poses < self.recovery.val_poses + 1 or self.heldout_poses < 1:
            raise ValueError(
                f"recover_poses={self.recover_poses} must leave training poses beside the "
                f"{self.recovery.val_poses} validation poses, and heldout_poses must be >= 1"
            )
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}; got {self.method!r}")
        if self.recover_method not in RECOVER_METHODS:
            raise ValueError(
                f"recover_method must be one of {RECOVER_METHODS}; got {self.recover_method!r}"
            )


# Recovery: fine-tune from the pretrained model (a topology change) or from its clamp_params
# repair (a broken motor), at a SIREN-sized lr with warm-up, pulled towards the starting
# model by the truncated distillation term, selecting and stopping on a validation split of
# the new observations (never the held-out changed poses).
RECOVER_LR = 3e-6
_RECOVER_COMMON = dict(
    lr=RECOVER_LR,
    distill_weight=1e3,
    distill_clip=0.01,
    val_poses=8,
    residual_tau=0.015,
    loss_weights=(("w_normal", 0.0), ("w_eikonal", 0.0)),
)

PRESETS = {
    # One H100: the full search (~262k candidates per observation) and a recovery batch near
    # the paper's, stopped at 55 s if the validation error has not converged.
    "gpu": DamageConfig(
        points=4096,
        detect=DetectConfig(points=2048),
        identify=IdentifyConfig(grad_steps=30),
        recovery=RecoverConfig(
            steps=4000,
            batch_poses=16,
            surface_points=2048,
            offsurface_points=2048,
            schedule="cosine",
            warmup_steps=200,
            steps_per_call=100,
            eval_every=200,
            patience=5,
            max_seconds=55.0,
            distill_poses=16,
            distill_points=2048,
            **_RECOVER_COMMON,
        ),
    ),
    # A shared 2-core CPU with the learned model (~15 s per observation, ~0.5 s per step).
    "cpu": DamageConfig(
        points=1024,
        detect=DetectConfig(points=1024),
        identify=IdentifyConfig(
            elites=8, samples=64, coarse_steps=8, rounds=16, points=128, chunk=512, shrink=0.7
        ),
        recovery=RecoverConfig(
            steps=300,
            batch_poses=4,
            surface_points=512,
            offsurface_points=512,
            schedule="constant",
            warmup_steps=50,
            eval_every=50,
            patience=4,
            distill_poses=4,
            distill_points=512,
            **_RECOVER_COMMON,
        ),
    ),
    # A 2-core CPU with the exact SDF as the model (--model gt: tens of seconds per observation).
    "small": DamageConfig(
        points=1024,
        detect=DetectConfig(points=1024),
        identify=IdentifyConfig(
            elites=8, samples=128, coarse_steps=8, rounds=24, points=128, chunk=1024, shrink=0.7
        ),
        recovery=RecoverConfig(steps=600, batch_poses=4, surface_points=512, offsurface_points=512),
    ),
}


def default_preset() -> tuple[str, str]:
    """(preset name, why): "gpu" when JAX finds a GPU, else "cpu"."""
    if jax.default_backend() == "gpu":
        return "gpu", f"found {jax.devices()[0].device_kind}"
    return "cpu", f"no GPU found (JAX backend: {jax.default_backend()})"


# --------------------------------------------------------------------------- model and robot


def model_robot(
    config: dict | None,
    robot: str | None,
    num_joints: int | None = None,
    where: str = "the checkpoint",
) -> tuple[R.Robot, str]:
    """The robot of a model: `robot` (a file or scene name) when given, else the one its
    checkpoint config records, else the default robot; (Robot, where it came from). The
    moved joints are the checkpoint's; `num_joints` (the model's) must match them."""
    named = (config or {}).get("robot")
    shown = named.get("path") if isinstance(named, dict) else named
    if robot is not None:
        source = "--robot"
        try:
            own = R.resolve_scene(ckpt.robot_file(shown)) if shown else None
        except FileNotFoundError:
            own = None
        if shown and (own is None or own.resolve() != R.resolve_scene(robot).resolve()):
            source = f"--robot (the checkpoint names {shown})"
    elif named:
        source = "the checkpoint's config"
    else:
        source = "the default robot: no checkpoint config names one"
    r = ckpt.checkpoint_robot(config, robot, where)
    if num_joints is not None and r.num_joints != num_joints:
        raise ValueError(
            f"the model has {num_joints} joint inputs but robot {r.path} moves {r.num_joints} "
            f"joints {r.joint_names}"
        )
    return r, source


def load_model(checkpoint=None, oracle: bool = False, robot: str | None = None):
    """(model, robot, info): the self-model of `checkpoint` (None: the shipped pretrained
    one) and its robot, or with `oracle` the robot's exact SDF standing in for a perfect
    model. info: the model's name, the robot's file and where it came from, the checkpoint's
    directory and scene box."""
    if checkpoint is None and not oracle:
        src, params, name = ckpt.PRETRAINED / "widowx200", ckpt.load_pretrained(), "pretrained"
    elif checkpoint is not None:
        src = Path(checkpoint)
        if not src.exists():
            raise FileNotFoundError(f"checkpoint {src} does not exist")
        params, name = (None, "exact-gt-sdf") if oracle else (ckpt.load_checkpoint(src), str(src))
    else:
        src, params, name = None, None, "exact-gt-sdf"
    cfg = ckpt.checkpoint_config(src) if src is not None else None
    n = config_from_params(params).num_joints if params is not None else None
    where = "the pretrained model" if checkpoint is None else f"checkpoint {checkpoint}"
    r, source = model_robot(cfg, robot, n, where)
    box = (cfg or {}).get("scene_box")
    info = {
        "model": name,
        "robot": r.path,
        "robot_from": source,
        "dir": None if src is None else (src if src.is_dir() else src.parent),
        "scene_box": SceneBox.of(box) if box else r.scene_box,  # the robot's when unrecorded
        "config": cfg,
    }
    return (R.make_gt_sdf(r) if oracle else params), r, info


def frame_head(model, robot: R.Robot, src: Path | None, out: Path, log=print) -> tuple[dict, str]:
    """The frame head of the model's links (`parts`): the one saved beside the model, else
    trained here on its kinematic features and saved to OUT/frame_head."""
    if src is not None and (src / "frame_head.npz").is_file():
        return E.load_head(src, "frame_head")[0], str(src / "frame_head.npz")
    log(f"no frame head beside {src}: training one on the model's kinematic features")
    head, rep = A.train_frame_head(functools.partial(kinematic_features, model), robot)
    E.save_head(out / "frame_head", head, {"features": "kinematic", **rep}, "frame_head")
    return head, f"trained here ({out / 'frame_head'})"


# --------------------------------------------------------------------------- the experiment


def deg(rad, robot=None, joint: str | None = None) -> str:
    """An angle in radians as degrees for people: 30.0°; with the robot and the joint, a
    slide joint's metres as millimetres: 12.0 mm."""
    if robot is not None and joint is not None:
        return robot.joint_text(joint, rad)
    return f"{math.degrees(float(rad)):.1f}°"


class _Bar:
    """A tqdm bar per stage (stderr), or nothing."""

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def __call__(self, total: int, desc: str, unit: str = "pose"):
        # disable=None: shown on a terminal, not in logs and pipes
        return tqdm(
            total=total, desc=desc, unit=unit, disable=None if self.enabled else True, leave=False
        )


def run_damage(
    model,
    robot: R.Robot,
    scenario: Scenario,
    cfg: DamageConfig,
    out,
    info: dict | None = None,
    progress: bool = True,
    log=print,
) -> dict:
    """Runs the experiment on `scenario` of `robot` with `model` (params or an SDF function):

    1. calibrate the detection threshold on intact held-out poses, detect on a commanded set;
    2. identify the pose behind a few of its observations and, if damage was detected, fit
       the stuck-joint hypothesis over all; diagnose;
    3. recover (self-model params only) from new observations of the changed body: a broken
       motor by fine-tuning from its clamp_params repair, a topology change by attaching a
       part (or fine-tuning), the held-out changed poses only logged.

    Writes OUT/results.json, OUT/belief.png, OUT/resilience.png; returns the results."""
    cfg.validate()
    info = info or {}
    box = info.get("scene_box", robot.scene_box)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bar = _Bar(progress)
    dcfg, icfg = cfg.detect, cfg.identify
    obs_kw = dict(n_points=cfg.points, n_off=cfg.points, method=cfg.method, robot=robot)
    obs_kw["scene_box"] = box
    if cfg.method != "exact":
        obs_kw.update(width=cfg.width, height=cfg.width * 3 // 4)
    seeds = np.random.SeedSequence(cfg.seed).generate_state(5)

    def see(scenario, commands, seed, what):
        with bar(len(commands), what) as b:
            return observe(scenario, commands, seed=seed, progress=b.update, **obs_kw)

    t_all = time.perf_counter()

    # 1. Calibrate on intact held-out poses, then detect on a fresh commanded set.
    qc = R.sample_qpos(robot, cfg.calib_poses, int(seeds[0]))
    intact = see(Intact(), qc, 1, "calibration: observing intact poses")
    calib = calibrate(model, intact, dcfg, set_poses=cfg.detect_poses)
    cmd = R.sample_qpos(robot, cfg.detect_poses, int(seeds[1]))
    cur = see(scenario, cmd, 2, "detection: observing the current body")
    orig = see(Intact(), cmd, 2, "detection: observing the original body")
    det = detect(model, cur, calib, orig, dcfg)
    log(
        f"detect: score {det['score_m'] * 1e3:.2f} mm vs threshold {det['threshold_m'] * 1e3:.2f} mm "
        f"-> {'DAMAGE' if det['detected'] else 'ok'}"
    )

    # 2. Identify the pose behind each of a few observations; diagnose.
    k = min(cfg.identify_poses, len(cur))
    t0 = time.perf_counter()
    ids, t_each = [], []
    with bar(k, "identify: searching joint angles", "observation") as b:
        for i in range(k):
            ids.append(identify_pose(model, cur.points[i], robot, icfg, seed=i))
            t_each.append(time.perf_counter() - t0 - sum(t_each))
            b.update(1)
    t_id = (time.perf_counter() - t0) / k
    t_steady = float(np.mean(t_each[1:])) if k > 1 else None  # the first one compiles
    inferred = np.stack([r["angles"] for r in ids])
    t0 = time.perf_counter()
    hyp = None
    if det["detected"]:
        hyp = fit_stuck_joint(model, cur, robot, calib, cfg.hypothesis, detect_cfg=dcfg)
    t_hyp = time.perf_counter() - t0
    diag = diagnose(robot, cur.commands[:k], inferred, det["detected"], hypothesis=hyp)
    if hyp is not None:
        log(
            f"stuck-joint fit over {len(cur)} observations: {hyp['joint']} at "
            f"{deg(hyp['angle_rad'], robot, hyp['joint'])}, score {hyp['score_m'] * 1e3:.2f} mm -> "
            f"{'explained' if hyp['explained'] else 'not explained'} ({t_hyp:.1f} s)"
        )
    where = (
        f" {diag['joint']} at {deg(diag['angle_rad'], robot, diag['joint'])}"
        if diag["joint"]
        else ""
    )
    after = "" if t_steady is None else f", {t_steady:.2f} s after it"
    log(
        f"identify: {diag['identified']}{where} "
        f"({t_id:.2f} s per observation incl. the first compile{after})"
    )

    results = {
        "scenario": _scenario_name(scenario),
        "truth": {"kind": scenario.kind, **dataclasses.asdict(scenario)},
        "model": info.get("model"),
        "robot": robot.path,
        "robot_from": info.get("robot_from"),
        "observation": cur.method,
        "config": _config_dict(cfg),
        "detected": det["detected"],
        "identified": diag["identified"],
        "joint": diag["joint"],
        "angle_deg": diag["angle_deg"],
        "calibration": calib.to_dict(),
        "detect": det,
        "identify": {
            # degrees (millimetres for a slide joint: `units`)
            "units": list(robot.display_units),
            "commands_deg": (cur.commands[:k] * robot.display_scale).round(3).tolist(),
            "actual_deg": (cur.actual[:k] * robot.display_scale).round(3).tolist(),
            "inferred_deg": (inferred * robot.display_scale).round(3).tolist(),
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
    if isinstance(scenario, BrokenMotor) and diag["angle_deg"] is not None:
        j = robot.joint_names.index(scenario.joint)
        results["identify"]["angle_error_deg"] = abs(
            diag["angle_deg"] - scenario.angle_rad * robot.display_scale[j]
        )

    # 3. Recover from new observations of the changed body (self-model params only).
    rec = None
    held = see(
        scenario, R.sample_qpos(robot, cfg.heldout_poses, int(seeds[2])), 3, "held-out changed"
    )
    wanted = diag["identified"] != "none" or cfg.recover_anyway
    if is_params(model) and wanted and cfg.recover:
        results["recovery"], rec = _recover(
            model, robot, scenario, cfg, diag, intact, held, seeds, see, bar, info, out, log
        )
    else:
        results["recovery"] = None
    results["total_time_s"] = time.perf_counter() - t_all
    (out / "results.json").write_text(json.dumps(results, indent=2))

    try:
        figures.belief_figure(
            model,
            rec["params"] if rec else None,
            scenario.kind,
            held,
            out / "belief.png",
            box,
            cfg.belief_res,
            robot,
        )
    except Exception as e:  # a figure must not lose the results
        log(f"belief figure failed: {e!r}")
    figures.resilience_figure(
        results, robot.joint_names, out / "resilience.png", robot.display_units
    )
    return results


def _recover(model, robot, scenario, cfg, diag, intact, held, seeds, see, bar, info, out, log):
    dcfg = cfg.detect
    box = info.get("scene_box", robot.scene_box)
    intact_err = summary_error(observation_errors(model, intact, dcfg))
    before_err = summary_error(observation_errors(model, held, dcfg))
    qn = R.sample_qpos(robot, cfg.recover_poses, int(seeds[3]))
    new = see(scenario, qn, 4, "recovery: observing the changed body")
    rcfg = dataclasses.replace(cfg.recovery, target_m=None)
    start, frozen, clamp_err = model, (), None
    if diag["identified"] == "broken-motor":
        # The identified stuck angle folded into the weights (the zero-training repair,
        # exact) is where fine-tuning starts; the stuck joint's command stays unread.
        j = robot.joint_names.index(diag["joint"])
        start, frozen = clamp_params(model, j, diag["angle_rad"]), (j,)
        clamp_err = summary_error(
            observation_errors(clamp_joint(model, j, diag["angle_rad"]), held, dcfg)
        )
    attach = not frozen and cfg.recover_method == "attach"
    save = out / "recovery" if cfg.save_model else None
    if attach:
        head, head_src = frame_head(model, robot, info.get("dir"), out, log)
        log("recover: fitting an attached part")
        rec = A.recover_with_part(
            model,
            head,
            new,
            held,
            cfg.part,
            cfg.recovery.val_poses,
            detect_cfg=dcfg,
            out_dir=save,
            config=info.get("config"),
        )
        used = cfg.part
    else:
        with bar(rcfg.steps, "recover: fine-tuning", "step") as b:

            def on_point(p):
                b.update(p["step"] - b.n)
                b.set_postfix(error_mm=f"{p['error_m'] * 1e3:.2f}", refresh=False)

            rec = recover(
                start,
                new,
                held,
                save,
                robot,
                rcfg,
                dcfg,
                frozen_joints=frozen,
                scene_box=box,
                callback=on_point,
                config=info.get("config"),
            )
        used = rcfg
    res = {
        "observations": len(new),
        "method": "attach" if attach else "finetune",
        "config": dataclasses.asdict(used),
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
        res["clamp_error_m"] = clamp_err
    if attach:
        res.update(part=rec["part"], frame_head=head_src)
        p = rec["part"]
        if p.get("link") is not None:
            link = robot.body_name(A.link_bodies(robot)[p["link"]])
            radii = np.round(np.asarray(p["radii_m"]) * 1e3, 1).tolist()
            log(
                f"attached part: {p['capsules']} capsule(s) on {link}, radii {radii} mm "
                f"({p['unexplained_points']} unexplained points; fit {p['time_s']:.1f} s)"
            )
    log(
        f"recover: {before_err * 1e3:.2f} -> {rec['selected_error_m'] * 1e3:.2f} mm "
        f"(x{rec['selected_error_m'] / intact_err:.2f} of intact {intact_err * 1e3:.2f} mm; "
        f"step {rec['selected_step']} chosen on {len(rec['val_poses'])} validation observations) "
        f"in {rec['time_s']:.1f} s"
    )
    return res, rec


def _scenario_name(s: Scenario) -> str:
    return {"broken-motor": "broken-motor", "topology-change": "extended-link"}.get(
        s.kind, "intact"
    )


def _config_dict(cfg: DamageConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
