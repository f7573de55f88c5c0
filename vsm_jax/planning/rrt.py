"""Task 3: RRT* (OMPL) in joint space with the self-model as its collision checker.

A pose collides with the obstacle when the SDF, minimised over points on the obstacle's
surface, falls below tau. The pure core is `make_clearance_fn`; `SdfCollisionChecker` jits it
over a fixed chunk of states so that one OMPL edge is checked in one (or a few) batched
calls, and `plan_rrt` runs OMPL's RRT* with it and simplifies the path.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.planning.targets import Cube, mujoco_box_distance
from vsm_jax.robot import Robot, sample_qpos


def make_clearance_fn(sdf_fn, obstacle_points):
    """clearance(q f32[J]) -> f32[]: min over the obstacle's surface points of the SDF (metres).
    vmap over points with q unbatched runs the pose-dependent part once."""
    pts = jnp.asarray(obstacle_points, jnp.float32)

    def clearance(q):
        return jnp.min(jax.vmap(sdf_fn, in_axes=(0, None))(pts, q))

    return clearance


def interpolate_edge(q1, q2, resolution: float) -> np.ndarray:
    """States on the straight joint-space segment, no joint moving more than `resolution`
    radians between neighbours, both ends included."""
    q1, q2 = np.asarray(q1, np.float32), np.asarray(q2, np.float32)
    k = max(1, int(np.ceil(np.max(np.abs(q2 - q1)) / resolution)))
    t = np.linspace(0.0, 1.0, k + 1, dtype=np.float32)[:, None]
    return q1 + t * (q2 - q1)


class SdfCollisionChecker:
    """Collision checks against one obstacle through an SDF: state and whole-edge queries,
    each edge in ceil(states / chunk) jitted calls over (chunk, J) states."""

    def __init__(
        self, sdf_fn, obstacle_points, tau: float, resolution: float = 0.01, chunk: int = 32
    ):
        self.tau = float(tau)
        self.resolution = float(resolution)
        self.chunk = int(chunk)
        self._clear = jax.jit(jax.vmap(make_clearance_fn(sdf_fn, obstacle_points)))
        self.edges_checked = 0

    def clearance(self, q) -> np.ndarray:
        """Predicted clearance of many states (N, J) -> (N,) metres, padded into chunks."""
        q = np.asarray(q, np.float32).reshape(-1, np.shape(q)[-1])
        out = []
        for i in range(0, len(q), self.chunk):
            block = q[i : i + self.chunk]
            pad = np.concatenate([block, np.repeat(block[-1:], self.chunk - len(block), 0)])
            out.append(np.asarray(self._clear(pad))[: len(block)])
        return np.concatenate(out)

    def state_valid(self, q) -> bool:
        return bool(self.clearance(np.asarray(q)[None])[0] >= self.tau)

    def motion_valid(self, q1, q2) -> bool:
        self.edges_checked += 1
        states = interpolate_edge(q1, q2, self.resolution)
        for i in range(0, len(states), self.chunk):  # stop at the first chunk that collides
            if np.any(self.clearance(states[i : i + self.chunk]) < self.tau):
                return False
        return True

    def compile(self, num_joints: int) -> None:
        jax.block_until_ready(self._clear(jnp.zeros((self.chunk, num_joints))))


def tune_tau(
    robot: Robot,
    cube: Cube,
    clearance_batch,
    n: int = 2000,
    seed: int = 1000,
    near: float = 0.15,
    margin: float = 0.002,
) -> tuple[float, dict]:
    """Picks tau on held-out poses against MuJoCo's exact distance to the cube: the smallest
    threshold that flags every truly colliding pose (plus `margin`). Poses are drawn at random
    and kept when they come within `near` of the cube, where the decision matters.
    `clearance_batch(q (N, J)) -> (N,)` is the self-model's predicted clearance."""
    rng = np.random.default_rng(seed)
    qs, true = [], []
    while len(qs) < n:
        q = sample_qpos(robot, 1, rng)[0]
        d = mujoco_box_distance(robot, q, cube)
        if d < near:
            qs.append(q)
            true.append(d)
    qs, true = np.stack(qs), np.asarray(true)
    pred = np.asarray(clearance_batch(qs))
    hit = true <= 0.0
    tau = float(pred[hit].max() + margin) if hit.any() else margin
    flagged = pred < tau
    stats = {
        "tau_m": tau,
        "num_poses": int(n),
        "num_colliding": int(hit.sum()),
        "false_negative_rate": float(np.mean(~flagged[hit])) if hit.any() else 0.0,
        "false_positive_rate": float(np.mean(flagged[~hit])) if (~hit).any() else 0.0,
        "pred_minus_true_median_m": float(np.median(pred - true)),
    }
    return tau, stats


_SEEDED = []


def _seed_ompl(ou, seed: int) -> None:
    """OMPL takes one global seed, before its first random number; later calls are no-ops."""
    if not _SEEDED and hasattr(ou, "RNG") and hasattr(ou.RNG, "setSeed"):
        ou.RNG.setSeed(int(seed) + 1)
        _SEEDED.append(seed)


def motion_margin(resolution: float, lever: float = 1.2) -> float:
    """Extra clearance covering motion between checked states: no joint moves more than
    `resolution` rad, so no point of the arm moves more than about lever * resolution metres
    (lever: the summed lever arms of the joints), and half of that is the worst miss."""
    return 0.5 * lever * resolution


def plan_rrt(
    checker: SdfCollisionChecker,
    lower,
    upper,
    start,
    goal,
    time_limit: float = 1.0,
    max_edge: float = 1.5,
    cost_factor: float = float("inf"),
    simplify: bool = True,
    seed: int = 0,
) -> dict:
    """RRT* from start to goal (radians). The straight edge is tried first (one batched check);
    otherwise RRT* runs until time_limit or until its path is no longer than cost_factor x the
    straight line (default inf: its first solution), and the path is shortcut-simplified.
    Returns path (K, J), solved (an exact solution was found), direct (the straight edge was
    free), time_s and the number of edges checked."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_ERROR)
    _seed_ompl(ou, seed)
    t0 = time.perf_counter()
    edges0 = checker.edges_checked
    if checker.motion_valid(start, goal):
        return {
            "path": np.stack([start, goal]).astype(np.float32),
            "solved": True,
            "direct": True,
            "time_s": time.perf_counter() - t0,
            "edges_checked": 1,
        }
    J = len(lower)
    space = ob.RealVectorStateSpace(J)
    bounds = ob.RealVectorBounds(J)
    for j in range(J):
        bounds.setLow(j, float(lower[j]))
        bounds.setHigh(j, float(upper[j]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)

    def to_np(s):
        return np.array([s[j] for j in range(J)], np.float32)

    class Validity(ob.StateValidityChecker):
        def isValid(self, s):
            return checker.state_valid(to_np(s))

    class Motion(ob.MotionValidator):
        # One batched call per edge instead of OMPL's state-by-state discretisation.
        def checkMotion(self, s1, s2, *unused):
            return checker.motion_valid(to_np(s1), to_np(s2))

    validity, motion = Validity(si), Motion(si)
    si.setStateValidityChecker(validity)
    si.setMotionValidator(motion)
    si.setup()
    s, g = space.allocState(), space.allocState()
    for j in range(J):
        s[j], g[j] = float(start[j]), float(goal[j])
    pdef = ob.ProblemDefinition(si)
    pdef.setStartAndGoalStates(s, g, 1e-4)
    objective = ob.PathLengthOptimizationObjective(si)
    straight = float(np.linalg.norm(np.asarray(goal) - np.asarray(start)))
    objective.setCostThreshold(ob.Cost(min(cost_factor * straight, 1e30)))
    pdef.setOptimizationObjective(objective)
    planner = og.RRTstar(si)
    planner.setRange(max_edge)
    planner.setProblemDefinition(pdef)
    planner.setup()
    planner.solve(ob.timedPlannerTerminationCondition(time_limit))
    solved = bool(pdef.hasExactSolution())
    path = None
    if pdef.hasSolution():
        p = pdef.getSolutionPath()
        if solved and simplify:
            og.PathSimplifier(si).simplify(p, 0.25 * time_limit)
        path = np.stack([to_np(st) for st in p.getStates()])
    out = {
        "path": path,
        "solved": solved,
        "direct": False,
        "time_s": time.perf_counter() - t0,
        "edges_checked": checker.edges_checked - edges0,
    }
    del planner, pdef, si, validity, motion  # free OMPL objects before the next plan
    return out
