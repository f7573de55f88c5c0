"""The damage experiment's figures: the robot's belief before and after recovery beside the
true body (the paper's Fig. 7B-C) and detect / identify / recover (its Fig. 8)."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import PAPER_SCENE_BOX
from vsm_jax.resilience.detect import model_field
from vsm_jax.resilience.observe import Observation


def _pyplot():
    # matplotlib only for figures (off the library's hot paths), headless
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def surface_points(model, a, scene_box=PAPER_SCENE_BOX, res: int = 96) -> np.ndarray:
    """Grid points near the model's zero level set at joint angles a (a light stand-in for
    a mesh), metres."""
    lo, hi = np.asarray(scene_box[0]), np.asarray(scene_box[1])
    axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    field, p, _ = model_field(model)
    fn = jax.jit(lambda p, x, a: field(p, a)(x))
    a = jnp.asarray(a, jnp.float32)
    d = np.concatenate([np.asarray(fn(p, jnp.asarray(c), a)) for c in np.array_split(g, 16)])
    eps = 0.6 * float(np.max(hi - lo)) / res
    return g[np.abs(d) < eps]


def belief_figure(
    model,
    recovered,
    kind: str,
    held: Observation,
    path: Path,
    scene_box=PAPER_SCENE_BOX,
    res: int = 96,
    robot=None,
) -> None:
    """The robot's belief (the model at the commanded angles) before and after recovery,
    beside the true changed body, for one held-out changed pose. `robot` (a Robot) writes
    the commanded pose in its joints' units (millimetres for a slide joint)."""
    plt = _pyplot()
    cmd, truth = held.commands[0], held.points[0]
    panels = [("belief before recovery", surface_points(model, cmd, scene_box, res))]
    if recovered is not None:
        panels.append(("belief after recovery", surface_points(recovered, cmd, scene_box, res)))
    panels.append(("true body (observed)", truth))
    lo, hi = np.asarray(scene_box[0]), np.asarray(scene_box[1])
    fig = plt.figure(figsize=(4.2 * len(panels), 4.4))
    for i, (title, p) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        p = p[np.random.default_rng(0).permutation(len(p))[:6000]]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=1, c=p[:, 2], cmap="viridis")
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]), title=title)
        ax.set_box_aspect(tuple(hi - lo))
        ax.view_init(elev=20, azim=135)
    if robot is None:
        pose = f"{np.degrees(cmd).round(0).tolist()} deg"
    else:
        pose = ", ".join(robot.joint_text(j, v) for j, v in enumerate(np.asarray(cmd)))
    fig.suptitle(f"{kind}: commanded {pose}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def resilience_figure(results: dict, joint_names, path: Path, units=None) -> None:
    """Detect (errors vs threshold), identify (inferred vs commanded angles), recover (the
    held-out error over recovery time). `units`: each joint's display unit ("deg" or "mm",
    as `Robot.display_units`; default all degrees)."""
    plt = _pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    det, stat = results["detect"], results["detect"]["stat"]
    n = len(det[f"current_{stat}_m"])
    x = np.arange(n)
    ax[0].bar(
        x - 0.2, np.asarray(det[f"original_{stat}_m"]) * 1e3, 0.4, label="original (intact) body"
    )
    ax[0].bar(x + 0.2, np.asarray(det[f"current_{stat}_m"]) * 1e3, 0.4, label="current body")
    ax[0].axhline(det["threshold_m"] * 1e3, color="k", ls="--", label="threshold (intact held-out)")
    ax[0].set(
        xlabel="commanded pose",
        ylabel=f"prediction error ({stat}, mm)",
        yscale="log",
        title=f"detect: {'damage' if results['detected'] else 'no damage'}",
    )
    ax[0].legend(fontsize=8)
    idr = results["identify"]
    c, a = np.asarray(idr["commands_deg"]), np.asarray(idr["inferred_deg"])
    for j, name in enumerate(joint_names):
        ax[1].scatter(c[:, j], a[:, j], label=name, s=30)
    units = list(units) if units is not None else ["deg"] * len(joint_names)
    # the diagonal spans the values drawn: a slide joint's millimetres leave the ±180° box
    span = max(180.0, float(np.max(np.abs(np.concatenate([c.ravel(), a.ravel(), [0.0]])))))
    lim = [-span, span]
    ax[1].plot(lim, lim, "k:", lw=1)
    unit = "deg" if set(units) <= {"deg"} else "deg; mm for slide joints"
    ax[1].set(
        xlabel=f"commanded angle ({unit})",
        ylabel=f"inferred angle ({unit})",
        xlim=lim,
        ylim=lim,
        title=f"identify: {results['identified']}"
        + (
            f" ({results['joint']} at {results['angle_deg']:.1f} "
            f"{units[list(joint_names).index(results['joint'])]})"
            if results["joint"]
            else ""
        ),
    )
    ax[1].legend(fontsize=8)
    rec = results.get("recovery")
    if rec:
        cv = rec["curve"]
        ax[2].plot(
            [p["time_s"] for p in cv],
            [p["error_m"] * 1e3 for p in cv],
            "o-",
            label="held-out changed pose",
        )
        ax[2].axhline(
            rec["intact_error_m"] * 1e3, color="g", ls="--", label="intact model on intact body"
        )
        ax[2].axhline(
            1.5 * rec["intact_error_m"] * 1e3, color="g", ls=":", label="1.5 x intact (target)"
        )
        ax[2].set(
            xlabel="recovery time (s)",
            ylabel="error (mm)",
            title=f"recover ({rec.get('method', 'finetune')}): {rec['time_s']:.0f} s",
        )
        ax[2].legend(fontsize=8)
    else:
        ax[2].text(
            0.5,
            0.5,
            "no recovery run\n(fixed oracle model or nothing detected)",
            ha="center",
            va="center",
        )
        ax[2].set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
