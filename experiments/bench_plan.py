"""Planning benchmark: `python -m experiments.bench plan [--inits 2048] [--iters 500] ...`.

Times all targets of Task 1 and Task 2 as one vmapped jitted call (compile apart), and
Task 3 per plan (RRT* with the self-model checker, straight edges excluded from the
RRT*-only figure). Runs on the pretrained model when there is one, else on the exact SDF
(`--sdf-source gt`); writes bench/plan-<machine>.json.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import numpy as np

from experiments._benchutil import machine_name, timed, write_json
from vsm_jax import planning as pl
from vsm_jax.robot import load_robot


def main(argv=None) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--sdf-source", choices=("auto", "model", "gt"), default="auto")
    p.add_argument("--checkpoint")
    p.add_argument("--num-targets", type=int, default=100)
    p.add_argument("--inits", type=int, default=2048)
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--target-chunk", type=int, default=0, help="targets per vmapped call (0: all)")
    p.add_argument("--num-plans", type=int, default=10)
    p.add_argument("--time-limit", type=float, default=1.0)
    p.add_argument("--out", default="bench")
    args = p.parse_args(argv)
    robot = load_robot("widowx200")
    sdf_fn, ee_fn, source = _load(args, robot)
    centres, _ = pl.sample_targets(robot, args.num_targets, seed=0)
    chunk = args.target_chunk or len(centres)
    home = pl.home_qpos(robot)
    record = {
        "sdf_source": source,
        "num_targets": len(centres),
        "inits": args.inits,
        "iters": args.iters,
        "target_chunk": chunk,
    }
    objectives = {
        "task1_touch_any": (pl.metric_objective(sdf_fn), pl.body_gap(sdf_fn)),
        "task2_touch_ee": (pl.ee_objective(sdf_fn, ee_fn), pl.ee_gap(ee_fn)),
    }
    for name, (obj, gap) in objectives.items():
        solve = pl.make_touch_solver(
            obj, robot.lower, robot.upper, args.inits, args.iters, gap_fn=gap, init_qpos=home
        )
        # All targets of a chunk in one call: vmap over (key, target).
        many = jax.jit(jax.vmap(lambda k, c, s=solve: s(k, (c, pl.SPHERE_RADIUS))[:3]))
        keys = jax.random.split(jax.random.PRNGKey(0), len(centres))

        def run_all(many=many, keys=keys):
            outs = [
                many(keys[i : i + chunk], centres[i : i + chunk])
                for i in range(0, len(centres), chunk)
            ]
            return jax.block_until_ready(outs)

        compile_s, run_s, outs = timed(run_all, repeats=1, warmup=1)
        qs = np.concatenate([np.asarray(o[0]) for o in outs])
        true = (
            [pl.true_sphere_distance(robot, q, c) for q, c in zip(qs, centres)]
            if name.startswith("task1")
            else [pl.true_ee_distance(robot, q, c) for q, c in zip(qs, centres)]
        )
        record[name] = {
            "compile_plus_first_s": compile_s,
            "all_targets_s": run_s,
            "per_target_s": run_s / len(centres),
            "median_true_distance_m": float(np.median(true)),
        }
        print(
            f"{name}: {len(centres)} targets in {run_s:.2f} s (compile+first {compile_s:.1f} s), "
            f"median true distance {1000 * np.median(true):.2f} mm"
        )
    record["task3_avoid"] = _bench_rrt(args, robot, sdf_fn, ee_fn, home)
    record["paper_s_per_task"] = {"task1": 2.92, "task2": 4.93, "task3": 7.43}
    write_json("plan", record, args.out)


def _load(args, robot):
    if args.sdf_source in ("auto", "model"):
        try:
            import vsm_jax
            from vsm_jax.model import kinematic_features, query_sdf

            params = (
                vsm_jax.load_checkpoint(args.checkpoint)
                if args.checkpoint
                else vsm_jax.load_pretrained()
            )
            feats = functools.partial(kinematic_features, params)
            q, ee = pl.ee_dataset(robot, 9000, seed=7)
            head, _ = pl.train_head(feats, q, ee)
            return (
                functools.partial(query_sdf, params),
                pl.head_ee_fn(head, feats),
                args.checkpoint or "pretrained",
            )
        except Exception as e:  # no model yet: fall back to the exact SDF unless asked for it
            if args.sdf_source == "model":
                raise
            print(f"no self-model ({e}); benchmarking on the exact SDF")
    return pl.make_fast_gt_sdf(robot), pl.make_exact_ee_fn(robot), "exact ground-truth SDF"


def _bench_rrt(args, robot, sdf_fn, ee_fn, home) -> dict:
    cube = pl.Cube()
    chk = pl.SdfCollisionChecker(sdf_fn, pl.cube_surface_points(cube), tau=0.0)
    t0 = time.perf_counter()
    chk.compile(robot.num_joints)
    compile_s = time.perf_counter() - t0
    tau, _ = pl.tune_tau(robot, cube, chk.clearance, n=500)
    chk.tau = tau + pl.motion_margin(chk.resolution)
    centres, _ = pl.sample_targets(robot, args.num_plans, seed=1, cube=cube)
    solve = jax.jit(
        pl.make_touch_solver(
            pl.ee_objective(sdf_fn, ee_fn),
            robot.lower,
            robot.upper,
            min(args.inits, 512),
            300,
            gap_fn=pl.ee_gap(ee_fn),
        )
    )
    times, rrt_times, solved = [], [], 0
    edge = pl.interpolate_edge(home, home + 1.0, chk.resolution)
    t0 = time.perf_counter()
    chk.motion_valid(edge[0], edge[-1])
    edge_s = time.perf_counter() - t0
    for i, c in enumerate(centres):
        s = solve(jax.random.PRNGKey(i), (c, pl.SPHERE_RADIUS))
        clear = chk.clearance(np.asarray(s.candidates))
        goal = np.asarray(s.candidates)[
            int(np.argmin(np.where(clear >= chk.tau, np.asarray(s.objectives), np.inf)))
        ]
        plan = pl.plan_rrt(chk, robot.lower, robot.upper, home, goal, args.time_limit, seed=i)
        times.append(plan["time_s"])
        if not plan["direct"]:
            rrt_times.append(plan["time_s"])
        solved += plan["solved"]
    out = {
        "checker_compile_s": compile_s,
        "edge_1rad_s": edge_s,
        "per_plan_s_mean": float(np.mean(times)),
        "per_plan_s_max": float(np.max(times)),
        "rrt_only_per_plan_s_mean": float(np.mean(rrt_times)) if rrt_times else None,
        "num_plans": len(centres),
        "solved": int(solved),
        "time_limit_s": args.time_limit,
        "tau_m": chk.tau,
    }
    print(
        f"task3_avoid: {solved}/{len(centres)} plans, {out['per_plan_s_mean']:.3f} s per plan "
        f"(one 1-rad edge check {edge_s * 1000:.1f} ms)"
    )
    return out


if __name__ == "__main__":
    print(machine_name())
    main()
