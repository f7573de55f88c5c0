"""The viewer's viser app: widgets and scene nodes wired to the pure functions of
`vsm_jax.viewer.views` and `vsm_jax.viewer.tasks`. Nothing drawn is computed here.

    viewer = serve(checkpoint=None, port=8080, block=False)   # the shipped model
    viewer.url, viewer.wait_idle(), viewer.stop()
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

import vsm_jax.data as data
from vsm_jax.planning import targets
from vsm_jax.robot import description as R
from vsm_jax.viewer import tasks as T
from vsm_jax.viewer import views as V

TRUE_RGB = (120, 125, 140)  # the true robot, drawn semi-transparent
LEARNED_RGB = (90, 170, 230)  # the learned surface when not coloured by its error
AFTER_RGB = (70, 190, 110)  # the recovered model's belief
CLOUD_RGB = (240, 140, 30)  # an observed cloud
TARGET_RGB = (220, 40, 40)
CUBE_RGB = (60, 110, 230)
GRIDS = ("48", "64", "96", "128", "192", "256")
NO_SHADOW = dict(cast_shadow=False, receive_shadow=False)  # shadows would move pixels off the body


class Jobs:
    """One worker thread that runs, per key, only the latest job submitted: a slider dragged
    through thirty values re-meshes its last value, not all thirty."""

    def __init__(self, on_error: Callable[[str, BaseException], None]):
        self._cv = threading.Condition()
        self._pending: dict[str, Callable] = {}
        self._order: list[str] = []
        self._busy = False
        self._stop = False
        self._on_error = on_error
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def submit(self, key: str, fn: Callable[[], None]) -> None:
        with self._cv:
            if key not in self._pending:
                self._order.append(key)
            self._pending[key] = fn
            self._cv.notify_all()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._order and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                key = self._order.pop(0)
                fn = self._pending.pop(key)
                self._busy = True
            try:
                fn()
            except Exception as e:  # shown on the page; the viewer keeps running
                self._on_error(key, e)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def wait_idle(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        with self._cv:
            while self._order or self._busy:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


def _error_line(e: BaseException) -> str:
    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
    return f"**error**: {msg}"


def default_target(robot: R.Robot, scene_box, seed: int = 0) -> np.ndarray:
    """A sphere centre every task can reach (sampled clear of the cube): of a few, the one
    farthest from the base's axis while 15 cm inside the scene box, where the model was
    trained (near the box's walls the cameras' clouds were clipped)."""
    c, _ = targets.sample_targets(robot, 16, seed=seed, cube=targets.Cube())
    lo, hi = np.asarray(scene_box[0]) + 0.15, np.asarray(scene_box[1]) - 0.15
    inside = np.all((c >= lo) & (c <= hi), axis=1)
    reach = np.where(inside, np.linalg.norm(c[:, :2], axis=1), -1.0)
    return c[int(np.argmax(reach))]


class Viewer:
    """The running app: a viser server with five panels (body, cameras, planning, damage,
    export) over one self-model. `last` holds what each panel last computed."""

    def __init__(
        self,
        server: viser.ViserServer,
        model: V.Model,
        view: V.ViewConfig,
        plan: T.PlanConfig,
        damage: T.DamageConfig,
        dataset=None,
        export_dir: Path | None = None,
    ):
        self.server, self.model, self.dataset = server, model, dataset
        self.view_cfg, self.plan_cfg, self.damage_cfg = view, plan, damage
        self.export_dir = export_dir
        self.last: dict = {}
        self._status: dict = {}
        self._nodes: dict = {}  # scene handles by name, for the visibility checkboxes
        self._closed = False
        self.body_jobs = Jobs(self._job_error)
        self.task_jobs = Jobs(self._job_error)
        self._planner = T.make_planner(model, plan, log=self._log_plan)
        self._body_params = None  # a recovered model shown in the body panel instead
        self._build_scene()
        self._build_gui()
        self._show_cameras()
        self._request_body()

    # ------------------------------------------------------------------ lifecycle

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def wait_idle(self, timeout: float = 120.0) -> bool:
        """True once every submitted re-mesh, plan and damage run has finished."""
        end = time.monotonic() + timeout
        ok = True
        for jobs in (self.body_jobs, self.task_jobs, self.body_jobs):
            ok &= jobs.wait_idle(max(0.0, end - time.monotonic()))
        return ok

    def look(self, position, look_at) -> None:
        """Moves every connected browser's camera (metres, base frame)."""
        for client in self.server.get_clients().values():
            client.camera.position = tuple(float(v) for v in position)
            client.camera.look_at = tuple(float(v) for v in look_at)

    def look_home(self) -> None:
        cam = self.server.initial_camera
        self.look(cam.position, cam.look_at)

    def stop(self) -> None:
        self._closed = True  # an animation in flight stops drawing
        self.body_jobs.close()
        self.task_jobs.close()
        self.body_jobs.join(5.0)
        self.task_jobs.join(5.0)
        self.server.stop()

    def _job_error(self, key: str, e: BaseException) -> None:
        line = _error_line(e)
        target = {"body": "body", "plan": "plan", "animate": "plan", "damage": "damage"}.get(
            key, "body"
        )
        if target in self._status:
            self._status[target].content = line
        if not isinstance(e, ValueError | FileNotFoundError):
            traceback.print_exception(e)

    # ------------------------------------------------------------------ scene

    def _build_scene(self) -> None:
        s = self.server.scene
        s.set_up_direction("+z")
        lo, hi = np.asarray(self.model.scene_box[0]), np.asarray(self.model.scene_box[1])
        centre = 0.5 * (lo + hi)
        size = float(np.max(hi - lo))
        # Looking at the arm from the front-left and above, its travelling links in view.
        cam = self.server.initial_camera
        cam.position = tuple(centre + size * np.array([0.55, -0.7, 0.05]))
        cam.look_at = (
            float(centre[0]) + 0.08,
            float(centre[1]),
            float(lo[2] + 0.25 * (hi - lo)[2]),
        )
        s.add_grid(
            "/grid",
            width=float(hi[0] - lo[0]),
            height=float(hi[1] - lo[1]),
            cell_size=0.05,
            section_size=0.25,
            position=(float(centre[0]), float(centre[1]), float(lo[2])),
            shadow_opacity=0.0,
        )

    def _draw_body(self, bv: V.BodyView, prefix: str = "/body") -> None:
        g = self._gui
        if len(bv.mesh.faces):
            if g["colour"].value:
                self._add(
                    "mesh_trimesh",
                    f"{prefix}/learned",
                    V.coloured_trimesh(bv.mesh, bv.colours),
                    visible=g["show_learned"].value,
                    **NO_SHADOW,
                )
            else:
                self._add(
                    "mesh_simple",
                    f"{prefix}/learned",
                    bv.mesh.vertices,
                    bv.mesh.faces,
                    color=LEARNED_RGB,
                    visible=g["show_learned"].value,
                    **NO_SHADOW,
                )
        self._add(
            "mesh_simple",
            f"{prefix}/truth",
            bv.true_vertices,
            bv.true_faces,
            color=TRUE_RGB,
            opacity=0.35,
            visible=g["show_truth"].value,
            **NO_SHADOW,
        )

    # ------------------------------------------------------------------ gui

    def _build_gui(self) -> None:
        gui, m, rob = self.server.gui, self.model, self.model.robot
        gui.configure_theme(show_share_button=False, control_width="large")
        gui.main_panel.dock_right()  # the canvas then holds only the scene
        g: dict = {}
        self._gui = g
        tabs = gui.add_tab_group()

        with tabs.add_tab("Body"):
            gui.add_markdown(
                f"**model**: {m.source}  \n**robot**: {Path(rob.path).name}, "
                f"{rob.num_joints} moved joints (sliders in radians, limits from the robot)"
            )
            home = V.home_pose(rob)
            g["joints"] = [
                gui.add_slider(
                    f"{name} (rad)",
                    min=float(lo),
                    max=float(hi),
                    step=0.005,
                    initial_value=float(h),
                )
                for name, lo, hi, h in zip(rob.joint_names, rob.lower, rob.upper, home)
            ]
            for sl in g["joints"]:
                sl.on_update(lambda _: self._request_body())
            g["grid"] = gui.add_dropdown(
                "mesh grid",
                GRIDS,
                initial_value=str(self.view_cfg.resolution)
                if str(self.view_cfg.resolution) in GRIDS
                else "96",
            )
            g["precision"] = gui.add_dropdown(
                "field precision", tuple(V.PRECISIONS), initial_value=self.view_cfg.precision
            )
            g["show_learned"] = gui.add_checkbox("learned surface", True)
            g["show_truth"] = gui.add_checkbox("true robot (MuJoCo)", True)
            g["colour"] = gui.add_checkbox("colour by distance to truth", True)
            g["range"] = gui.add_slider(
                "colour range (mm)", 1.0, 20.0, 0.5, float(self.view_cfg.colour_range_mm)
            )
            g["bar"] = gui.add_image(V.colour_bar(self.view_cfg.colour_range_mm), format="png")
            g["home"] = gui.add_button("home pose")
            self._status["body"] = gui.add_markdown("meshing…")
            for k in ("grid", "precision", "colour"):
                g[k].on_update(lambda _: self._request_body())
            g["range"].on_update(lambda _: self._on_range())
            g["show_learned"].on_update(
                lambda _: self._set_visible("/body/learned", "show_learned")
            )
            g["show_truth"].on_update(lambda _: self._set_visible("/body/truth", "show_truth"))
            g["home"].on_click(lambda _: self.set_pose(V.home_pose(rob)))

        with tabs.add_tab("Cameras"):
            g["frusta"] = gui.add_checkbox("camera frusta", False)
            g["frusta"].on_update(lambda _: self._show_cameras())
            if self.dataset is None:
                gui.add_markdown(
                    "Start the viewer with `--data DIR` (a dataset of this robot) to see a "
                    "pose's fused point cloud."
                )
            else:
                self._splits = V.split_ids(self.dataset)
                g["split"] = gui.add_dropdown("split", tuple(self._splits))
                n = len(next(iter(self._splits.values())))
                g["pose"] = gui.add_slider("pose in split", 0, max(n - 1, 1), 1, 0)
                g["cloud"] = gui.add_checkbox("fused cloud", False)
                g["normals"] = gui.add_checkbox("normals", False)
                g["follow"] = gui.add_checkbox("body follows the pose", True)
                for k in ("split", "pose", "cloud", "normals", "follow"):
                    g[k].on_update(lambda _: self._show_cloud())
            self._status["cameras"] = gui.add_markdown("")

        with tabs.add_tab("Plan"):
            default_c = default_target(rob, m.scene_box, self.plan_cfg.seed)
            g["task"] = gui.add_dropdown("task", T.TASKS, initial_value="touch-any")
            g["target"] = gui.add_vector3(
                "sphere centre (m)", tuple(float(v) for v in default_c), step=0.005
            )
            g["inits"] = gui.add_number("initialisations", self.plan_cfg.inits, min=1, step=1)
            g["iters"] = gui.add_number("iterations", self.plan_cfg.iters, min=1, step=1)
            g["show_target"] = gui.add_checkbox("target and gizmo", True)
            g["plan"] = gui.add_button("Plan")
            g["play"] = gui.add_button("Play trajectory")
            self._status["plan"] = gui.add_markdown("Drag the gizmo or type the centre; then Plan.")
            g["target"].on_update(lambda _: self._on_target_typed())
            g["show_target"].on_update(lambda _: self._show_target())
            g["task"].on_update(lambda _: self._show_cube())
            g["plan"].on_click(lambda _: self._request_plan())
            g["play"].on_click(lambda _: self._request_animation())

        with tabs.add_tab("Damage"):
            offered, why_not = T.damage_scenarios(m)
            if why_not is not None:
                gui.add_markdown(f"Not offered: {why_not}.")
            if offered:
                g["scenario"] = gui.add_dropdown("scenario", offered)
                g["joint"] = gui.add_dropdown(
                    "broken joint", rob.joint_names, initial_value=rob.joint_names[-1]
                )
                # degrees, millimetres for a slide joint (limits set by _angle_limits)
                g["angle"] = gui.add_slider("stuck angle (deg / mm)", -180.0, 180.0, 0.5, 90.0)
                g["method"] = gui.add_dropdown(
                    "observed by", ("cameras", "exact"), initial_value=self.damage_cfg.method
                )
                g["anyway"] = gui.add_checkbox(
                    "recover even if not detected", self.damage_cfg.recover_anyway
                )
                g["run_damage"] = gui.add_button("Run detect / identify / recover")
                g["d_cloud"] = gui.add_checkbox("observed cloud", True)
                g["d_before"] = gui.add_checkbox("belief before recovery", True)
                g["d_after"] = gui.add_checkbox("belief after recovery", True)
                g["d_truth"] = gui.add_checkbox("true changed body", True)
                # the sliders then pose the recovered model (its body is the changed one)
                g["use_recovered"] = gui.add_checkbox("body panel shows the recovered model", False)
                self._status["damage"] = gui.add_markdown(
                    "Pick a damage and run: the cameras observe the changed body."
                )
                g["joint"].on_update(lambda _: self._angle_limits())
                g["run_damage"].on_click(lambda _: self._request_damage())
                g["use_recovered"].on_update(lambda _: self._use_recovered())
                for k, node in (
                    ("d_cloud", "cloud"),
                    ("d_before", "before"),
                    ("d_after", "after"),
                    ("d_truth", "truth"),
                ):
                    g[k].on_update(
                        lambda _, k=k, node=node: self._set_visible(f"/damage/{node}", k)
                    )
                self._angle_limits()

        with tabs.add_tab("Export"):
            g["ply"] = gui.add_button("Download mesh (.ply)")
            g["glb"] = gui.add_button("Download mesh (.glb)")
            g["shot"] = gui.add_button("Screenshot (.png)")
            self._status["export"] = gui.add_markdown(
                "The learned surface at the current pose, coloured by its error."
            )
            g["ply"].on_click(lambda e: self._export(e.client, "ply"))
            g["glb"].on_click(lambda e: self._export(e.client, "glb"))
            g["shot"].on_click(lambda e: self._screenshot(e.client))

        self._add_target()

    def _add(self, kind: str, name: str, *args, **kw):
        """A scene node (replacing one of the same name), remembered for its checkbox."""
        handle = getattr(self.server.scene, f"add_{kind}")(name, *args, **kw)
        self._nodes[name] = handle
        return handle

    def _set_visible(self, node: str, key: str) -> None:
        handle = self._nodes.get(node)
        if handle is not None:
            handle.visible = bool(self._gui[key].value)

    # ------------------------------------------------------------------ body

    def pose(self) -> np.ndarray:
        return np.array([s.value for s in self._gui["joints"]], np.float32)

    def set_pose(self, q) -> None:
        q = R.check_qpos(self.model.robot, np.asarray(q, np.float32), "joint angles")
        for s, v in zip(self._gui["joints"], q):
            s.value = float(v)
        self._request_body()

    def _current_view_cfg(self) -> V.ViewConfig:
        g = self._gui
        return dataclasses.replace(
            self.view_cfg,
            resolution=int(g["grid"].value),
            precision=g["precision"].value,
            colour_range_mm=float(g["range"].value),
        )

    def _request_body(self) -> None:
        self.body_jobs.submit("body", self._update_body)

    def _update_body(self) -> None:
        q, cfg = self.pose(), self._current_view_cfg()
        bv = V.body_view(self.model, q, cfg, self._body_params)
        self._draw_body(bv)
        self.last["body"] = bv
        st = bv.stats()
        err = (
            f"distance to the true surface: median {st['median_mm']:.2f} mm, "
            f"95th percentile {st['p95_mm']:.2f} mm"
            if st["faces"]
            else "no zero level set in the box"
        )
        which = (
            "recovered model (coloured against the intact robot)"
            if self._body_params is not None
            else "learned model"
        )
        self._status["body"].content = (
            f"re-meshed in {st['seconds']:.2f} s (grid {cfg.resolution}, {cfg.precision}): "
            f"{st['faces']:,} faces of the {which}; {err}  \n"
            "pose: "
            + ", ".join(
                f"{n} {self.model.robot.joint_text(j, v, signed=True)}"
                for j, (n, v) in enumerate(zip(self.model.robot.joint_names, q))
            )
        )

    def _on_range(self) -> None:
        self._gui["bar"].image = V.colour_bar(float(self._gui["range"].value))
        self._request_body()

    # ------------------------------------------------------------------ cameras

    def _show_cameras(self) -> None:
        meta = self.dataset.meta if self.dataset is not None else None
        show = bool(self._gui["frusta"].value)
        for cam in V.rig_cameras(self.model.robot, meta):
            f = V.frustum(cam)
            self.server.scene.add_camera_frustum(
                f"/cameras/{f['name']}",
                fov=f["fov"],
                aspect=f["aspect"],
                scale=0.12,
                color=(40, 40, 40),
                wxyz=f["wxyz"],
                position=f["position"],
                visible=show,
            )

    def _show_cloud(self) -> None:
        g = self._gui
        ids = self._splits[g["split"].value]
        g["pose"].max = max(len(ids) - 1, 1)
        pid = ids[min(int(g["pose"].value), len(ids) - 1)]
        p = V.dataset_pose(self.dataset, pid)
        self._add(
            "point_cloud",
            "/cameras/cloud",
            p["points"],
            V.normal_colours(p["normals"]),
            point_size=0.004,
            visible=bool(g["cloud"].value),
        )
        seg = V.normal_segments(p["points"], p["normals"])
        self._add(
            "line_segments",
            "/cameras/normals",
            seg,
            (30, 30, 30),
            thickness=0.0008,
            visible=bool(g["normals"].value),
        )
        self.last["cloud"] = {"pose_id": pid, **p}
        self._status["cameras"].content = (
            f"pose {pid} ({g['split'].value}): {len(p['points']):,} points; angles "
            + ", ".join(
                self.model.robot.joint_text(j, v, signed=True) for j, v in enumerate(p["qpos"])
            )
        )
        if g["follow"].value:
            self.set_pose(np.clip(p["qpos"], self.model.robot.lower, self.model.robot.upper))

    # ------------------------------------------------------------------ planning

    def _add_target(self) -> None:
        g, s = self._gui, self.server.scene
        c = np.asarray(g["target"].value)
        self._sphere = s.add_icosphere(
            "/plan/target", self.plan_cfg.radius, TARGET_RGB, position=c, **NO_SHADOW
        )
        self._gizmo = s.add_transform_controls(
            "/plan/gizmo", scale=0.08, disable_rotations=True, position=c
        )
        self._gizmo.on_update(lambda _: self._on_gizmo())
        cube = targets.Cube()
        self._cube = s.add_box(
            "/plan/cube",
            CUBE_RGB,
            (2 * cube.half_size,) * 3,
            opacity=0.3,
            position=cube.center,
            visible=False,
            **NO_SHADOW,
        )

    def _show_target(self) -> None:
        self._sphere.visible = self._gizmo.visible = bool(self._gui["show_target"].value)

    def _on_gizmo(self) -> None:
        p = tuple(float(v) for v in self._gizmo.position)
        self._sphere.position = p
        self._gui["target"].value = p

    def _on_target_typed(self) -> None:
        p = np.asarray(self._gui["target"].value, np.float64)
        self._sphere.position = p
        self._gizmo.position = p

    def _show_cube(self) -> None:
        self._cube.visible = self._gui["task"].value == "avoid"

    def _log_plan(self, msg: str) -> None:
        self._status["plan"].content = msg

    def _request_plan(self) -> None:
        self._status["plan"].content = f"planning {self._gui['task'].value}…"
        self.task_jobs.submit("plan", self._run_plan)

    def _run_plan(self) -> None:
        g = self._gui
        cfg = dataclasses.replace(
            self.plan_cfg, inits=int(g["inits"].value), iters=int(g["iters"].value)
        )
        if (cfg.inits, cfg.iters) != (self.plan_cfg.inits, self.plan_cfg.iters):
            self.plan_cfg = cfg  # a new size compiles new solvers
            self._planner = T.make_planner(self.model, cfg, log=self._log_plan)
        self._show_cube()
        n = self.last.get("plans", 0)
        res = self._planner(g["task"].value, np.asarray(g["target"].value), n)
        self.last["plans"] = n + 1
        self.last["plan"] = res
        self._status["plan"].content = T.plan_summary(res)
        p = res["ee_path"]
        self._add(
            "line_segments", "/plan/path", np.stack([p[:-1], p[1:]], 1), TARGET_RGB, thickness=0.004
        )
        self._request_animation()

    def _request_animation(self) -> None:
        if "plan" in self.last:
            self.task_jobs.submit("animate", self._animate)

    def _animate(self, fps: float = 10.0) -> None:
        """The plan played on the true robot, the learned surface following at a coarse grid
        (at the viewer's grid it could not keep up), then the sliders set to its end."""
        res = self.last["plan"]
        cfg = dataclasses.replace(self._current_view_cfg(), resolution=48)
        frames = res["frames"]
        for q in frames:
            if self._closed:
                return
            t0 = time.perf_counter()
            self._draw_body(V.body_view(self.model, q, cfg))
            time.sleep(max(0.0, 1.0 / fps - (time.perf_counter() - t0)))
        self.set_pose(frames[-1])

    # ------------------------------------------------------------------ damage

    def _angle_limits(self) -> None:
        g, rob = self._gui, self.model.robot
        j = rob.joint_names.index(g["joint"].value)
        sc = rob.display_scale[j]
        lo, hi = float(rob.lower[j] * sc), float(rob.upper[j] * sc)
        g["angle"].min, g["angle"].max = lo, hi
        g["angle"].value = float(np.clip(g["angle"].value, lo, hi))

    def _use_recovered(self) -> None:
        rec = (self.last.get("damage") or {}).get("recovery")
        on = bool(self._gui["use_recovered"].value) and rec is not None
        self._body_params = rec["params"] if on else None
        self._request_body()

    def _request_damage(self) -> None:
        self._status["damage"].content = "running…"
        self.task_jobs.submit("damage", self._run_damage)

    def _damage_log(self, msg: str) -> None:
        self._status["damage"].content = msg

    def _run_damage(self) -> None:
        g = self._gui
        scen = T.make_damage(
            g["scenario"].value,
            g["joint"].value,
            float(g["angle"].value)
            / self.model.robot.display_scale[self.model.robot.joint_names.index(g["joint"].value)],
            self.model.robot,
        )
        cfg = dataclasses.replace(
            self.damage_cfg, method=g["method"].value, recover_anyway=bool(g["anyway"].value)
        )
        res = T.run_damage(self.model, scen, cfg, log=self._damage_log)
        self.last["damage"] = res
        obs = res["observation"]
        cmd = obs.commands[0]
        # The damage picture replaces the body panel's and the plan's (whose poses differ).
        g["show_learned"].value = False
        g["show_truth"].value = False
        g["show_target"].value = False
        self._cube.visible = False
        if "/plan/path" in self._nodes:
            self._nodes["/plan/path"].visible = False
        self._add(
            "point_cloud",
            "/damage/cloud",
            obs.points[0],
            CLOUD_RGB,
            point_size=0.003,
            visible=g["d_cloud"].value,
        )
        vcfg = self._current_view_cfg()
        before = V.learned_surface(self.model.params, cmd, self.model.scene_box, vcfg)
        if len(before.faces):
            self._add(
                "mesh_simple",
                "/damage/before",
                before.vertices,
                before.faces,
                color=LEARNED_RGB,
                opacity=0.55,
                visible=g["d_before"].value,
                **NO_SHADOW,
            )
        tv, tf = T.true_damaged_body(scen, cmd, self.model.robot)
        self._add(
            "mesh_simple",
            "/damage/truth",
            tv,
            tf,
            color=TRUE_RGB,
            opacity=0.25,
            visible=g["d_truth"].value,
            **NO_SHADOW,
        )
        rec = res["recovery"]
        if rec is not None:
            after = V.learned_surface(rec["params"], cmd, self.model.scene_box, vcfg)
            if len(after.faces):
                self._add(
                    "mesh_simple",
                    "/damage/after",
                    after.vertices,
                    after.faces,
                    color=AFTER_RGB,
                    opacity=0.8,
                    visible=g["d_after"].value,
                    **NO_SHADOW,
                )
        self._status["damage"].content = T.damage_summary(res, self.model.robot)

    # ------------------------------------------------------------------ export

    def _export(self, client, fmt: str) -> None:
        bv = self.last.get("body")
        if bv is None:
            raise ValueError("no mesh yet")
        blob = V.export_bytes(bv.mesh, fmt, bv.colours)
        name = f"learned-surface.{fmt}"
        if self.export_dir is not None:
            self.export_dir.mkdir(parents=True, exist_ok=True)
            (self.export_dir / name).write_bytes(blob)
        if client is not None:
            client.send_file_download(name, blob)
        self._status[
            "export"
        ].content = f"{name}: {len(bv.mesh.faces):,} faces, {len(blob):,} bytes"

    def _screenshot(self, client) -> None:
        if client is None:
            return
        cam = client.camera
        h, w = int(cam.image_height), int(cam.image_width)
        img = client.get_render(height=h, width=w, transport_format="png", timeout=30.0)
        blob = V.png_bytes(img)
        client.send_file_download("vsm-jax-view.png", blob)
        if self.export_dir is not None:
            (self.export_dir / "vsm-jax-view.png").write_bytes(blob)
        self._status["export"].content = f"screenshot {w}x{h} px"


def serve(
    checkpoint: str | Path | None = None,
    *,
    robot: str | None = None,
    data_dir: str | Path | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    view: V.ViewConfig = V.ViewConfig(),
    plan: T.PlanConfig = T.PlanConfig(),
    damage: T.DamageConfig = T.DamageConfig(),
    export_dir: str | Path | None = None,
    block: bool = True,
    verbose: bool = True,
) -> Viewer:
    """Serves the viewer for a checkpoint (None: the shipped model) on http://host:port.
    The robot comes from the checkpoint's config (`robot` overrides it); `data_dir`, a dataset
    of that robot, adds its camera clouds. With `block`, runs until interrupted."""
    model = V.load_model(checkpoint, robot)
    dataset = data.load_dataset(data_dir, robot=model.robot) if data_dir else None
    server = viser.ViserServer(host=host, port=int(port), verbose=verbose)
    viewer = Viewer(
        server, model, view, plan, damage, dataset, Path(export_dir) if export_dir else None
    )
    if not block:
        return viewer
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        viewer.stop()
    return viewer
