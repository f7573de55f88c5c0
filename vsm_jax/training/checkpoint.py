"""Checkpoints: orbax training checkpoints and small exported model directories.

A training run directory holds `config.json` and orbax step directories (`<step>/`), each with
the full train state (params incl. normalisation, optimizer state, step, rng). An exported
model directory (what ships under assets/pretrained/) holds `config.json` and `params.npz`.
`load_checkpoint` accepts either and returns the `params` pytree that `query_sdf` takes.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import config_from_params, model_domain, with_domain
from vsm_jax.core.parts import PART_KEY, check_part
from vsm_jax.robot.description import ASSETS, SCENES, Robot, load_robot

PRETRAINED = Path(__file__).resolve().parents[2] / "assets" / "pretrained"
DEFAULT_ROBOT = "widowx200"  # checkpoints that record no robot were all trained on it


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


@contextlib.contextmanager
def writing(path: str | os.PathLike):
    """Re-raises an OSError of the block (a full disk, a lost permission) naming `path`, so
    the user learns where the write failed."""
    try:
        yield
    except OSError as e:
        if e.filename is not None or str(path) in str(e):
            raise
        code = e.errno if e.errno is not None else errno.EIO
        raise OSError(code, f"cannot write {path}: {e.strerror or e}") from e


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    path = Path(path)
    with writing(path):
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(obj, f, indent=2)
            os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide a run's files from its group
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise


def read_json(path: str | os.PathLike) -> dict:
    """A JSON file's object; ValueError naming the file when it is not valid JSON."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e}); restore or remove it") from e
    except UnicodeDecodeError as e:
        raise ValueError(f"{path} is not a text (JSON) file ({e})") from e
    if not isinstance(obj, dict):
        raise ValueError(f"{path} holds a JSON {type(obj).__name__}, not an object")
    return obj


def read_json_list(path: str | os.PathLike) -> list:
    """A JSON file's list (a run's history); ValueError naming the file when it is not."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is not valid JSON ({e}); restore or remove it") from e
    if not isinstance(obj, list):
        raise ValueError(f"{path} holds a JSON {type(obj).__name__}, not a list")
    return obj


def export_model(params: dict, out_dir: str | os.PathLike, config: dict | None = None) -> Path:
    """Writes params (weights + normalisation) as params.npz beside config.json, atomically."""
    out = Path(out_dir)
    with writing(out):
        out.mkdir(parents=True, exist_ok=True)
    flat = _flatten(jax.device_get(params))
    path = out / "params.npz"
    with writing(path):
        fd, tmp = tempfile.mkstemp(dir=out, prefix="params.", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, **flat)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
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


def step_dirs(run_dir: str | os.PathLike) -> list[Path]:
    """The run's step directories, oldest first."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    steps = [p for p in run_dir.iterdir() if p.is_dir() and p.name.isdigit()]
    return sorted(steps, key=lambda p: int(p.name))


def latest_step_dir(run_dir: Path) -> Path | None:
    steps = step_dirs(run_dir)
    return steps[-1] if steps else None


# What a training run writes into its directory (and what --overwrite removes).
RUN_FILES = (
    "config.json",
    "history.json",
    "model",
    "learning_curve.png",
    "heldout_metrics.json",
    "eval",
)


def run_contents(run_dir: str | os.PathLike) -> list[Path]:
    """The entries of `run_dir` a training run wrote (steps, partial steps, model, logs)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    out = step_dirs(run_dir) + sorted(run_dir.glob(".*.partial"))
    return out + [run_dir / n for n in RUN_FILES if (run_dir / n).exists()]


def clear_run(run_dir: str | os.PathLike) -> None:
    """Removes an existing run's entries (only those a run writes; the lock file stays)."""
    for p in run_contents(run_dir):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def describe_run(run_dir: str | os.PathLike) -> str:
    steps = [int(p.name) for p in step_dirs(run_dir)]
    parts = [f"steps {', '.join(map(str, steps))}"] if steps else []
    parts += [n for n in ("model", "config.json") if (Path(run_dir) / n).exists()]
    return ", ".join(parts) or "files of a run"


def _model_step(model_dir: Path) -> int | None:
    try:
        step = json.loads((model_dir / "config.json").read_text()).get("step")
    except (OSError, ValueError, AttributeError):
        return None
    return int(step) if isinstance(step, int) else None


def load_checkpoint(path: str | os.PathLike) -> dict:
    """params pytree from an exported model dir, a training run dir or one step dir of a run.
    A run dir gives the run's final model: its exported `model/` when that is the latest
    step's, else the latest step. Raises FileNotFoundError / ValueError naming the problem."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_file() and path.suffix == ".npz":
        return _load_npz(path)
    if (path / "params.npz").is_file():
        return _with_config_domain(_load_npz(path / "params.npz"), path / "config.json")
    if path.is_dir() and not path.name.isdigit():
        last = latest_step_dir(path)
        model = path / "model"
        if (model / "params.npz").is_file() and (
            last is None or _model_step(model) == int(last.name)
        ):
            return load_checkpoint(model)
        if last is None:
            raise FileNotFoundError(f"{path} holds no params.npz and no checkpoint steps")
        return restore_state(last)["params"]
    return restore_state(path)["params"]


def _with_config_domain(params: dict, config_path: Path, robot: str | None = None) -> dict:
    """params of an exported model without a stored domain (older exports, the shipped
    model) get it from the config.json beside them: the scene box, and the joint limits it
    records or, failing that, those of its robot (`robot`: a scene name to load instead)."""
    if model_domain(params) is not None or not config_path.is_file():
        return params
    cfg = read_json(config_path)
    box = cfg.get("scene_box")
    if isinstance(box, dict):
        box = (box["min"], box["max"])
    lim = cfg.get("joint_limits")
    if lim is not None:
        lower, upper = lim["lower"], lim["upper"]
    else:
        try:
            rob = checkpoint_robot(cfg, robot, f"the model in {config_path.parent}")
        except (FileNotFoundError, ValueError, KeyError):
            return params  # the robot is not here: no joint box to check against
        lower, upper = rob.lower, rob.upper
    if box is None:
        return params
    return with_domain(params, box, lower, upper)


def checkpoint_config(path: str | os.PathLike) -> dict:
    """The training config recorded with a checkpoint: config.json in an exported model or
    run directory, or in the run directory above a step directory or a params file; {} when
    there is none; ValueError naming the file when it is not a JSON object."""
    p = Path(path)
    for d in ([p] if p.is_dir() else []) + [p.parent]:
        if (d / "config.json").is_file():
            return read_json(d / "config.json")
    return {}


def robot_file(path: str, where: str = "the checkpoint") -> str:
    """A recorded robot file, here: a shipped scene's name as it is; the file where it was
    recorded; else the same file of this checkout's assets/ (configs record absolute paths
    of the checkout they were made in). A file that is not here is a FileNotFoundError
    telling the user to pass --robot."""
    if str(path) in SCENES:
        return str(path)
    p = Path(str(path))
    if p.is_file():
        return str(p)
    if "assets" in p.parts:
        last = len(p.parts) - 1 - p.parts[::-1].index("assets")
        local = ASSETS.joinpath(*p.parts[last + 1 :])
        if local.is_file():
            return str(local)
    raise FileNotFoundError(
        f"{where} was trained on robot {str(path)!r}, which is not here: pass --robot FILE"
    )


_RECORD_KEYS = {
    "file": "path",
    "joint_names": "joints",
    "ee_site": "ee",
    "travelling_from": "travelling",
}


def checkpoint_robot(
    config: dict | None, override: str | None = None, where: str = "the checkpoint"
) -> Robot:
    """The robot a checkpoint was trained on, from its config: the recorded robot (its file,
    joints, end effector, travelling links, scene box, cameras), or for a config that records
    only a file or scene name, that file with the recorded joint names; the WidowX for
    configs that record no robot (older checkpoints, the shipped model). `override` (a scene
    name or an MJCF/URDF path) replaces the file; the recorded joint names still choose its
    moved joints where it has them, else it moves its own."""
    config = config or {}
    rec = config.get("robot")
    if isinstance(rec, dict):  # older records use load_robot's older argument names
        rec = {_RECORD_KEYS.get(k, k): v for k, v in rec.items()}
        rec.setdefault("joints", config.get("joint_names"))
        names = rec["joints"]
    else:
        names = config.get("joint_names")
    names = tuple(names) if names else None
    if override is not None:
        if names:
            try:
                return load_robot(override, joints=names)
            except ValueError:
                pass  # another robot's joints: its own (the model's joint count is checked)
        return load_robot(override)
    if isinstance(rec, dict):
        if not rec.get("path"):
            raise ValueError(f"{where} records a robot without a file (keys {sorted(rec)})")
        return load_robot({**rec, "path": robot_file(rec["path"], where)})
    return load_robot(robot_file(rec, where) if rec else DEFAULT_ROBOT, joints=names)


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


def restore_latest_valid(run_dir: Path, target=None, log=print) -> tuple[dict, Path] | None:
    """(state, step dir) of the newest step of a run that restores; a corrupt or incomplete
    newer step is skipped, saying so. None when no step restores."""
    for step_dir in reversed(step_dirs(run_dir)):
        try:
            return restore_state(step_dir, target), step_dir
        except (ValueError, FileNotFoundError) as e:
            log(
                f"checkpoint step {step_dir.name} is unusable ({str(e).splitlines()[0][:200]}); "
                "trying the one before"
            )
    return None


def save_state(run_dir: Path, step: int, state: dict, keep: int = 3) -> Path:
    """Writes the train state as step dir `<run_dir>/<step>` atomically (orbax writes into a
    temporary dir and renames it when complete). The step written always stays: steps after
    it (a continuation this run abandoned, e.g. a corrupt step resumed before) are removed,
    then all but the newest `keep`."""
    import orbax.checkpoint as ocp  # heavy import, only where steps are written or read

    run_dir = Path(run_dir).absolute()
    final = run_dir / str(step)
    tmp = run_dir / f".{step}.partial"
    with writing(tmp):
        if tmp.exists():
            _rmtree(tmp)
        ckptr = ocp.StandardCheckpointer()
        ckptr.save(tmp / "state", state)
        ckptr.wait_until_finished()
    with writing(final):
        if final.exists():
            _rmtree(final)
        os.replace(tmp, final)
    steps = step_dirs(run_dir)
    for p in steps:
        if int(p.name) > step:
            _rmtree(p)
    older = [p for p in steps if int(p.name) <= step]
    for old in older[:-keep]:
        _rmtree(old)
    return final


def _rmtree(p: Path) -> None:
    shutil.rmtree(p, ignore_errors=True)


def load_pretrained(robot: str = "widowx200") -> dict:
    """The shipped self-model of `robot`, with its domain (scene box, joint limits)."""
    path = PRETRAINED / robot
    if not (path / "params.npz").is_file():
        raise FileNotFoundError(
            f"no pretrained self-model shipped for {robot!r} (looked in {path})"
        )
    return _with_config_domain(_load_npz(path / "params.npz"), path / "config.json", robot)
