"""Planning benchmark: `python -m experiments.bench plan [--checkpoint DIR] [options]`.

Tasks 1 and 2: all targets in one vmapped, jitted call each (compile apart), judged in
MuJoCo (point distance and physical contact). Task 3: per target the Task 2 goal, then both
planners from one run, side by side on the same goals: the batched trajectory optimiser
(its RRT* fallback counted in its times) and OMPL's RRT* (straight edge first); per-plan
times include the goal; every path replayed in MuJoCo. Sizes from the preset the device
picks (printed first), each overridable. Runs on the pretrained model unless told
otherwise; writes bench/plan-<machine>.json.

    python -m experiments.bench plan                         # the preset for this device
    python -m experiments.bench plan --sdf-source gt --num-targets 20
"""

from __future__ import annotations

import argparse
import dataclasses

from experiments._benchutil import machine_name, write_json
from vsm_jax.cli.common import add_config_args, config_from_args, run
from vsm_jax.planning import targets as T
from vsm_jax.planning import tasks

PROG = "python -m experiments.bench plan"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=sorted(tasks.PRESETS), help="default: by device")
    p.add_argument("--checkpoint", help="self-model directory (default: the pretrained model)")
    p.add_argument("--sdf-source", choices=("model", "gt"), default="model")
    p.add_argument("--robot", help="override the robot the checkpoint records")
    p.add_argument("--ee-head", help="directory with the heads (default: shipped, or trained)")
    p.add_argument("--num-plans", type=int, help="Task 3 targets (default: --num-targets)")
    p.add_argument("--skip-touch", action="store_true", help="Task 3 only")
    p.add_argument("--skip-avoid", action="store_true", help="Tasks 1 and 2 only")
    p.add_argument("--planners", default="trajopt,rrt", help="Task 3 planners, comma-separated")
    p.add_argument("--out", default="bench", help="directory of the JSON (default bench)")
    add_config_args(p, tasks.PlanConfig, defaults=tasks.PRESETS["gpu"])
    return p


def _touch_record(rep: dict) -> dict:
    s = rep["summary"]
    return {
        "all_targets_s": s["all_targets_s"],
        "per_target_s": s["time_s_mean"],
        "compile_plus_first_s": s["compile_s"],
        "point": s["true_distance"],
        "contact": s["contact"],
        **(
            {"baseline_scratch_head": s["baseline_scratch_head"]}
            if "baseline_scratch_head" in s
            else {}
        ),
    }


def main(argv=None) -> dict:
    args = parser().parse_args(argv)
    name, why = (args.preset, "--preset") if args.preset else tasks.device_preset()
    cfg = config_from_args(args, tasks.PRESETS[name])
    print(f"{PROG}: preset {name} ({why}) on {machine_name()}: {tasks.describe(cfg)}", flush=True)
    model = tasks.load_self_model(args.checkpoint, args.sdf_source, args.robot)
    robot = model.robot
    record = {
        "sdf_source": model.source,
        "preset": name,
        "config": dataclasses.asdict(cfg),
        "robot": robot.path,
        "paper_s_per_task": {"task1": 2.92, "task2": 4.93, "task3": 7.43},
    }
    heads = tasks.load_heads(model, cfg, None, args.ee_head, plot=False)
    record["ee_head"] = {
        k: heads.report.get(k) for k in ("ee_source", "test_error_cm", "scratch_test_error_cm")
    }
    if not args.skip_touch:
        centres = tasks.seeded_targets(robot, cfg, None, model.scene_box)
        total = 0.0
        for key, task in (("task1_touch_any", "touch-any"), ("task2_touch_ee", "touch-ee")):
            rep = tasks.run_touch(task, model, heads if task == "touch-ee" else None, cfg, centres)
            record[key] = _touch_record(rep)
            total += rep["summary"]["all_targets_s"]
            c, pt = rep["summary"]["contact"], rep["summary"]["true_distance"]
            print(
                f"{key}: {len(centres)} targets in {rep['summary']['all_targets_s']:.2f} s "
                f"(compile {rep['summary']['compile_s']:.1f} s apart); point median "
                f"{1000 * pt['median_m']:.2f} mm; contact {100 * c['contact_rate']:.0f}% "
                f"(link |d| median {1000 * c['link_abs_distance_median_m']:.2f} mm, p90 "
                f"{1000 * c['link_abs_distance_p90_m']:.2f}; others in p90 "
                f"{1000 * c['others_penetration_p90_m']:.2f} mm)",
                flush=True,
            )
        record["tasks12_total_s"] = total
    if not args.skip_avoid:
        n = args.num_plans or cfg.num_targets
        cube = T.workspace_cube(robot)
        centres = tasks.seeded_targets(
            robot, dataclasses.replace(cfg, num_targets=n), cube, model.scene_box
        )
        planners = tuple(p for p in args.planners.split(",") if p)
        rep = tasks.run_avoid(model, heads, cfg, centres, cube, planners)
        record["task3_avoid"] = {
            "num_plans": n,
            "obstacle": cube.to_json(),
            "checker": {
                k: rep["checker"].get(k)
                for k in ("tau_m", "state_threshold_m", "num_surface_points", "setup_s")
            },
            "compile_s": rep["compile_s"],
            **{p: rep["planners"][p]["summary"] for p in planners},
        }
        for p in planners:
            s = rep["planners"][p]["summary"]
            print(
                f"task3_avoid {p}: {s['plans_found']}/{n} found, {s['collision_free']} "
                f"collision-free in MuJoCo; per plan (goal included) median "
                f"{1000 * s['time_s_median']:.0f} ms, p95 {1000 * s['time_s_p95']:.0f} ms, max "
                f"{1000 * s['time_s_max']:.0f} ms; goal median {1000 * s['goal_s_median']:.0f} ms;"
                f" planners {s['planners']}",
                flush=True,
            )
    write_json("plan", record, args.out)
    return record


def entrypoint(argv=None) -> None:
    run(main, PROG, argv)


if __name__ == "__main__":
    entrypoint()
