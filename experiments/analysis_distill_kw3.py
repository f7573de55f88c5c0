"""Re-parameterise a trained self-model's kinematic branch at a lower frequency by distillation
(a CPU stand-in for retraining the shipped model with --kin-omega0 3 on a GPU).

The student has the teacher's architecture with kin_omega0 = 3; it starts from the teacher's
coordinate, head and output weights and a fresh kinematic net. It never sees a camera: the
teacher (a model learned from the five cameras) is the only signal, so the student is still a
model learned from joint angles and depth images.

Phase 1 (per pose, no points): the student's kinematic net regresses the teacher's per-pose
code b(a) = W0_k K_t(a), the only way the pose enters the head. Saved as OUT/phase1.
Phase 2 (points): the student's field regresses the teacher's f at points near the teacher's
surface (one Newton step from uniform points, plus Gaussian offsets) and uniform in the box.
Measured: phase 2 does not help (all weights at 3e-5: 1.65 -> ~3.5 mm within 200 steps;
kinematic net only at 1e-5: 1.55 -> 1.65 mm on a fixed 32-pose set), so OUT/phase1 is the result.

    python -m experiments.analysis_distill_kw3 OUT [P1_STEPS [P2_MINUTES [P2_LR [{kin,all} [PHASE1_DIR]]]]]

results/distill_kw3/model is `... OUT 10000 15 1e-5 kin` with phase 2 stopped at 600 steps
(OUT/phase1). The teacher is the ω0 = 30 model, results/pretrained-kw30.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import vsm_jax
from vsm_jax.core.model import ModelConfig, init_params, kinematic_features, sdf_from_features
from vsm_jax.evaluation import metrics
from vsm_jax.evaluation.mesh import model_field
from vsm_jax.robot import description as R
from vsm_jax.training.checkpoint import export_model

TEACHER = "results/pretrained-kw30"  # the ω0 = 30 model learned from the cameras


def main(argv=None):
    argv = sys.argv if argv is None else [sys.argv[0], *argv]
    out = argv[1]
    P1 = int(argv[2]) if len(argv) > 2 else 4000
    P2_MIN = float(argv[3]) if len(argv) > 3 else 30.0
    P2_LR = float(argv[4]) if len(argv) > 4 else 1e-4
    P2_WHAT = argv[5] if len(argv) > 5 else "kin"  # "kin": kinematic net only; "all"
    KW = 3.0

    robot = R.load_robot()
    lo, hi = jnp.asarray(robot.lower), jnp.asarray(robot.upper)
    teacher = vsm_jax.load_checkpoint(TEACHER)
    cfg = ModelConfig(kin_omega0=KW)
    fresh = init_params(jax.random.PRNGKey(1), cfg)
    student = {
        "net": {
            k: (fresh["net"][k] if k.startswith("kin_") else teacher["net"][k])
            for k in teacher["net"]
        },
        "norm": fresh["norm"],
    }
    n_coord = teacher["net"]["coord_0"]["kernel"].shape[1]
    w0k = teacher["net"]["head_0"]["kernel"][n_coord:]  # (kin_width, head_width)

    def pose_code(params, a, w0k):
        return kinematic_features(params, a) @ w0k

    def sample_a(key, n):
        return lo + jax.random.uniform(key, (n, lo.shape[0])) * (hi - lo)

    P1_FROM = argv[6] if len(argv) > 6 else None  # a phase-1 model dir to start from

    # ---- phase 1: the per-pose code, on the kinematic net only (head_0's kin rows kept) ----
    t0 = time.perf_counter()
    opt1 = optax.adam(optax.cosine_decay_schedule(1e-3, P1))
    kin = {k: v for k, v in student["net"].items() if k.startswith("kin_")}
    s1 = opt1.init(kin)

    @jax.jit
    def step1(kin, s, key):
        a = sample_a(key, 4096)
        tgt = jax.vmap(lambda q: pose_code(teacher, q, w0k))(a)

        def loss(kin):
            p = {"net": {**student["net"], **kin}, "norm": student["norm"]}
            pred = jax.vmap(lambda q: pose_code(p, q, w0k))(a)
            return jnp.mean((pred - tgt) ** 2) / jnp.mean(tgt**2)

        v, g = jax.value_and_grad(loss)(kin)
        u, s = opt1.update(g, s, kin)
        return optax.apply_updates(kin, u), s, v

    key = jax.random.PRNGKey(0)
    for i in range(0 if P1_FROM else P1):
        key, k = jax.random.split(key)
        kin, s1, v = step1(kin, s1, k)
        if i % 500 == 0 or i == P1 - 1:
            print(
                f"phase1 {i} rel mse {float(v):.4f} ({time.perf_counter() - t0:.0f} s)", flush=True
            )
    student["net"].update(kin)
    if P1_FROM:
        student = vsm_jax.load_checkpoint(P1_FROM)
    else:
        export_model(
            student,
            f"{out}/phase1",
            {"distilled_from": TEACHER, "kin_omega0": KW, "phase1_steps": P1},
        )
    p1_s = time.perf_counter() - t0

    # ---- phase 2: the field itself (the kinematic net, or all weights) ----
    scale = float(teacher["norm"]["scale"])
    box_lo = teacher["norm"]["center"] - 1.0 / scale
    box_hi = teacher["norm"]["center"] + 1.0 / scale
    POSES, PTS = 8, 1024
    # measured: fine-tuning all weights at 3e-5 on 8-pose batches raised the error from 1.65 to
    # ~3.5 mm within 200 steps (it unlearns the teacher's head); the default trains the kin net only
    P2_STEPS = max(1, int(P2_MIN * 60 / 0.25))
    opt2 = optax.adam(optax.cosine_decay_schedule(P2_LR, P2_STEPS))
    train_keys = [k for k in student["net"] if P2_WHAT == "all" or k.startswith("kin_")]
    s2 = opt2.init({k: student["net"][k] for k in train_keys})

    def teacher_points(key, a):
        k1, k2 = jax.random.split(key)
        u = box_lo + jax.random.uniform(k1, (PTS, 3)) * (box_hi - box_lo)
        kt = kinematic_features(teacher, a)
        f = lambda x: sdf_from_features(teacher, x, kt)  # noqa: E731
        fv, g = jax.vmap(jax.value_and_grad(f))(u)
        near = u - fv[:, None] * g  # one Newton step onto the teacher's surface
        sig = jnp.where(jnp.arange(PTS) % 2 == 0, 0.002, 0.02)[:, None]
        near = near + sig * jax.random.normal(k2, (PTS, 3))
        x = jnp.concatenate([near, u[: PTS // 4]])
        return x, jax.vmap(f)(x)

    def field_error(tr, a, xs, ts):
        """Mean |f_student - f_teacher| (metres) over poses a and their points xs, targets ts."""
        p = {"net": {**student["net"], **tr}, "norm": student["norm"]}

        def per_pose(q, x, t):
            k = kinematic_features(p, q)
            return jnp.mean(jnp.abs(jax.vmap(lambda y: sdf_from_features(p, y, k))(x) - t))

        return jnp.mean(jax.vmap(per_pose)(a, xs, ts))

    @jax.jit
    def step2(tr, s, key):
        ka, kp = jax.random.split(key)
        a = sample_a(ka, POSES)
        xs, ts = jax.vmap(teacher_points)(jax.random.split(kp, POSES), a)

        v, g = jax.value_and_grad(field_error)(tr, a, xs, ts)
        u, s = opt2.update(g, s, tr)
        return optax.apply_updates(tr, u), s, v

    net = {k: student["net"][k] for k in train_keys}
    ek = jax.random.PRNGKey(99)
    ea = sample_a(ek, 32)
    exs, ets = jax.vmap(teacher_points)(jax.random.split(ek, 32), ea)

    eval2 = jax.jit(lambda tr: field_error(tr, ea, exs, ets))

    t1 = time.perf_counter()
    i = 0
    hist = []
    while i < P2_STEPS and time.perf_counter() - t1 < P2_MIN * 60:
        key, k = jax.random.split(key)
        net, s2, v = step2(net, s2, k)
        if i % 200 == 0:
            e = float(eval2(net))
            hist.append((i, float(v), e))
            print(
                f"phase2 {i} |f_s - f_t| batch {float(v) * 1e3:.2f} mm, fixed 32 poses {e * 1e3:.3f} mm ({time.perf_counter() - t1:.0f} s)",
                flush=True,
            )
        i += 1
    student["net"].update(net)
    p2_s = time.perf_counter() - t1

    # ---- evaluation against MuJoCo's exact geometry, teacher and student on the same poses ----
    q = R.sample_qpos(robot, 12, 123)
    qw = R.sample_qpos(robot, 12, 124)
    rows = {}
    for name, p in (("teacher", teacher), ("student", student)):
        r = [
            metrics.per_link_sdf(
                lambda qq, p=p: model_field(p, qq), robot, q[j], qw[j], 4000, 4000, seed=j
            )["travelling"]
            for j in range(len(q))
        ]
        rows[name] = {
            k: float(np.nanmedian([x[k] for x in r]) * 1e3)
            for k in ("surface_abs_sdf", "off_surface_abs_err", "surface_abs_sdf_wrong_pose")
        }
        print(name, rows[name], flush=True)
    export_model(student, f"{out}/model", {"distilled_from": TEACHER, "kin_omega0": KW})
    json.dump(
        {
            "phase2_lr": P2_LR,
            "phase2_trains": P2_WHAT,
            "phase1_steps": P1,
            "phase1_s": p1_s,
            "phase2_steps": i,
            "phase2_s": p2_s,
            "eval_12_random_poses_mm": rows,
            "history": hist,
        },
        open(f"{out}/distill.json", "w"),
        indent=1,
    )


if __name__ == "__main__":
    main()
