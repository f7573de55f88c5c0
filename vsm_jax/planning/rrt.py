"""Task 3: RRT* (OMPL) in joint space with the self-model as its collision checker.

A pose's clearance is the SDF minimised over points on the obstacle's surface; a state is
valid when its clearance is at least tau + margin, and an edge is valid when the clearance is
certified to stay at least tau along the whole straight joint-space segment. The certificate
is conservative advancement: a point of the body moves at most r_j metres per radian of
joint j (`lever_arms`, r_j = the largest distance of the body downstream of joint j from its
axis), so along q(t) = q1 + t (q2 - q1) the clearance changes by at most
speed = sum_j r_j |q2_j - q1_j| metres per unit t (an SDF of a moving rigid body changes by
at most the largest point displacement). A state at t with clearance c therefore certifies
[t - (c - tau)/speed, t + (c - tau)/speed]. One jitted `lax.while_loop` call per edge advances
from both ends by these steps, probes the middle of what is left (early rejection), and stops
at the first state below tau + margin (invalid) or when the two fronts meet (valid); far from
the obstacle a 1-rad edge takes a handful of states instead of a hundred.

`plan_rrt` tries the straight edge to each goal first, then runs OMPL's RRT* (several goal
states, goal bias) until its first solution and shortcut-simplifies the path.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vsm_jax.planning.targets import Cube, cube_surface_points, mujoco_box_distance
from vsm_jax.robot.description import Robot, _is_descendant, forward, sample_qpos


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


_LEVER_CACHE: dict = {}


def lever_arms(robot: Robot, n: int = 2048, seed: int = 0, factor: float = 1.05) -> np.ndarray:
    """r_j (metres per radian), f32[J]: a bound on how fast any point of the body moves when
    joint j turns, the largest distance from joint j's axis of a geom downstream of it (its
    centre's distance plus its bounding radius), maximised over n random poses, x factor. For
    the WidowX 200: about 0.55, 0.55, 0.36, 0.17 m/rad (waist, shoulder, elbow, wrist)."""
    key = (id(robot), n, seed, factor)
    if key in _LEVER_CACHE:
        return _LEVER_CACHE[key]
    m = robot.model
    d = mujoco.MjData(m)
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name) for name in robot.joint_names]
    down = [
        np.array(
            [g for g in robot.geom_ids if _is_descendant(m, m.geom_bodyid[g], m.jnt_bodyid[j])]
        )
        for j in jids
    ]
    poses = np.concatenate(
        [np.zeros((1, robot.num_joints), np.float32), sample_qpos(robot, n, seed)]
    )
    r = np.zeros(robot.num_joints)
    for q in poses:
        forward(robot, q, d)
        for k, j in enumerate(jids):
            v = d.geom_xpos[down[k]] - d.xanchor[j]
            u = d.xaxis[j]
            off = np.linalg.norm(v - (v @ u)[:, None] * u, axis=-1) + m.geom_rbound[down[k]]
            r[k] = max(r[k], off.max())
    _LEVER_CACHE[key] = (factor * r).astype(np.float32)
    return _LEVER_CACHE[key]


def covering_radius(points, coarse_points) -> float:
    """The largest distance from a point of `points` to its nearest point of `coarse_points`
    (metres): with a 1-Lipschitz SDF, min over points >= min over coarse - this."""
    p, c = np.asarray(points, np.float64), np.asarray(coarse_points, np.float64)
    return float(np.max(np.min(np.linalg.norm(p[:, None] - c[None], axis=-1), axis=1)))


def make_two_level_clearance(sdf_fn, points, coarse_points, level: float):
    """clearance(qs (N, J)) -> (N,): the clearance over `points` for a batch of states, through
    a cheap lower bound first: min over coarse_points - covering radius (the SDF is
    1-Lipschitz in x). Where the bound clears `level` for every state it is returned (it is
    all a caller comparing against `level` needs, and a valid conservative step size);
    otherwise the full point set is evaluated (one lax.cond, so only then)."""
    fine = jax.vmap(make_clearance_fn(sdf_fn, points))
    coarse = jax.vmap(make_clearance_fn(sdf_fn, coarse_points))
    h = covering_radius(points, coarse_points)

    def clearance(qs):
        lb = coarse(qs) - h
        return jax.lax.cond(jnp.all(lb >= level), lambda: lb, lambda: fine(qs))

    return clearance


def make_edge_check(batch_clearance, lever, tau: float, margin: float, max_steps: int = 256):
    """Pure edge_check(q1, q2) -> (valid bool[], states evaluated i32[]) by conservative
    advancement (module docstring). `batch_clearance(qs (N, J)) -> (N,)` (a lower bound of the
    clearance will do). Valid: every checked state clears tau + margin and the certified
    intervals cover the edge, so the clearance is >= tau all along it. Edges that need more
    than max_steps iterations (3 states each) are declared invalid."""
    lever = jnp.asarray(lever, jnp.float32)

    def edge_check(q1, q2):
        q1 = jnp.asarray(q1, jnp.float32)
        dq = jnp.asarray(q2, jnp.float32) - q1
        speed = jnp.sum(lever * jnp.abs(dq)) + 1e-9  # metres of body motion per unit t

        def cond(s):
            return s[2] == 0

        def body(s):
            lo, hi, _, n = s
            ts = jnp.stack([lo, hi, 0.5 * (lo + hi)])
            c = batch_clearance(q1 + ts[:, None] * dq)
            lo2 = lo + (c[0] - tau) / speed
            hi2 = hi - (c[1] - tau) / speed
            status = jnp.where(
                jnp.any(c < tau + margin),
                -1,
                jnp.where(lo2 >= hi2, 1, jnp.where(n + 1 >= max_steps, -2, 0)),
            )
            return lo2, hi2, status, n + 1

        init = (jnp.float32(0.0), jnp.float32(1.0), jnp.int32(0), jnp.int32(0))
        _, _, status, n = jax.lax.while_loop(cond, body, init)
        return status == 1, 3 * n

    return edge_check


def _bucket(n: int) -> int:
    return max(8, 1 << (int(n) - 1).bit_length())


class SdfCollisionChecker:
    """Collision checks against one obstacle through an SDF. `tau` (metres) is the clearance
    certified along edges; states must clear tau + margin. `lever` (f32[J], metres per
    radian, `lever_arms(robot)`) bounds how fast the body moves; one jitted call per edge.
    With `coarse_points` (a sparse subset of the obstacle's points) states far from the
    obstacle are cleared by the two-level bound of `make_two_level_clearance`."""

    def __init__(
        self,
        sdf_fn,
        obstacle_points,
        tau: float,
        lever,
        margin: float = 0.003,
        max_steps: int = 256,
        coarse_points=None,
    ):
        self.obstacle_points = np.asarray(obstacle_points, np.float32)
        self.coarse_points = (
            None if coarse_points is None else np.asarray(coarse_points, np.float32)
        )
        self.lever = np.asarray(lever, np.float32)
        self.margin = float(margin)
        self.max_steps = int(max_steps)
        self._sdf_fn = sdf_fn
        self._clearance_fn = make_clearance_fn(sdf_fn, self.obstacle_points)
        self._clear = jax.jit(jax.vmap(self._clearance_fn))
        self.tau = float(tau)
        self.edges_checked = 0
        self.states_checked = 0

    @property
    def tau(self) -> float:
        return self._tau

    @tau.setter
    def tau(self, value: float) -> None:  # the jitted checks close over tau: rebuild them
        self._tau = float(value)
        if self.coarse_points is None:
            batch = jax.vmap(self._clearance_fn)
        else:
            batch = make_two_level_clearance(
                self._sdf_fn, self.obstacle_points, self.coarse_points, self.state_threshold
            )
        self._one = jax.jit(lambda q: batch(q[None])[0])
        self._edge = jax.jit(
            make_edge_check(batch, self.lever, self._tau, self.margin, self.max_steps)
        )
        # Many edges in one call (a whole path, or the straight edges to several goals): the
        # full point set, since under vmap the two-level bound's cond would evaluate both.
        self._edges = jax.jit(
            jax.vmap(
                make_edge_check(
                    jax.vmap(self._clearance_fn), self.lever, self._tau, self.margin, self.max_steps
                )
            )
        )

    @property
    def state_threshold(self) -> float:
        """The clearance a state needs to be valid: tau + margin (metres)."""
        return self._tau + self.margin

    def clearance(self, q) -> np.ndarray:
        """Predicted clearance of many states (N, J) -> (N,) metres (padded to a power of 2,
        so few sizes compile)."""
        q = np.asarray(q, np.float32).reshape(-1, np.shape(q)[-1])
        out = []
        for i in range(0, len(q), 1024):
            block = q[i : i + 1024]
            pad = np.concatenate(
                [block, np.repeat(block[-1:], _bucket(len(block)) - len(block), 0)]
            )
            out.append(np.asarray(self._clear(pad))[: len(block)])
        return np.concatenate(out)

    def state_valid(self, q) -> bool:
        self.states_checked += 1
        return bool(self._one(np.asarray(q, np.float32)) >= self.state_threshold)

    def motion_valid(self, q1, q2) -> bool:
        self.edges_checked += 1
        ok, n = self._edge(np.asarray(q1, np.float32), np.asarray(q2, np.float32))
        self.states_checked += int(n)
        return bool(ok)

    def edges_valid(self, q1, q2) -> np.ndarray:
        """Certifies many straight edges at once, (E, J) and (E, J) -> bool (E,)."""
        q1, q2 = np.asarray(q1, np.float32), np.asarray(q2, np.float32)
        self.edges_checked += len(q1)
        ok, n = self._edges(q1, q2)
        self.states_checked += int(np.sum(n))
        return np.asarray(ok)

    def path_valid(self, path) -> bool:
        """Every edge of a joint-space path (K, J) certified (one call for all of them)."""
        return bool(self.paths_valid(np.asarray(path)[None])[0])

    def paths_valid(self, paths) -> np.ndarray:
        """Several paths (P, K, J) of K states each -> bool (P,), every edge certified, all
        edges of all paths in one call."""
        p = np.asarray(paths, np.float32)
        ok = self.edges_valid(p[:, :-1].reshape(-1, p.shape[-1]), p[:, 1:].reshape(-1, p.shape[-1]))
        return ok.reshape(p.shape[0], -1).all(axis=1)

    def compile(self, num_joints: int) -> None:
        z = np.zeros(num_joints, np.float32)
        jax.block_until_ready(
            (
                self._one(z),
                self._edge(z, z + 0.1),
                self._clear(np.zeros((8, num_joints), np.float32)),
            )
        )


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


def plan_rrt(
    checker: SdfCollisionChecker,
    lower,
    upper,
    start,
    goal,
    time_limit: float = 1.0,
    max_edge: float = 1.0,
    goal_bias: float = 0.2,
    cost_factor: float = float("inf"),
    simplify: bool = True,
    simplify_s: float = 0.05,
    rewire_factor: float | None = None,
    fallback: bool = True,
    rrtstar_share: float = 0.5,
    seed: int = 0,
) -> dict:
    """RRT* from start to goal, radians; `goal` is one state (J,) or several (G, J), any of
    which will do (OMPL GoalStates, in order of preference). The straight edge to each goal is
    tried first; otherwise OMPL's RRT* (range max_edge rad, goal bias) runs for rrtstar_share
    of the time left, until its first solution (or, with a finite cost_factor, until its path
    is no longer than cost_factor x the straight line). If it has none by then and `fallback`
    is on, OMPL's RRTConnect (a bidirectional first-solution planner) gets the rest of
    time_limit. The path is then shortcut-simplified (at most simplify_s seconds, within the
    limit). Returns path (K, J), solved (an exact solution was found), direct (a straight
    edge was free), planner (which one found it), goal_index, time_s and the numbers of
    edges and states checked."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_ERROR)
    _seed_ompl(ou, seed)
    t0 = time.perf_counter()
    edges0, states0 = checker.edges_checked, checker.states_checked
    start = np.asarray(start, np.float32)
    goals = np.atleast_2d(np.asarray(goal, np.float32))

    def result(path, solved, direct, gi, planner=None):
        return {
            "planner": planner,
            "path": path,
            "solved": solved,
            "direct": direct,
            "goal_index": gi,
            "time_s": time.perf_counter() - t0,
            "edges_checked": checker.edges_checked - edges0,
            "states_checked": checker.states_checked - states0,
        }

    for gi, g in enumerate(goals):
        if checker.motion_valid(start, g):
            return result(np.stack([start, g]), True, True, gi, "straight edge")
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
        # One jitted conservative-advancement call per edge instead of OMPL's
        # state-by-state discretisation.
        def checkMotion(self, s1, s2, *unused):
            return checker.motion_valid(to_np(s1), to_np(s2))

    validity, motion = Validity(si), Motion(si)
    si.setStateValidityChecker(validity)
    si.setMotionValidator(motion)
    si.setup()
    s = space.allocState()
    for j in range(J):
        s[j] = float(start[j])
    gs = ob.GoalStates(si)
    for g in goals:
        st = space.allocState()
        for j in range(J):
            st[j] = float(g[j])
        gs.addState(st)
    pdef = ob.ProblemDefinition(si)
    pdef.addStartState(s)
    pdef.setGoal(gs)
    objective = ob.PathLengthOptimizationObjective(si)
    straight = float(np.min(np.linalg.norm(goals - start, axis=-1)))
    objective.setCostThreshold(ob.Cost(min(cost_factor * straight, 1e30)))
    pdef.setOptimizationObjective(objective)
    planner = og.RRTstar(si)
    planner.setRange(max_edge)
    planner.setGoalBias(goal_bias)
    if rewire_factor is not None:
        planner.setRewireFactor(rewire_factor)
    planner.setProblemDefinition(pdef)
    planner.setup()
    budget = time_limit - (time.perf_counter() - t0)
    rrtstar_s = budget if not fallback else rrtstar_share * budget
    planner.solve(ob.timedPlannerTerminationCondition(max(rrtstar_s, 1e-3)))
    used = "RRTstar"
    if fallback and not pdef.hasExactSolution():  # the rest of the budget: a bidirectional tree
        pdef.clearSolutionPaths()
        planner = og.RRTConnect(si)
        planner.setRange(max_edge)
        planner.setProblemDefinition(pdef)
        planner.setup()
        left = time_limit - (time.perf_counter() - t0)
        planner.solve(ob.timedPlannerTerminationCondition(max(left, 1e-3)))
        used = "RRTConnect"
    solved = bool(pdef.hasExactSolution())
    path, gi = None, None
    if pdef.hasSolution():
        p = pdef.getSolutionPath()
        if solved and simplify:  # bounded: simplify(.., atLeastOnce=True) can take 0.5 s
            ps = og.PathSimplifier(si)
            ps.reduceVertices(p)
            left = time_limit - (time.perf_counter() - t0)
            if left > 0:
                ps.simplify(p, min(simplify_s, left), False)
        path = np.stack([to_np(st) for st in p.getStates()])
        gi = int(np.argmin(np.max(np.abs(goals - path[-1]), axis=-1)))
        if solved:
            path[-1] = goals[gi]  # exactly the goal (OMPL copies it in float64)
    out = result(path, solved, False, gi, used if solved else None)
    del planner, pdef, si, validity, motion, gs  # free OMPL objects before the next plan
    return out


def build_checker(
    robot: Robot,
    sdf_fn,
    cube: Cube,
    tau: float | None = None,
    n_tune: int = 1000,
    seed: int = 1000,
    per_edge: int = 7,
    coarse_per_edge: int = 3,
    margin: float = 0.003,
) -> tuple[SdfCollisionChecker, dict]:
    """Task 3's checker: per_edge^2 grids on the cube's faces (7: 218 points 3.3 cm apart), a
    coarse 3-per-edge subset for the two-level bound, the robot's lever arms, and tau tuned on
    n_tune held-out poses against MuJoCo (`tune_tau`) unless given. Compiled; returns
    (checker, report)."""

    fine = cube_surface_points(cube, per_edge)
    coarse = cube_surface_points(cube, coarse_per_edge)
    chk = SdfCollisionChecker(
        sdf_fn, fine, 0.0, lever_arms(robot), margin=margin, coarse_points=coarse
    )
    t0 = time.perf_counter()
    chk.compile(robot.num_joints)
    if tau is None:
        tau, stats = tune_tau(robot, cube, chk.clearance, n=n_tune, seed=seed)
    else:
        stats = {"tau_m": float(tau)}
    chk.tau = tau
    chk.compile(robot.num_joints)
    report = {
        **stats,
        "tau_m": chk.tau,
        "state_threshold_m": chk.state_threshold,
        "margin_m": chk.margin,
        "lever_arms_m_per_rad": chk.lever.tolist(),
        "num_surface_points": int(len(fine)),
        "surface_covering_radius_m": covering_radius(cube_surface_points(cube, 41), fine),
        "num_coarse_points": int(len(coarse)),
        "coarse_covering_radius_m": covering_radius(fine, coarse),
        "setup_s": time.perf_counter() - t0,
    }
    return chk, report


def select_goals(
    candidates,
    objectives,
    clearance,
    threshold: float,
    start=None,
    obj_tol: float = 4e-6,
    max_goals: int = 8,
    min_sep: float = 0.1,
    order: str = "clearance",
) -> np.ndarray:
    """Goal states for Task 3 from the B candidates of Task 2: those the checker deems clear
    (clearance >= threshold) whose objective is within max(obj_tol, 2 x the best clear one)
    (obj_tol = 4e-6 ~ a 2 mm end-effector gap), ordered by clearance (largest first) or by
    objective (order="objective": the first is the Task 2 solution itself), at most max_goals of them at least min_sep rad apart (max-norm). The first is the primary
    goal. Returns (G, J), G = 0 when no candidate is clear."""
    q = np.asarray(candidates, np.float32)
    obj = np.asarray(objectives, np.float64)
    clear = np.asarray(clearance) >= threshold
    obj = np.where(clear & np.isfinite(obj), obj, np.inf)
    if not np.isfinite(obj).any():
        return q[:0]
    ok = obj <= max(obj_tol, 2.0 * obj.min())
    idx = np.nonzero(ok)[0]
    key = -np.asarray(clearance)[idx] if order == "clearance" else obj[idx]
    idx = idx[np.argsort(key, kind="stable")]
    chosen: list[int] = []
    for i in idx:
        if all(np.max(np.abs(q[i] - q[j])) >= min_sep for j in chosen):
            chosen.append(int(i))
        if len(chosen) == max_goals:
            break
    return q[chosen]
