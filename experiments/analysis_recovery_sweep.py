"""Fine-tuning variants for the extended link, on fixed observation sets (2-core CPU).

The observation sets are those `experiments.damage --size cpu` uses (160x120 cameras; 16
intact calibration poses; per scenario 50 new observations = 42 train + 8 validation and 4
held-out changed poses), rendered once and pickled so every variant sees the same data.

    python -m experiments.analysis_recovery_sweep observe          # -> runs/recovery-sweep/obs.pkl
    python -m experiments.analysis_recovery_sweep --checkpoint results/pretrained-kw30 \
        run ext "<RecoverConfig args>" TAG
    python -m experiments.analysis_recovery_sweep floor            # the exact-SDF floor
    python -m experiments.analysis_recovery_sweep --checkpoint results/pretrained-kw30 errors

`run` prints the RecoverConfig arguments first, the learning curve, then a RESULT line with
the validation-selected and the last held-out error (logs in results/damage/recovery-sweep/).
"""

import argparse
import math
import pickle
import time
from pathlib import Path

import numpy as np

import vsm_jax
from vsm_jax.resilience import damage as D
from vsm_jax.robot import description as R

OBS = "runs/recovery-sweep/obs.pkl"
CAMERA = dict(n_points=1024, n_off=1024, width=160, height=120)


def observe(path):
    robot = D.scene_robot("widowx200")
    seeds = np.random.SeedSequence(0).generate_state(5)
    out = {}
    t = time.perf_counter()
    intact_q = R.sample_qpos(robot, 16, int(seeds[0]))
    out["intact"] = D.observe(D.Intact(), intact_q, seed=1, **CAMERA)
    print("intact", time.perf_counter() - t, flush=True)
    for name, scen in [
        ("ext", D.ExtendedLink()),
        ("wrist", D.BrokenMotor("wrist_angle", np.radians(90))),
    ]:
        held_q = R.sample_qpos(robot, 4, int(seeds[2]))
        new_q = R.sample_qpos(robot, 50, int(seeds[3]))
        out[name + "_held"] = D.observe(scen, held_q, seed=3, **CAMERA)
        out[name + "_new"] = D.observe(scen, new_q, seed=4, **CAMERA)
        print(name, time.perf_counter() - t, flush=True)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(out, f)
    print("wrote", path)


def load(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def report(name, errors, per_pose=False):
    line = (
        f"summary {D.summary_error(errors) * 1e3:.2f} mean {errors['mean'].mean() * 1e3:.2f} "
        f"off {errors['off'].mean() * 1e3:.2f}"
    )
    if per_pose:
        line += " per-pose " + str(np.round((errors["mean"] + errors["off"]) * 1e3, 2))
    print(name, line)


def intact_at_held(obs):
    # the intact body at the held-out commands: what the changed poses would score unchanged
    cmds = obs["ext_held"].commands
    return D.observe(D.Intact(), cmds, seed=3, **CAMERA)


def floor(obs):
    """The exact geometry's own error on the sets: the best any recovered model can do."""
    dcfg = D.DetectConfig(points=1024)
    gi = R.make_gt_sdf(D.scene_robot("widowx200"))
    ge = R.make_gt_sdf(D.scene_robot("widowx200_extended"))
    held = obs["ext_held"]
    for name, m, o in [
        ("gt_intact on intact16", gi, obs["intact"]),
        ("gt_intact on intact@held", gi, intact_at_held(obs)),
        ("gt_ext on ext_held", ge, held),
        ("gt_intact on ext_held", gi, held),
    ]:
        report(name, D.observation_errors(m, o, dcfg))


def errors(obs, model):
    dcfg = D.DetectConfig(points=1024)
    for name, o in [
        ("intact16", obs["intact"]),
        ("ext_held", obs["ext_held"]),
        ("intact@held", intact_at_held(obs)),
        ("wrist_held", obs["wrist_held"]),
        ("ext_new", obs["ext_new"]),
        ("wrist_new", obs["wrist_new"]),
    ]:
        report(name, D.observation_errors(model, o, dcfg), per_pose=True)


def run(obs, model, scen, cfg_args, tag):
    robot = D.scene_robot("widowx200")
    dcfg = D.DetectConfig(points=1024)
    intact_err = D.summary_error(D.observation_errors(model, obs["intact"], dcfg))
    cfg = eval("D.RecoverConfig(" + cfg_args + ")")  # the sweep's variants, as written in logs
    params = model
    if scen == "wrist" and "clamp" in tag:
        # start from the identified stuck angle folded into the weights
        j = robot.joint_names.index("wrist_angle")
        params = D.clamp_params(model, j, math.radians(90.5))
    t = time.perf_counter()
    r = D.recover(
        params, obs[scen + "_new"], obs[scen + "_held"], None, robot, cfg, dcfg, progress=False
    )
    print(f"{scen} {tag} {cfg_args}")
    terms = ("surface", "normal", "eikonal", "observed", "grad_norm")
    for c in r["curve"]:
        val = f"{c['val_error_m'] * 1e3:.2f}" if "val_error_m" in c else "-"
        loss = f"{c['loss']:.1f}" if "loss" in c else "-"
        distill = f"{c['distill']:.4f}" if "distill" in c else "-"
        print(
            f"  step {c['step']:4d} t {c['time_s']:6.1f} held {c['error_m'] * 1e3:.2f} "
            f"val {val} loss {loss} distill {distill}",
            {k: round(v, 4) for k, v in c.items() if k in terms},
        )
    print("changed", r["changed_fraction"])
    sel, fin = r["selected_error_m"], r["final_error_m"]
    print(
        f"RESULT {scen} {tag} intact {intact_err * 1e3:.2f} selected step {r['selected_step']} "
        f"held {sel * 1e3:.2f} = {sel / intact_err:.2f}x final {fin * 1e3:.2f} "
        f"time {r['time_s']:.0f}s (eval {r['eval_s']:.0f}s) wall {time.perf_counter() - t:.0f}"
    )
    train = obs[scen + "_new"].take(np.array([i for i in range(50) if i not in r["val_poses"]]))
    start = D.summary_error(D.observation_errors(params, train, dcfg))
    after = D.summary_error(D.observation_errors(r["params"], train, dcfg))
    print(f"TRAIN error start {start * 1e3:.2f} selected {after * 1e3:.2f}")


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.analysis_recovery_sweep")
    p.add_argument("--obs", default=OBS, help=f"pickled observation sets (default {OBS})")
    p.add_argument(
        "--checkpoint",
        help="the self-model (default: the shipped one; the logs used results/pretrained-kw30)",
    )
    sub = p.add_subparsers(dest="what", required=True)
    sub.add_parser("observe", help="render the observation sets")
    sub.add_parser("floor", help="the exact SDF's error on the sets")
    sub.add_parser("errors", help="the model's error on the sets")
    r = sub.add_parser("run", help="one fine-tuning variant")
    r.add_argument("scenario", choices=("ext", "wrist"))
    r.add_argument("config", help='RecoverConfig keyword arguments, e.g. "lr=3e-6, steps=300"')
    r.add_argument("tag", nargs="?", default="")
    a = p.parse_args(argv)

    def model():
        return vsm_jax.load_checkpoint(a.checkpoint) if a.checkpoint else vsm_jax.load_pretrained()

    if a.what == "observe":
        observe(a.obs)
    elif a.what == "floor":
        floor(load(a.obs))
    elif a.what == "errors":
        errors(load(a.obs), model())
    else:
        run(load(a.obs), model(), a.scenario, a.config, a.tag)


if __name__ == "__main__":
    main()
