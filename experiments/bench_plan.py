"""Planning benchmark: `python -m experiments.bench plan [--checkpoint DIR] [--inits 2048] ...`.

Times all targets of Task 1 and Task 2 as one vmapped jitted call (compile apart), and
Task 3 per plan (goal choice + straight edge / RRT* with the self-model checker, each path
replayed in MuJoCo; the blocked-edge plans also apart). Runs on the learned model given by
--checkpoint (or the pretrained one with --sdf-source model), else on the exact SDF; writes
bench/plan-<machine>.json through experiments._benchutil.write_json. Unattended on a GPU:

    python -m experiments.bench_plan --checkpoint runs/default
CPU (smaller Task 1/2 batches):
    python -m experiments.bench_plan --inits 128 --iters 300 --rrt-inits 128
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import numpy as np

from experiments._benchutil import machine_name, timed, write_json
from vsm_jax import planning as pl
from vsm_jax.robot.description import load_robot


def main(argv=None) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--sdf-source", choices=("auto", "model", "gt"), default="auto")
    p.add_argument("--checkpoint")
    p.add_argument("--num-targets", type=int, default=100)
    p.add_argument("--inits", type=int, default=2048)
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--target-chunk", type=int, default=0, help="targets per vmapped call (0: all)")
    p.add_argument("--num-plans", type=int, default=100)
    p.add_argument("--time-limit", type=float, default=1.0, help="Task 3 seconds per plan")
    p.add_argument("--rrt-inits", type=int, default=512, help="Task 3's Task 2 candidates B")
    p.add_argument("--rrt-iters", type=int, default=300)
    p.add_argument("--goals", type=int, default=1, help="Task 3 goal states (1: Task 2's)")
    p.add_argument("--tune-poses", type=int, default=1000, help="held-out poses to tune tau")
    p.add_argument("--skip-touch", action="store_true", help="Task 3 only")
    p.add_argument(
        "--ee-head",
        help="directory with ee_head.npz (default: the head shipped with the pretrained model; "
        "with --checkpoint, one trained here)",
    )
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
    for name, (obj, gap) in ({} if args.skip_touch else objectives).items():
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
    """(sdf_fn, ee_fn, source): the learned model from --checkpoint (or the pretrained one with
    --sdf-source model), with an end-effector head on its frozen kinematic features (the
    shipped one for the pretrained model, else trained here); otherwise the exact SDF and forward kinematics."""
    want_model = args.sdf_source == "model" or (args.sdf_source == "auto" and args.checkpoint)
    if want_model:
        try:
            import vsm_jax
            from vsm_jax.core.model import kinematic_features, query_sdf

            params = (
                vsm_jax.load_checkpoint(args.checkpoint)
                if args.checkpoint
                else vsm_jax.load_pretrained()
            )
            feats = functools.partial(kinematic_features, params)
            head, head_src = _ee_head(args, robot, feats)
            return (
                functools.partial(query_sdf, params),
                pl.head_ee_fn(head, feats),
                f"{args.checkpoint or 'pretrained'}; end-effector head {head_src}",
            )
        except Exception as e:  # unattended runs: fall back to the exact SDF unless asked for it
            if args.sdf_source == "model":
                raise
            print(f"no self-model ({e!r}); benchmarking on the exact SDF")
    return pl.make_fast_gt_sdf(robot), pl.make_exact_ee_fn(robot), "exact ground-truth SDF"


def _ee_head(args, robot, feats) -> tuple[dict, str]:
    """The end-effector head on the frozen features: --ee-head, else the shipped one for the
    pretrained model, else trained here (20,000 seeded poses, 800 L-BFGS steps)."""
    from pathlib import Path

    from experiments.plan import SHIPPED_HEAD

    src = args.ee_head or (None if args.checkpoint else SHIPPED_HEAD)
    if src is not None and (Path(src) / pl.ee_head.HEAD_FILES[0]).is_file():
        print(f"end-effector head loaded from {src}")
        return pl.load_head(src)[0], f"loaded from {src}"
    q, ee = pl.ee_dataset(robot, 20000, seed=7)
    t0 = time.perf_counter()
    head, _ = pl.train_head(feats, q, ee, steps=800)
    print(f"end-effector head trained in {time.perf_counter() - t0:.1f} s")
    return head, "trained here (20,000 poses, 800 L-BFGS steps)"


def _bench_rrt(args, robot, sdf_fn, ee_fn, home) -> dict:
    """Task 3 as experiments.plan runs it: all targets' Task 2 candidates in one vmapped call,
    then per target the goal choice, the straight edge / RRT* (RRTConnect fallback) and the
    MuJoCo replay. Per-plan times exclude the Task 2 solve (reported apart)."""
    cube = pl.Cube()
    chk, rep = pl.build_checker(robot, sdf_fn, cube, n_tune=args.tune_poses)
    centres, _ = pl.sample_targets(robot, args.num_plans, seed=0, cube=cube)
    solve = pl.make_touch_solver(
        pl.ee_objective(sdf_fn, ee_fn),
        robot.lower,
        robot.upper,
        args.rrt_inits,
        args.rrt_iters,
        gap_fn=pl.ee_gap(ee_fn),
        init_qpos=home,
    )
    many = jax.jit(jax.vmap(lambda k, c: solve(k, (c, pl.SPHERE_RADIUS))[3:]))
    keys = jax.random.split(jax.random.PRNGKey(1), len(centres))
    ik_compile_s, ik_s, (cands, objs) = timed(many, keys, centres, repeats=1, warmup=1)
    cands, objs = np.asarray(cands), np.asarray(objs)
    edge = (home, np.clip(home + 1.0, robot.lower, robot.upper))
    _, edge_s, _ = timed(lambda: chk.motion_valid(*edge), repeats=20)
    plans, free, ee_gaps = [], [], []
    edges0, states0 = chk.edges_checked, chk.states_checked
    for i, (c, q, o) in enumerate(zip(centres, cands, objs)):
        t0 = time.perf_counter()
        goals = pl.select_goals(
            q, o, chk.clearance(q), chk.state_threshold, max_goals=args.goals, order="objective"
        )
        t_goal = time.perf_counter() - t0
        if len(goals) == 0:
            plans.append({"solved": False, "direct": False, "planner": None, "time_s": t_goal})
            continue
        plan = pl.plan_rrt(chk, robot.lower, robot.upper, home, goals, args.time_limit, seed=i)
        plan["time_s"] += t_goal
        plans.append(plan)
        if plan["solved"]:
            free.append(pl.verify_trajectory(robot, plan["path"], cube)["collision_free"])
            ee_gaps.append(pl.true_ee_distance(robot, plan["path"][-1], c))
    times = np.array([p["time_s"] for p in plans])
    blocked = [p for p in plans if not p["direct"]]
    plan_s = float(times.sum())
    out = {
        **{k: rep[k] for k in ("tau_m", "state_threshold_m", "num_surface_points", "setup_s")},
        "num_plans": len(plans),
        "time_limit_s": args.time_limit,
        "task2_inits": args.rrt_inits,
        "task2_iters": args.rrt_iters,
        "task2_all_targets_s": ik_s,
        "task2_compile_plus_first_s": ik_compile_s,
        "max_goals": args.goals,
        "plans_found": int(sum(p["solved"] for p in plans)),
        "collision_free": int(sum(free)),
        "collision_free_rate": float(np.mean(free)) if free else None,
        "median_true_ee_distance_m": float(np.median(ee_gaps)) if ee_gaps else None,
        "straight_edge_free": int(sum(p["direct"] for p in plans)),
        "rrt_plans_found": int(sum(p["solved"] for p in blocked)),
        "per_plan_s_mean": float(times.mean()),
        "per_plan_s_p95": float(np.percentile(times, 95)),
        "per_plan_s_max": float(times.max()),
        "per_plan_incl_task2_s_mean": float(times.mean() + ik_s / len(plans)),
        "rrt_only_per_plan_s_mean": (
            float(np.mean([p["time_s"] for p in blocked])) if blocked else None
        ),
        "planners": {
            k: int(sum(p["planner"] == k for p in plans))
            for k in ("straight edge", "RRTstar", "RRTConnect")
        },
        "edge_1rad_s": edge_s,
        "edges_per_s_while_planning": (chk.edges_checked - edges0) / max(plan_s, 1e-9),
        "states_per_edge": (chk.states_checked - states0) / max(chk.edges_checked - edges0, 1),
    }
    print(
        f"task3_avoid: {out['plans_found']}/{len(plans)} plans "
        f"({out['collision_free']} collision-free in MuJoCo), {out['per_plan_s_mean']:.3f} s "
        f"per plan (max {out['per_plan_s_max']:.3f}), straight edge free "
        f"{out['straight_edge_free']}, RRT {out['rrt_plans_found']}/{len(blocked)} "
        f"({out['rrt_only_per_plan_s_mean'] or 0:.3f} s); Task 2 for all targets {ik_s:.2f} s; "
        f"one 1-rad edge check {edge_s * 1000:.2f} ms"
    )
    return out


if __name__ == "__main__":
    print(machine_name())
    main()
