"""Task 2's end-effector head: a two-layer MLP (F -> 64 -> 3) predicting the end-effector
position (metres) from frozen features of the joint angles.

On the self-model the features are its kinematic branch K(a) (`partial(kinematic_features,
params)`, 128 wide); the paper's baseline is the same head trained from scratch on the raw
joint angles (`raw_features`). Inputs and outputs are standardised with the training set's
mean and std (stored in the head); the hidden layer is act(omega * (x_std @ w1 + b1)), act
sin (default, SIREN-style) or tanh, and the output layer is linear.

Training (`train_head`) is full batch on features computed once (the feature net is frozen):
variable projection — the output layer is the exact ridge least-squares solution for the
current hidden layer, so only (w1, b1) are optimised, by L-BFGS (optax.lbfgs, zoom line
search) — optionally followed by Adam fine-tuning of all four weights. Heads are saved as a
small npz of weights plus a json of their config.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax

from vsm_jax.core.heads import ACTIVATIONS, apply_head
from vsm_jax.core.heads import hidden as _hidden
from vsm_jax.core.model import ModelConfig, init_params, kinematic_features
from vsm_jax.robot.description import Robot, ee_axis, ee_position, forward, sample_qpos

HEAD_FILES = ("ee_head.npz", "ee_head.json")
WEIGHTS = ("w1", "b1", "w2", "b2")


def raw_features(q):
    """The from-scratch baseline's input: joint angles scaled to about [-1, 1]."""
    return q / jnp.pi


def init_head(
    key,
    in_dim: int,
    hidden: int = 64,
    activation: str = "sin",
    omega: float = 1.0,
    out_dim: int = 3,
):
    """Standard-normal-input init: w1 ~ N(0, 1/in_dim); for sin the biases are spread over a
    period (b1 ~ U(+-pi/omega)) so the units start with diverse phases."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    k1, k2, k3 = jax.random.split(key, 3)
    b_range = np.pi / omega if activation == "sin" else 0.5
    return {
        "w1": jax.random.normal(k1, (in_dim, hidden)) * np.sqrt(1.0 / in_dim),
        "b1": jax.random.uniform(k2, (hidden,), minval=-b_range, maxval=b_range),
        "w2": jax.random.normal(k3, (hidden, out_dim)) * np.sqrt(1.0 / hidden),
        "b2": jnp.zeros(out_dim),
        # Standardisation of inputs and outputs; set from the training data, frozen.
        "x_mean": jnp.zeros(in_dim),
        "x_std": jnp.ones(in_dim),
        "y_mean": jnp.zeros(out_dim),
        "y_std": jnp.ones(out_dim),
        "omega": jnp.float32(omega),
        "activation": activation,  # a string: heads are closed over, not traced arguments
    }


def head_ee_fn(head: dict, features_fn):
    """ee(q f32[J]) -> f32[3] through the frozen features and the trained head."""
    return lambda q: apply_head(head, features_fn(q))


def ee_dataset(robot: Robot, n: int, seed: int = 0, qpos=None) -> tuple[np.ndarray, np.ndarray]:
    """(qpos (n, J), end-effector positions (n, 3)) from MuJoCo's kinematics; `qpos` (e.g. the
    dataset's train split) replaces the random poses."""
    q = sample_qpos(robot, n, seed) if qpos is None else np.asarray(qpos, np.float32)
    return q, ee_position(robot, q)


def approach_dataset(
    robot: Robot, n: int, seed: int = 0, length: float = 0.05, qpos=None
) -> tuple[np.ndarray, np.ndarray]:
    """(qpos (n, J), approach points (n, 3)): the point `length` metres in front of the
    end-effector site along the direction it points (`ee_axis`), from MuJoCo's kinematics. A
    head on these points and the end-effector head together give the direction in which the end effector touches."""
    q = sample_qpos(robot, n, seed) if qpos is None else np.asarray(qpos, np.float32)
    d = mujoco.MjData(robot.model)
    out = np.empty((len(q), 3), np.float32)
    pointing = ee_axis(robot)
    for i, qi in enumerate(q):
        forward(robot, qi, d)
        out[i] = d.site_xpos[robot.ee_site] + length * (
            d.site_xmat[robot.ee_site].reshape(3, 3) @ pointing
        )
    return q, out


def _features(features_fn, q, chunk: int = 4096):
    f = jax.jit(jax.vmap(features_fn))
    return jnp.concatenate([f(q[i : i + chunk]) for i in range(0, q.shape[0], chunk)])


def train_head(
    features_fn,
    q_train,
    ee_train,
    steps: int = 1500,
    activation: str = "sin",
    omega: float = 0.5,
    hidden: int = 64,
    ridge: float = 1e-6,
    adam_steps: int = 0,
    lr: float = 1e-4,
    seed: int = 0,
) -> tuple[dict, dict]:
    """Fits the head on frozen features of the training poses (computed once): `steps` L-BFGS
    iterations on (w1, b1) with the output layer solved exactly (ridge `ridge` x N on the
    normal equations), then `adam_steps` full-batch Adam steps (cosine from `lr`) on all
    weights. Returns (head, info with the training RMSE and mean error in metres)."""
    q_train = jnp.asarray(q_train, jnp.float32)
    y = jnp.asarray(ee_train, jnp.float32)
    if q_train.ndim != 2 or y.ndim != 2 or y.shape[0] != q_train.shape[0]:
        raise ValueError(f"need qpos (N, J) and targets (N, D); got {q_train.shape}, {y.shape}")
    feats = _features(features_fn, q_train)  # the features are frozen: compute them once
    head = init_head(
        jax.random.PRNGKey(seed), feats.shape[-1], hidden, activation, omega, y.shape[1]
    )
    x_mean, x_std = feats.mean(0), feats.std(0) + 1e-6
    y_mean, y_std = y.mean(0), y.std(0) + 1e-6
    head.update(x_mean=x_mean, x_std=x_std, y_mean=y_mean, y_std=y_std)
    xs, ys = (feats - x_mean) / x_std, (y - y_mean) / y_std
    static = {k: v for k, v in head.items() if k not in WEIGHTS}

    def hidden1(w):  # (N, H + 1): hidden units and a constant column for b2
        h = _hidden({**static, **w}, xs)
        return jnp.concatenate([h, jnp.ones((h.shape[0], 1), h.dtype)], axis=1)

    def readout(w):  # the output layer's exact (ridge) least-squares solution
        h = hidden1(w)
        gram = h.T @ h + ridge * h.shape[0] * jnp.eye(h.shape[1], dtype=h.dtype)
        return jnp.linalg.solve(gram, h.T @ ys)

    def vp_loss(w):
        r = hidden1(w) @ readout(w) - ys
        return jnp.mean(jnp.sum(r * r, -1))

    def full_loss(w):
        r = _hidden({**static, **w}, xs) @ w["w2"] + w["b2"] - ys
        return jnp.mean(jnp.sum(r * r, -1))

    @jax.jit
    def fit(w):
        opt = optax.lbfgs(memory_size=20)
        vg = optax.value_and_grad_from_state(vp_loss)

        def step(carry, _):
            w, s = carry
            v, g = vg(w, state=s)
            u, s = opt.update(g, s, w, value=v, grad=g, value_fn=vp_loss)
            return (optax.apply_updates(w, u), s), v

        (w, _), losses = jax.lax.scan(step, (w, opt.init(w)), None, length=steps)
        out = readout(w)
        return {**w, "w2": out[:-1], "b2": out[-1]}, losses

    @jax.jit
    def finetune(w):
        opt = optax.adam(optax.cosine_decay_schedule(lr, adam_steps, alpha=0.01))

        def step(carry, _):
            w, s = carry
            v, g = jax.value_and_grad(full_loss)(w)
            u, s = opt.update(g, s, w)
            return (optax.apply_updates(w, u), s), v

        (w, _), losses = jax.lax.scan(step, (w, opt.init(w)), None, length=adam_steps)
        return w, losses

    weights, losses = fit({"w1": head["w1"], "b1": head["b1"]})
    if adam_steps:
        weights, _ = finetune(weights)
    head = {**static, **weights}
    err = np.linalg.norm(np.asarray(jax.vmap(lambda f: apply_head(head, f))(feats) - y), axis=-1)
    return head, {
        "train_rmse_m": float(np.sqrt(np.mean(err**2))),
        "train_error_m": float(err.mean()),
        "lbfgs_steps": steps,
        "adam_steps": adam_steps,
        "activation": activation,
        "omega": float(omega),
        "num_train": int(q_train.shape[0]),
        "final_normalised_loss": float(losses[-1]),
    }


def train_scratch_network(
    q_train,
    ee_train,
    kin_omega0: float = 30.0,
    steps: int = 5000,
    batch: int = 1024,
    lr: float = 1e-4,
    seed: int = 0,
    model_cfg=None,
) -> tuple:
    """The paper's Task 2 baseline: the same network, the kinematic branch (a fresh SIREN,
    J -> 128 x 4, SIREN initialisation) and the 128 -> 64 -> 3 sine head, trained from
    scratch and jointly on the end-effector positions (minibatch Adam, cosine from `lr`, MSE
    on standardised positions). Returns (features_fn, head, info) with features_fn(q) -> (128,)
    the trained branch, so `head_errors(head, features_fn, ...)` scores it like the K head."""
    import dataclasses

    q_train = jnp.asarray(q_train, jnp.float32)
    y = jnp.asarray(ee_train, jnp.float32)
    if q_train.ndim != 2 or y.shape != (q_train.shape[0], 3):
        raise ValueError(f"need qpos (N, J) and ee (N, 3); got {q_train.shape}, {y.shape}")
    cfg = dataclasses.replace(
        model_cfg or ModelConfig(), num_joints=q_train.shape[1], kin_omega0=kin_omega0
    )
    k_net, k_head, k_batch = jax.random.split(jax.random.PRNGKey(seed), 3)
    params = init_params(k_net, cfg)
    kin = {k: v for k, v in params["net"].items() if k.startswith("kin_")}
    head = init_head(k_head, cfg.kin_width, 64, "sin", 1.0)
    y_mean, y_std = y.mean(0), y.std(0) + 1e-6
    head.update(y_mean=y_mean, y_std=y_std)  # features stay unstandardised (they train)
    static = {k: v for k, v in head.items() if k not in WEIGHTS}
    norm = params["norm"]

    def features(kin_w, q):
        return kinematic_features({"net": {**params["net"], **kin_w}, "norm": norm}, q)

    def loss(w, qb, yb):
        f = jax.vmap(lambda q: features(w["kin"], q))(qb)
        pred = jax.vmap(lambda k: apply_head({**static, **w["head"]}, k))(f)
        return jnp.mean(jnp.sum(((pred - yb) / y_std) ** 2, -1))

    opt = optax.adam(optax.cosine_decay_schedule(lr, steps, alpha=0.01))
    n = q_train.shape[0]

    @jax.jit
    def run(w, key):
        def step(carry, k):
            w, s = carry
            idx = jax.random.randint(k, (min(batch, n),), 0, n)
            v, g = jax.value_and_grad(loss)(w, q_train[idx], y[idx])
            u, s = opt.update(g, s, w)
            return (optax.apply_updates(w, u), s), v

        (w, _), losses = jax.lax.scan(step, (w, opt.init(w)), jax.random.split(key, steps))
        return w, losses

    w0 = {"kin": kin, "head": {k: head[k] for k in WEIGHTS}}
    w, losses = run(w0, k_batch)
    head = {**static, **w["head"]}

    def features_fn(q):
        return features(w["kin"], q)

    err = head_errors(head, features_fn, q_train, y)
    # how far the kinematic branch moved from its initialisation (relative L2)
    moved = optax.tree.norm(jax.tree_util.tree_map(jnp.subtract, w["kin"], kin))
    return (
        features_fn,
        head,
        {
            "kin_rel_change": float(moved / optax.tree.norm(kin)),
            "train_error_m": float(err.mean()),
            "adam_steps": steps,
            "batch": min(batch, n),
            "lr": lr,
            "kin_omega0": float(kin_omega0),
            "num_train": int(n),
            "final_normalised_loss": float(losses[-100:].mean()),
        },
    )


def head_errors(head: dict, features_fn, q, ee) -> np.ndarray:
    """Per-pose Euclidean error (metres) of the head against true end-effector positions."""
    pred = jax.jit(jax.vmap(head_ee_fn(head, features_fn)))(jnp.asarray(q, jnp.float32))
    return np.linalg.norm(np.asarray(pred) - np.asarray(ee), axis=-1)


def save_head(directory, head: dict, meta: dict | None = None, name: str = "ee_head") -> Path:
    """Writes NAME.npz (weights, standardisation, omega) and NAME.json (config: features,
    sizes, activation, metrics) into `directory`."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v, np.float32) for k, v in head.items() if k != "activation"}
    np.savez(d / f"{name}.npz", **arrays)
    cfg = {
        **(meta or {}),
        "in_dim": int(head["w1"].shape[0]),
        "hidden": int(head["w1"].shape[1]),
        "activation": head.get("activation", "tanh"),
        "omega": float(head.get("omega", 1.0)),
        "units": "metres",
    }
    (d / f"{name}.json").write_text(json.dumps(cfg, indent=2))
    return d


def load_head(directory, name: str = "ee_head") -> tuple[dict, dict]:
    d = Path(directory)
    npz, cfg = d / f"{name}.npz", d / f"{name}.json"
    if not npz.is_file():
        raise FileNotFoundError(f"no end-effector head in {d} (expected {npz.name})")
    try:
        with np.load(npz) as z:
            head = {k: jnp.asarray(z[k]) for k in z.files}
        meta = json.loads(cfg.read_text()) if cfg.is_file() else {}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:  # a truncated npz or json
        raise ValueError(f"corrupt end-effector head in {d}: {e}") from e
    missing = [k for k in WEIGHTS if k not in head]
    if missing:
        raise ValueError(f"{npz}: not an end-effector head (missing {missing})")
    head["activation"] = meta.get("activation", "tanh")
    if head["activation"] not in ACTIVATIONS:
        raise ValueError(f"{cfg}: unknown activation {head['activation']!r}")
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
        m = err.mean()
        ax.plot(
            mids,
            means,
            "-o",
            label=f"{name} (mean {m:.2f} cm)" if m >= 0.1 else f"{name} (mean {m:.4f} cm)",
        )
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
