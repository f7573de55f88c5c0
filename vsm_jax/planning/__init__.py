"""Planning with the self-model: the paper's three tasks.

    solve = jax.jit(make_touch_solver(metric_objective(sdf_fn), robot.lower, robot.upper))
    sol = solve(jax.random.PRNGKey(0), (centre, radius))        # Task 1 (any body part)
    ee_objective(sdf_fn, ee_fn)                                  # Task 2 (end effector)
    plan_rrt(SdfCollisionChecker(sdf_fn, cube_surface_points(cube), tau), ...)   # Task 3

`sdf_fn(x, q)` is any SDF in metres: `functools.partial(query_sdf, params)` or the exact
`make_fast_gt_sdf(robot)`. Answers are verified in MuJoCo by the functions of `targets`.
"""

from vsm_jax.planning.ee_head import (
    apply_head as apply_head,
    ee_dataset as ee_dataset,
    head_ee_fn as head_ee_fn,
    head_errors as head_errors,
    load_head as load_head,
    plot_generalisation as plot_generalisation,
    raw_features as raw_features,
    save_head as save_head,
    train_head as train_head,
)
from vsm_jax.planning.ik import (
    Solution as Solution,
    body_gap as body_gap,
    ee_gap as ee_gap,
    ee_objective as ee_objective,
    make_touch_solver as make_touch_solver,
    metric_objective as metric_objective,
    paper_objective as paper_objective,
    project as project,
)
from vsm_jax.planning.oracle import (
    make_chain_fk as make_chain_fk,
    make_exact_ee_fn as make_exact_ee_fn,
    make_fast_gt_sdf as make_fast_gt_sdf,
)
from vsm_jax.planning.rrt import (
    SdfCollisionChecker as SdfCollisionChecker,
    make_clearance_fn as make_clearance_fn,
    motion_margin as motion_margin,
    plan_rrt as plan_rrt,
    tune_tau as tune_tau,
)
from vsm_jax.planning.targets import (
    SPHERE_RADIUS as SPHERE_RADIUS,
    Cube as Cube,
    check_target as check_target,
    cube_surface_points as cube_surface_points,
    home_qpos as home_qpos,
    mujoco_box_distance as mujoco_box_distance,
    sample_targets as sample_targets,
    true_ee_distance as true_ee_distance,
    true_sphere_distance as true_sphere_distance,
    verify_trajectory as verify_trajectory,
)
