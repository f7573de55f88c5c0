"""Checkpoints: orbax training checkpoints and small exported model directories.

A training run directory holds `config.json` and orbax step directories (`<step>/`), each with
the full train state (params incl. normalisation, optimizer state, step, rng). An exported
model directory (what ships under assets/pretrained/) holds `config.json` and `params.npz`.
`load_checkpoint` accepts either and returns the `params` pytree that `query_sdf` takes.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import config_from_params
from vsm_jax.core.parts import PART_KEY, check_part

PRETRAINED = Path(__file__).resolve().parents[2] / "assets" / "pretrained"


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        key = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = np.asarray(v)
    return out


def _unflatten(flat):
    tree: dict = {}
    for key, v in flat.items():
        node = tree
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(v)
    return tree


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def export_model(params: dict, out_dir: str | os.PathLike, config: dict | None = None) -> Path:
    """Writes params (weights + normalisation) as params.npz beside config.json, atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    flat = _flatten(jax.device_get(params))
    fd, tmp = tempfile.mkstemp(dir=out, prefix="params.", suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **flat)
    os.replace(tmp, out / "params.npz")
    atomic_write_json(out / "config.json", config or {})
    return out


def _load_npz(path: Path) -> dict:
    try:
        with np.load(path) as z:
            flat = {k: z[k] for k in z.files}
    except Exception as e:
        raise ValueError(f"checkpoint file {path} is corrupt or unreadable: {e}") from e
    params = _unflatten(flat)
    _validate(params, path)
    return params


def _validate(params, path) -> None:
    if "net" not in params or "norm" not in params:
        raise ValueError(f"checkpoint {path} holds no self-model params (keys {list(params)})")
    for key in ("center", "scale", "angle_scale", "omega0"):
        if key not in params["norm"]:
            raise ValueError(f"checkpoint {path} lacks normalisation entry {key!r}")
    cfg = config_from_params(params)
    if PART_KEY in params:
        check_part(params[PART_KEY], cfg.kin_width, f"checkpoint {path}: attached part")
    bad = [k for k, v in _flatten(params).items() if not np.all(np.isfinite(v))]
    if bad:
        raise ValueError(f"checkpoint {path} has non-finite values in {bad[:3]}")


def latest_step_dir(run_dir: Path) -> Path | None:
    steps = [p for p in run_dir.iterdir() if p.is_dir() and p.name.isdigit()]
    return max(steps, key=lambda p: int(p.name)) if steps else None


def load_checkpoint(path: str | os.PathLike) -> dict:
    """params pytree from an exported model dir, a training run dir (its latest step) or one
    step dir of a run. Raises FileNotFoundError / ValueError naming the problem."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_file() and path.suffix == ".npz":
        return _load_npz(path)
    if (path / "params.npz").is_file():
        return _load_npz(path / "params.npz")
    step_dir = path
    if path.is_dir() and not path.name.isdigit():
        step_dir = latest_step_dir(path)
        if step_dir is None:
            raise FileNotFoundError(f"{path} holds no params.npz and no checkpoint steps")
    return restore_state(step_dir)["params"]


def restore_state(step_dir: Path, target=None) -> dict:
    """Restores a train-state pytree saved by `save_state` (optionally onto a target's
    structure and shardings)."""
    import orbax.checkpoint as ocp

    step_dir = Path(step_dir).absolute()
    item = step_dir / "state"
    if not item.is_dir():
        raise FileNotFoundError(
            f"checkpoint step {step_dir} has no 'state' item (incomplete or not a checkpoint)"
        )
    try:
        ckptr = ocp.StandardCheckpointer()
        state = ckptr.restore(item, target) if target is not None else ckptr.restore(item)
    except Exception as e:
        raise ValueError(f"checkpoint {step_dir} is corrupt or incompatible: {e}") from e
    if "params" in state:
        _validate(state["params"], step_dir)
    return state


def save_state(run_dir: Path, step: int, state: dict, keep: int = 3) -> Path:
    """Writes the train state as step dir `<run_dir>/<step>` atomically (orbax writes into a
    temporary dir and renames it when complete), keeping the newest `keep` steps."""
    import orbax.checkpoint as ocp

    run_dir = Path(run_dir).absolute()
    final = run_dir / str(step)
    tmp = run_dir / f".{step}.partial"
    if tmp.exists():
        _rmtree(tmp)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(tmp / "state", state)
    ckptr.wait_until_finished()
    if final.exists():
        _rmtree(final)
    os.replace(tmp, final)
    steps = sorted(
        (p for p in run_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name)
    )
    for old in steps[:-keep]:
        _rmtree(old)
    return final


def _rmtree(p: Path) -> None:
    import shutil

    shutil.rmtree(p, ignore_errors=True)


def load_pretrained(robot: str = "widowx200") -> dict:
    path = PRETRAINED / robot
    if not (path / "params.npz").is_file():
        raise FileNotFoundError(
            f"no pretrained self-model shipped for {robot!r} (looked in {path})"
        )
    return load_checkpoint(path)
