"""The paper's three planning tasks, verified in MuJoCo.

    python -m experiments.plan --task touch-any --sdf-source gt --out runs/plan-any
    python -m experiments.plan --task touch-ee --checkpoint runs/default --out runs/plan-ee
    python -m experiments.plan --task avoid --out runs/plan-avoid          # pretrained model

Writes OUT/results.json (joint_names, obstacle, tasks, summary), prints the paper-style
table and saves PNGs of a few solutions (and, for the learned model, the end-effector
head's generalisation plot, Fig. 6C).
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import numpy as np

from vsm_jax import planning as pl
from vsm_jax.robot.description import load_robot, sample_qpos

TASKS = ("touch-any", "touch-ee", "avoid")


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--task", choices=TASKS, required=True)
    p.add_argument("--targets", help="JSON file: a list of sphere centres [x, y, z] in metres")
    p.add_argument("--checkpoint", help="self-model directory (default: the pretrained model)")
    p.add_argument(
        "--robot",
        default="widowx200",
        help="the body plans are verified on in MuJoCo (and tau tuned on): a scene name "
        "(widowx200, widowx200_extended) or an MJCF path; e.g. widowx200_extended with a model "
        "recovered from the extended link (experiments.damage --save-model)",
    )
    p.add_argument(
        "--sdf-source",
        choices=("model", "gt"),
        default="model",
        help="gt plans on the exact robot SDF (and exact end-effector FK)",
    )
    p.add_argument("--out", default="runs/plan")
    p.add_argument("--num-targets", type=int, default=100)
    p.add_argument("--inits", type=int, default=2048, help="parallel initialisations B")
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument(
        "--objective",
        choices=("metric", "paper"),
        default="metric",
        help="touch-any: (sdf(c)-r)^2, or the paper's SDF summed over sphere points",
    )
    p.add_argument("--sphere-points", type=int, default=32, help="P for the paper's objective")
    p.add_argument("--radius", type=float, default=pl.SPHERE_RADIUS)
    p.add_argument(
        "--ee-head",
        help="directory holding ee_head.npz (+ ee_head_scratch.npz, the baseline); default: the "
        "head shipped with the pretrained model, else one trained into OUT",
    )
    p.add_argument("--train-ee-head", action="store_true", help="train the heads even if shipped")
    p.add_argument("--ee-poses", type=int, default=50000, help="random poses the heads train on")
    p.add_argument("--ee-test-poses", type=int, default=2000, help="held-out poses for the error")
    p.add_argument("--ee-steps", type=int, default=1000, help="full-batch L-BFGS steps per head")
    p.add_argument("--ee-activation", choices=("sin", "tanh"), default="sin")
    p.add_argument("--ee-omega", type=float, default=0.5, help="hidden layer sin(omega * ...)")
    p.add_argument(
        "--scratch-from",
        help="with --train-ee-head: load the from-scratch head from this directory instead of "
        "training it again (it depends on the robot and the poses, not on the self-model)",
    )
    p.add_argument("--scratch-activation", choices=("sin", "tanh"), default="sin")
    p.add_argument("--scratch-omega", type=float, default=0.5)
    p.add_argument("--time-limit", type=float, default=1.0, help="avoid: RRT* seconds per plan")
    p.add_argument("--tau", type=float, help="avoid: collision threshold (default: tuned)")
    p.add_argument(
        "--goals",
        type=int,
        default=1,
        help="avoid: goal states (1: the Task 2 solution; G > 1 adds other clear candidates)",
    )
    p.add_argument("--num-pngs", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def load_sdf(args, robot):
    """(sdf_fn, features_fn or None, description)."""
    if args.sdf_source == "gt":
        return pl.make_fast_gt_sdf(robot), None, "exact ground-truth SDF"
    import vsm_jax
    from vsm_jax.core.model import kinematic_features, query_sdf

    try:
        params = (
            vsm_jax.load_checkpoint(args.checkpoint)
            if args.checkpoint
            else vsm_jax.load_pretrained()
        )
    except (ImportError, FileNotFoundError, AttributeError) as e:
        raise SystemExit(
            f"no self-model to plan with ({e}); pass --checkpoint DIR or --sdf-source gt"
        ) from e
    src = args.checkpoint or "pretrained"
    return functools.partial(query_sdf, params), functools.partial(kinematic_features, params), src


SHIPPED_HEAD = Path(__file__).resolve().parents[1] / "assets" / "pretrained" / "widowx200"


def ee_head_poses(robot, n: int, n_test: int, seed: int):
    """(train q, train ee, test q, test ee): seeded random poses, MuJoCo end effector."""
    q, ee = pl.ee_dataset(robot, n + n_test, seed=seed)
    return q[:n], ee[:n], q[n:], ee[n:]


def train_ee_heads(
    robot, features_fn, n, steps, seed, kw_k, kw_s, n_test=2000, scratch_from=None, poses=None
):
    """Both heads on the same poses with the same L-BFGS budget: (head, scratch, report).
    scratch_from: a directory whose from-scratch head was trained on these same poses;
    poses: `ee_head_poses(robot, n, n_test, seed)` when the caller has them already."""
    q, ee, _, _ = poses if poses is not None else ee_head_poses(robot, n, n_test, seed)
    if scratch_from is not None:
        scratch, info_s = pl.load_head(scratch_from, "ee_head_scratch")
        # the poses are recorded beside it, in the K head's metadata of the same run
        src_meta = pl.load_head(scratch_from)[1]
        poses = src_meta.get("ee_train_poses", {})
        want = {
            "seed": seed,
            "n": n,
            "lbfgs_steps": steps,
            "activation": kw_s["activation"],
            "omega": float(kw_s["omega"]),
        }
        got = {
            "seed": poses.get("seed"),
            "n": info_s.get("num_train"),
            "lbfgs_steps": info_s.get("lbfgs_steps"),
            "activation": info_s.get("activation"),
            "omega": info_s.get("omega"),
        }
        if got != want:
            raise ValueError(
                f"{scratch_from}/ee_head_scratch was trained with {got}, not {want}: pass the "
                "same --ee-poses, --seed, --ee-steps, --scratch-activation and --scratch-omega, "
                "or train it here"
            )
        info_s = {**info_s, "loaded_from": str(scratch_from)}
        t_s = src_meta.get("scratch_train_s")  # its training time, where it was trained
    t0 = time.perf_counter()
    head, info = pl.train_head(features_fn, q, ee, steps=steps, seed=seed, **kw_k)
    t_k = time.perf_counter() - t0
    if scratch_from is None:
        scratch, info_s = pl.train_head(pl.raw_features, q, ee, steps=steps, seed=seed, **kw_s)
        t_s = time.perf_counter() - t0 - t_k
    rep = {
        "ee_train_poses": {"sampler": "vsm_jax.robot.sample_qpos", "seed": seed, "n": n},
        "ee_test_poses": {"seed": seed, "n": n_test, "rows": f"{n}..{n + n_test - 1}"},
        "train_s": t_k,
        "scratch_train_s": t_s,
        **info,
        "scratch": info_s,
    }
    return head, scratch, rep


def ee_heads(args, robot, features_fn, out: Path) -> tuple:
    """(ee_fn, scratch ee_fn or None, head report). Exact FK on the gt source; otherwise the
    head on the frozen kinematic features: loaded from --ee-head, else the one shipped with the
    pretrained model, else trained here with its from-scratch baseline (same poses, same
    budget). Both are evaluated on held-out poses and drawn against the distance to the
    nearest training pose (Fig. 6C)."""
    if features_fn is None:
        return pl.make_exact_ee_fn(robot), None, {"ee_source": "exact forward kinematics"}
    src = Path(args.ee_head) if args.ee_head else None
    if args.scratch_from and (src is not None or not (args.checkpoint or args.train_ee_head)):
        raise ValueError("--scratch-from applies when heads are trained here (--train-ee-head)")
    if src is None and not args.checkpoint and not args.train_ee_head:
        src = SHIPPED_HEAD if (SHIPPED_HEAD / pl.ee_head.HEAD_FILES[0]).is_file() else None
    if src is not None:
        head, meta = pl.load_head(src)
        scratch = None
        if (src / "ee_head_scratch.npz").is_file():
            scratch = pl.load_head(src, "ee_head_scratch")[0]
        elif (src / "scratch").is_dir():  # the older layout
            scratch = pl.load_head(src / "scratch")[0]
        rep = {**meta, "ee_source": f"loaded from {src}"}
        tp = meta.get("ee_train_poses", {})
        n, seed = int(tp.get("n", args.ee_poses)), int(tp.get("seed", args.seed + 7))
        poses = ee_head_poses(robot, n, args.ee_test_poses, seed)
    else:
        n, seed = args.ee_poses, args.seed + 7
        poses = ee_head_poses(robot, n, args.ee_test_poses, seed)
        head, scratch, rep = train_ee_heads(
            robot,
            features_fn,
            n,
            args.ee_steps,
            seed,
            dict(activation=args.ee_activation, omega=args.ee_omega),
            dict(activation=args.scratch_activation, omega=args.scratch_omega),
            args.ee_test_poses,
            Path(args.scratch_from) if args.scratch_from else None,
            poses,
        )
        rep = {"ee_source": "head on frozen kinematic features, trained here", **rep}
        pl.save_head(out / "ee_head", head, {"features": "kinematic", **rep})
        pl.save_head(
            out / "ee_head", scratch, {"features": "raw", **rep["scratch"]}, "ee_head_scratch"
        )
    q, _, qt, et = poses
    err = pl.head_errors(head, features_fn, qt, et)
    rep.update(
        test_error_cm=float(err.mean() * 100),
        test_error_median_cm=float(np.median(err) * 100),
        test_error_p95_cm=float(np.percentile(err, 95) * 100),
        num_test=len(qt),
    )
    errors = {"self-model features K(a)": err}
    msg = f"end-effector head ({rep['ee_source']}): test error {rep['test_error_cm']:.2f} cm"
    if scratch is not None:
        err_s = pl.head_errors(scratch, pl.raw_features, qt, et)
        errors["from scratch (raw angles)"] = err_s
        rep.update(
            scratch_test_error_cm=float(err_s.mean() * 100),
            scratch_test_error_median_cm=float(np.median(err_s) * 100),
            scratch_test_error_p95_cm=float(np.percentile(err_s, 95) * 100),
        )
        msg += f" (from scratch {rep['scratch_test_error_cm']:.2f} cm)"
    pl.plot_generalisation(out / "ee_head_generalisation.png", q, qt, errors)
    print(msg + f" on {len(qt)} held-out poses")
    scratch_fn = pl.head_ee_fn(scratch, pl.raw_features) if scratch is not None else None
    return pl.head_ee_fn(head, features_fn), scratch_fn, rep


def load_targets(args, robot, cube):
    if args.targets:
        raw = json.loads(Path(args.targets).read_text())
        return np.stack(
            [pl.check_target(robot, c, args.radius, f"target {i}") for i, c in enumerate(raw)]
        )
    centres, _ = pl.sample_targets(robot, args.num_targets, args.seed, args.radius, cube)
    return centres


def run_solver(solve, centres, radius, seed):
    """Compiles once, then times each target's jitted call; returns (solutions, compile_s)."""
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    jax.block_until_ready(solve(key, (centres[0], radius)))
    compile_s = time.perf_counter() - t0
    sols = []
    for i, c in enumerate(centres):
        t0 = time.perf_counter()
        s = jax.block_until_ready(solve(jax.random.fold_in(key, i), (c, radius)))
        sols.append((s, time.perf_counter() - t0))
    return sols, compile_s


def summarise(values, tol=0.005) -> dict:
    v = np.asarray(values, np.float64)
    return {
        "median_m": float(np.median(v)),
        "mean_m": float(np.mean(v)),
        "median_abs_m": float(np.median(np.abs(v))),
        "touch_rate": float(np.mean(v <= tol)),  # gap at most 5 mm (penetration counts)
        "contact_rate": float(np.mean(np.abs(v) <= tol)),
    }  # within 5 mm of the surface


def render(robot, q, centre, radius, path, cube=None, title=""):
    """A matplotlib 3D view of the posed robot's primitives, the sphere and the cube."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from vsm_jax.robot.description import posed_geom_meshes

    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(projection="3d")
    for m in posed_geom_meshes(robot, q):
        ax.add_collection3d(
            Poly3DCollection(m.triangles, facecolor=(0.3, 0.3, 0.35, 0.6), linewidth=0)
        )
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    ax.plot_surface(
        centre[0] + radius * np.cos(u) * np.sin(v),
        centre[1] + radius * np.sin(u) * np.sin(v),
        centre[2] + radius * np.cos(v),
        color="tab:red",
    )
    if cube is not None:
        import trimesh

        box = trimesh.creation.box(extents=[2 * cube.half_size] * 3)
        box.apply_translation(cube.center)
        ax.add_collection3d(
            Poly3DCollection(box.triangles, facecolor=(0.2, 0.5, 0.9, 0.25), linewidth=0)
        )
    ax.set(
        xlim=(-0.45, 0.45), ylim=(-0.45, 0.45), zlim=(0, 0.7), xlabel="x", ylabel="y", zlabel="z"
    )
    ax.set_box_aspect((0.9, 0.9, 0.7))
    ax.set_title(title, fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    args = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    robot = load_robot(args.robot)
    sdf_fn, features_fn, source = load_sdf(args, robot)
    cube = pl.Cube() if args.task == "avoid" else None
    centres = load_targets(args, robot, cube)
    r = float(args.radius)
    home = pl.home_qpos(robot)
    rng = np.random.default_rng(args.seed + 99)
    rand_q = sample_qpos(robot, len(centres), rng)
    result = {
        "task": args.task,
        "sdf_source": source,
        "joint_names": list(robot.joint_names),
        "radius_m": r,
        "obstacle": cube.to_json() if cube else None,
        "settings": {k: v for k, v in vars(args).items()},
    }

    if args.task == "touch-any":
        objective = (
            pl.metric_objective(sdf_fn)
            if args.objective == "metric"
            else pl.paper_objective(sdf_fn, args.sphere_points)
        )
        solve = jax.jit(
            pl.make_touch_solver(
                objective,
                robot.lower,
                robot.upper,
                args.inits,
                args.iters,
                args.lr,
                gap_fn=pl.body_gap(sdf_fn),
                init_qpos=home,
            )
        )
        sols, compile_s = run_solver(solve, centres, r, args.seed)
        tasks = [
            {
                "target": c.tolist(),
                "qpos": np.asarray(s.qpos).tolist(),
                "predicted_distance": float(s.predicted_distance),
                "true_distance": pl.true_sphere_distance(robot, s.qpos, c, r),
                "time_s": t,
            }
            for c, (s, t) in zip(centres, sols)
        ]
        true_fn = functools.partial(pl.true_sphere_distance, robot)
    else:
        ee_fn, scratch_fn, head_rep = ee_heads(args, robot, features_fn, out)
        result["ee_head"] = head_rep
        objective = pl.ee_objective(sdf_fn, ee_fn)
        make = functools.partial(
            pl.make_touch_solver,
            lower=robot.lower,
            upper=robot.upper,
            num_inits=args.inits,
            iters=args.iters,
            lr=args.lr,
            init_qpos=home,
        )
        solve = jax.jit(make(objective, gap_fn=pl.ee_gap(ee_fn)))
        sols, compile_s = run_solver(solve, centres, r, args.seed)
        true_fn = functools.partial(pl.true_ee_distance, robot)
        if args.task == "touch-ee":
            tasks = [
                {
                    "target": c.tolist(),
                    "qpos": np.asarray(s.qpos).tolist(),
                    "predicted_distance": float(s.predicted_distance),
                    "true_distance": true_fn(s.qpos, c, r),
                    "true_body_distance": pl.true_sphere_distance(robot, s.qpos, c, r),
                    "time_s": t,
                }
                for c, (s, t) in zip(centres, sols)
            ]
            if scratch_fn is not None:  # the paper's baseline: plan with the from-scratch head
                sols_s, _ = run_solver(
                    jax.jit(make(pl.ee_objective(sdf_fn, scratch_fn))), centres, r, args.seed
                )
                result["baseline_scratch_head"] = summarise(
                    [true_fn(s.qpos, c, r) for c, (s, _) in zip(centres, sols_s)]
                )
        else:
            tasks, avoid_rep = plan_avoid(
                args, robot, sdf_fn, ee_fn, cube, centres, sols, home, true_fn
            )
            result["collision_checker"] = avoid_rep
    result["tasks"] = tasks
    result["compile_s"] = compile_s
    final = [t["true_distance"] for t in tasks]
    summary = {
        "num_tasks": len(tasks),
        "true_distance": summarise(final),
        "time_s_mean": float(np.mean([t["time_s"] for t in tasks])),
        "baseline_home": summarise([true_fn(home, c, r) for c in centres]),
        "baseline_random": summarise([true_fn(q, c, r) for q, c in zip(rand_q, centres)]),
    }
    if args.task == "avoid":
        found = [t for t in tasks if t["plan_found"]]
        summary["plans_found"] = len(found)
        summary["collision_free"] = int(sum(t["collision_free"] for t in found))
        summary["collision_free_rate"] = summary["collision_free"] / max(len(found), 1)
        summary["direct_edges"] = int(sum(t["direct"] for t in tasks))
        summary["straight_to_task2_blocked"] = int(
            sum(t["straight_to_task2_blocked"] for t in tasks)
        )
        summary["plan_time_s_mean"] = float(np.mean([t["plan_time_s"] for t in tasks]))
        summary["plan_time_s_max"] = float(np.max([t["plan_time_s"] for t in tasks]))
        blocked = [t for t in tasks if not t["direct"]]
        summary["rrt_plans_found"] = int(sum(t["plan_found"] for t in blocked))
        summary["rrt_plan_time_s_mean"] = (
            float(np.mean([t["plan_time_s"] for t in blocked])) if blocked else None
        )
        summary["planners"] = {
            k: int(sum(t["planner"] == k for t in tasks))
            for k in ("straight edge", "RRTstar", "RRTConnect")
        }
    result["summary"] = summary
    (out / "results.json").write_text(json.dumps(result, indent=1))
    print_table(result)
    for i, t in enumerate(tasks[: args.num_pngs]):
        q = t["trajectory"][-1] if "trajectory" in t else t["qpos"]
        render(
            robot,
            np.asarray(q),
            np.asarray(t["target"]),
            r,
            out / f"solution_{i}.png",
            cube,
            f"{args.task} #{i}: true distance {1000 * t['true_distance']:.1f} mm",
        )
    print(f"wrote {out / 'results.json'}")
    return result


def plan_avoid(args, robot, sdf_fn, ee_fn, cube, centres, sols, home, true_fn):
    """Task 3: goal = the Task 2 solution (the best candidate the self-model deems clear of the
    cube; with --goals G > 1, also up to G - 1 other clear touching candidates); RRT* from
    home to it with the self-model checker; every path played back in MuJoCo."""
    checker, rep = pl.build_checker(robot, sdf_fn, cube, args.tau, seed=args.seed + 1000)
    rep["max_goals"] = args.goals
    gap = jax.jit(pl.ee_gap(ee_fn))
    print(
        f"collision threshold tau = {checker.tau * 1000:.1f} mm along edges "
        f"({'given' if args.tau is not None else 'tuned on held-out poses'}), "
        f"states need {checker.state_threshold * 1000:.1f} mm"
    )
    if not checker.state_valid(home):
        raise SystemExit("the home pose collides with the obstacle according to the self-model")
    tasks = []
    for i, (c, (s, t_ik)) in enumerate(zip(centres, sols)):
        t0 = time.perf_counter()
        clear = checker.clearance(np.asarray(s.candidates))
        goals = pl.select_goals(
            s.candidates,
            s.objectives,
            clear,
            checker.state_threshold,
            max_goals=args.goals,
            order="objective",
        )
        t_goal = time.perf_counter() - t0
        if len(goals) == 0:
            plan = {
                "path": None,
                "solved": False,
                "direct": False,
                "time_s": 0.0,
                "edges_checked": 0,
                "planner": None,
                "goal_index": None,
            }
            goal = np.asarray(s.qpos)
        else:
            plan = pl.plan_rrt(
                checker, robot.lower, robot.upper, home, goals, args.time_limit, seed=args.seed + i
            )
            goal = goals[plan["goal_index"] or 0]
        primary_blocked = bool(len(goals)) and not (plan["direct"] and plan["goal_index"] == 0)
        found = plan["solved"]
        traj = plan["path"] if plan["path"] is not None else np.stack([home])
        ver = (
            pl.verify_trajectory(robot, traj, cube)
            if found
            else {"collision_free": False, "min_clearance": None}
        )
        tasks.append(
            {
                "target": c.tolist(),
                "trajectory": np.asarray(traj).tolist(),
                "predicted_distance": float(gap(goal, (c, args.radius))),
                "true_distance": true_fn(traj[-1], c, args.radius),
                "time_s": t_ik + t_goal + plan["time_s"],
                "plan_time_s": plan["time_s"],
                "plan_found": bool(found),
                "direct": bool(plan["direct"]),
                "straight_to_task2_blocked": primary_blocked,
                "planner": plan["planner"],
                "num_goals": int(len(goals)),
                "collision_free": bool(ver["collision_free"]),
                "min_true_clearance": ver["min_clearance"],
                "edges_checked": plan["edges_checked"],
            }
        )
    return tasks, rep


def print_table(result: dict) -> None:
    s = result["summary"]
    rows = [
        ("ours (" + result["sdf_source"] + ")", s["true_distance"]),
        ("home pose", s["baseline_home"]),
        ("random joint angles", s["baseline_random"]),
    ]
    if "baseline_scratch_head" in result:
        rows.append(("from-scratch EE head", result["baseline_scratch_head"]))
    print(f"\n{result['task']}: {s['num_tasks']} targets, radius {result['radius_m'] * 100:.0f} cm")
    print(f"{'method':<34}{'median (mm)':>12}{'mean (mm)':>11}{'<=5 mm':>8}")
    for name, v in rows:
        print(
            f"{name:<34}{1000 * v['median_m']:>12.2f}{1000 * v['mean_m']:>11.2f}{100 * v['touch_rate']:>7.0f}%"
        )
    print(f"time per task {s['time_s_mean']:.3f} s (compile {result['compile_s']:.1f} s apart)")
    if "plans_found" in s:
        print(
            f"plans found {s['plans_found']}/{s['num_tasks']}, collision-free when executed "
            f"{s['collision_free']} ({100 * s['collision_free_rate']:.1f}%), "
            f"straight edge free {s['direct_edges']}"
        )
        print(
            f"plan time {s['plan_time_s_mean']:.3f} s mean, {s['plan_time_s_max']:.3f} s max; "
            f"blocked straight edges: {s['rrt_plans_found']}/{s['num_tasks'] - s['direct_edges']} "
            f"planned ({s['rrt_plan_time_s_mean'] or 0:.3f} s mean); planners {s['planners']}"
        )


if __name__ == "__main__":
    main()
