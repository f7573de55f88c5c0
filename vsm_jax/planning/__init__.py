"""Planning with the self-model: the paper's three tasks.

    model = load_self_model("runs/cpu")                          # the robot from its config
    result = run_task("touch-ee", model, PRESETS["cpu"], out="runs/plan-ee")

    gap = sphere_gap(sdf_fn)                                     # body-sphere distance
    solve = jax.jit(make_touch_solver(contact_objective(gap), robot.lower, robot.upper))
    sol = solve(jax.random.PRNGKey(0), (centre, radius))        # Task 1 (any body part)
    ee_contact_objective(gap, ee_fn, approach_fn)                # Task 2 (end effector)
    make_trajopt(...), plan_rrt(SdfCollisionChecker(...), ...)   # Task 3
    contact_measure(robot, q, centre, radius, "ee")              # MuJoCo's verdict

`sdf_fn(x, q)` is any SDF in metres: `functools.partial(query_sdf, params)` or the exact
`make_fast_gt_sdf(robot)`. Answers are verified in MuJoCo by the functions of `targets`.
"""

from vsm_jax.planning.contact import contact_objective as contact_objective
from vsm_jax.planning.contact import ee_contact_objective as ee_contact_objective
from vsm_jax.planning.contact import sphere_gap as sphere_gap
from vsm_jax.planning.ee_head import apply_head as apply_head
from vsm_jax.planning.ee_head import ee_dataset as ee_dataset
from vsm_jax.planning.ee_head import head_ee_fn as head_ee_fn
from vsm_jax.planning.ee_head import head_errors as head_errors
from vsm_jax.planning.ee_head import load_head as load_head
from vsm_jax.planning.ee_head import plot_generalisation as plot_generalisation
from vsm_jax.planning.ee_head import raw_features as raw_features
from vsm_jax.planning.ee_head import save_head as save_head
from vsm_jax.planning.ee_head import train_head as train_head
from vsm_jax.planning.ik import Solution as Solution
from vsm_jax.planning.ik import body_gap as body_gap
from vsm_jax.planning.ik import ee_gap as ee_gap
from vsm_jax.planning.ik import ee_objective as ee_objective
from vsm_jax.planning.ik import make_touch_solver as make_touch_solver
from vsm_jax.planning.ik import metric_objective as metric_objective
from vsm_jax.planning.ik import paper_objective as paper_objective
from vsm_jax.planning.ik import project as project
from vsm_jax.planning.oracle import make_chain_fk as make_chain_fk
from vsm_jax.planning.oracle import make_exact_ee_fn as make_exact_ee_fn
from vsm_jax.planning.oracle import make_fast_gt_sdf as make_fast_gt_sdf
from vsm_jax.planning.rrt import SdfCollisionChecker as SdfCollisionChecker
from vsm_jax.planning.rrt import build_checker as build_checker
from vsm_jax.planning.rrt import covering_radius as covering_radius
from vsm_jax.planning.rrt import interpolate_edge as interpolate_edge
from vsm_jax.planning.rrt import lever_arms as lever_arms
from vsm_jax.planning.rrt import make_clearance_fn as make_clearance_fn
from vsm_jax.planning.rrt import make_edge_check as make_edge_check
from vsm_jax.planning.rrt import plan_rrt as plan_rrt
from vsm_jax.planning.rrt import select_goals as select_goals
from vsm_jax.planning.rrt import tune_tau as tune_tau
from vsm_jax.planning.targets import SPHERE_RADIUS as SPHERE_RADIUS
from vsm_jax.planning.targets import Cube as Cube
from vsm_jax.planning.targets import check_target as check_target
from vsm_jax.planning.targets import contact_measure as contact_measure
from vsm_jax.planning.targets import contact_summary as contact_summary
from vsm_jax.planning.targets import cube_surface_points as cube_surface_points
from vsm_jax.planning.targets import home_qpos as home_qpos
from vsm_jax.planning.targets import mujoco_box_distance as mujoco_box_distance
from vsm_jax.planning.targets import sample_targets as sample_targets
from vsm_jax.planning.targets import true_ee_distance as true_ee_distance
from vsm_jax.planning.targets import true_sphere_distance as true_sphere_distance
from vsm_jax.planning.targets import verify_trajectory as verify_trajectory
from vsm_jax.planning.targets import workspace_cube as workspace_cube
from vsm_jax.planning.tasks import PRESETS as PRESETS
from vsm_jax.planning.tasks import PlanConfig as PlanConfig
from vsm_jax.planning.tasks import load_self_model as load_self_model
from vsm_jax.planning.tasks import run_task as run_task
from vsm_jax.planning.trajopt import TrajOptConfig as TrajOptConfig
from vsm_jax.planning.trajopt import make_trajopt as make_trajopt
