"""Task 2's end-effector head: a two-layer MLP (F -> 64 -> 3) predicting the end-effector
position (metres) from frozen features of the joint angles.

On the self-model the features are its kinematic branch K(a) (`partial(kinematic_features,
params)`, 128 wide); the paper's baseline is the same head trained from scratch on the raw
joint angles (`raw_features`). The head is trained with optax on (qpos, MuJoCo end-effector)
pairs and saved as a small npz of weights plus a json of its config.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vsm_jax.robot import Robot, ee_position, sample_qpos

HEAD_FILES = ("ee_head.npz", "ee_head.json")


def raw_features(q):
    """The from-scratch baseline's input: joint angles scaled to about [-1, 1]."""
    return q / jnp.pi


def init_head(key, in_dim: int, hidden: int = 64) -> dict:
    k1, k2 = jax.random.split(key)
    return {
        "w1": jax.random.normal(k1, (in_dim, hidden)) * np.sqrt(1.0 / in_dim),
        "b1": jnp.zeros(hidden),
        "w2": jax.random.normal(k2, (hidden, 3)) * np.sqrt(1.0 / hidden),
        "b2": jnp.zeros(3),
        # Standardisation of inputs and outputs; set from the training data, frozen.
        "x_mean": jnp.zeros(in_dim),
        "x_std": jnp.ones(in_dim),
        "y_mean": jnp.zeros(3),
        "y_std": jnp.ones(3),
    }


def apply_head(head: dict, k):
    """Features f32[F] -> end-effector position f32[3] metres. tanh keeps it smooth for the
    planners' gradients."""
    h = jnp.tanh(((k - head["x_mean"]) / head["x_std"]) @ head["w1"] + head["b1"])
    return (h @ head["w2"] + head["b2"]) * head["y_std"] + head["y_mean"]


def head_ee_fn(head: dict, features_fn):
    """ee(q f32[J]) -> f32[3] through the frozen features and the trained head."""
    return lambda q: apply_head(head, features_fn(q))


def ee_dataset(robot: Robot, n: int, seed: int = 0, qpos=None) -> tuple[np.ndarray, np.ndarray]:
    """(qpos (n, J), end-effector positions (n, 3)) from MuJoCo's kinematics; `qpos` (e.g. the
    dataset's train split) replaces the random poses."""
    q = sample_qpos(robot, n, seed) if qpos is None else np.asarray(qpos, np.float32)
    return q, ee_position(robot, q)


def train_head(
    features_fn,
    q_train,
    ee_train,
    steps: int = 6000,
    batch_size: int = 512,
    lr: float = 3e-3,
    hidden: int = 64,
    seed: int = 0,
) -> tuple[dict, dict]:
    """Fits the head on frozen features of the training poses (computed once). Returns (head,
    info with the final training RMSE in metres)."""
    q_train = jnp.asarray(q_train, jnp.float32)
    y = jnp.asarray(ee_train, jnp.float32)
    if q_train.ndim != 2 or y.shape != (q_train.shape[0], 3):
        raise ValueError(f"need qpos (N, J) and ee (N, 3); got {q_train.shape}, {y.shape}")
    feats = jax.jit(jax.vmap(features_fn))(q_train)  # the features are frozen: compute them once
    head = init_head(jax.random.PRNGKey(seed), feats.shape[-1], hidden)
    head.update(
        x_mean=feats.mean(0), x_std=feats.std(0) + 1e-6, y_mean=y.mean(0), y_std=y.std(0) + 1e-6
    )
    frozen = {k: head[k] for k in ("x_mean", "x_std", "y_mean", "y_std")}
    weights = {k: head[k] for k in ("w1", "b1", "w2", "b2")}
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.01))

    def loss(w, idx):
        pred = jax.vmap(apply_head, in_axes=(None, 0))({**w, **frozen}, feats[idx])
        return jnp.mean(jnp.sum(jnp.square(pred - y[idx]), -1))

    @jax.jit
    def run(w, key):
        def step(carry, k):
            w, s = carry
            idx = jax.random.randint(k, (batch_size,), 0, feats.shape[0])
            val, g = jax.value_and_grad(loss)(w, idx)
            u, s = opt.update(g, s, w)
            return (optax.apply_updates(w, u), s), val

        (w, _), losses = jax.lax.scan(step, (w, opt.init(w)), jax.random.split(key, steps))
        return w, losses

    weights, losses = run(weights, jax.random.PRNGKey(seed + 1))
    head = {**weights, **frozen}
    return head, {
        "train_rmse_m": float(np.sqrt(np.mean(np.asarray(losses[-100:])))),
        "steps": steps,
        "num_train": int(q_train.shape[0]),
    }


def head_errors(head: dict, features_fn, q, ee) -> np.ndarray:
    """Per-pose Euclidean error (metres) of the head against true end-effector positions."""
    pred = jax.jit(jax.vmap(head_ee_fn(head, features_fn)))(jnp.asarray(q, jnp.float32))
    return np.linalg.norm(np.asarray(pred) - np.asarray(ee), axis=-1)


def save_head(directory, head: dict, meta: dict | None = None) -> Path:
    """Writes ee_head.npz (weights) and ee_head.json (config: features, sizes, metrics)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    np.savez(d / HEAD_FILES[0], **{k: np.asarray(v, np.float32) for k, v in head.items()})
    cfg = {
        "in_dim": int(head["w1"].shape[0]),
        "hidden": int(head["w1"].shape[1]),
        "activation": "tanh",
        "units": "metres",
        **(meta or {}),
    }
    (d / HEAD_FILES[1]).write_text(json.dumps(cfg, indent=2))
    return d


def load_head(directory) -> tuple[dict, dict]:
    d = Path(directory)
    if not (d / HEAD_FILES[0]).is_file():
        raise FileNotFoundError(f"no end-effector head in {d} (expected {HEAD_FILES[0]})")
    with np.load(d / HEAD_FILES[0]) as z:
        head = {k: jnp.asarray(z[k]) for k in z.files}
    meta = json.loads((d / HEAD_FILES[1]).read_text()) if (d / HEAD_FILES[1]).is_file() else {}
    return head, meta


def nearest_train_distance(q_train, q_test, chunk: int | None = None) -> np.ndarray:
    """Joint-space L2 distance (radians) from each test pose to its nearest training pose."""
    q_train, q_test = np.asarray(q_train), np.asarray(q_test)
    if chunk is None:  # keep the (chunk, N, J) difference array to about 10^7 entries
        chunk = max(1, int(1e7) // max(1, q_train.size))
    out = []
    for i in range(0, len(q_test), chunk):
        d = np.linalg.norm(q_test[i : i + chunk, None] - q_train[None], axis=-1)
        out.append(d.min(1))
    return np.concatenate(out)


def plot_generalisation(path, q_train, q_test, errors: dict) -> Path:
    """Fig. 6C: test error (cm) against distance to the nearest training pose, one series per
    head (e.g. {"self-model features": e1, "from scratch": e2}, metres)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dist = nearest_train_distance(q_train, q_test)
    bins = np.quantile(dist, np.linspace(0, 1, 9))
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, err in errors.items():
        err = np.asarray(err) * 100
        ax.scatter(dist, err, s=4, alpha=0.25)
        mids, means = [], []
        for lo, hi in zip(bins[:-1], bins[1:]):
            sel = (dist >= lo) & (dist <= hi)
            if sel.any():
                mids.append(dist[sel].mean())
                means.append(err[sel].mean())
        ax.plot(mids, means, "-o", label=f"{name} (mean {err.mean():.2f} cm)")
    ax.set_xlabel("distance to nearest training pose (rad)")
    ax.set_ylabel("end-effector error (cm)")
    ax.set_title("End-effector head generalisation")
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
