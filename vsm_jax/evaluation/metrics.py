"""Accuracy of a self-model: Chamfer-L1 as the paper defines it, per-link SDF errors with a
wrong-pose control, and the nearest-neighbour / random baselines.

All distances are metres. Ground truth is the simulator's exact geometry
(`robot.sample_surface`, `robot.gt_sdf_numpy`) or the dataset's fused point clouds.

Floor choice: the base's bottom face lies on the floor (z = 0); no camera sees it and the
grid starts at z = 0, so points with z < `floor_z` (1 mm) are dropped from BOTH sides of
every Chamfer distance. `floor_z=None` keeps them.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from vsm_jax.data.pipeline import make_split, pose_qpos
from vsm_jax.evaluation import mesh as mesh_mod
from vsm_jax.robot.description import check_qpos, sample_qpos, sample_surface

FLOOR_Z = 1e-3  # metres
N_SAMPLES = 100_000  # the paper's surface samples per mesh
_CHUNK = 1 << 14  # points per field call in the SDF metrics (one compiled shape)


def _check_cloud(p, name: str) -> np.ndarray:
    p = np.asarray(p, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must be a point cloud of shape (n, 3) in metres; got {p.shape}")
    if len(p) == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or infinite coordinates")
    return p


def above_floor(points, floor_z: float | None = FLOOR_Z, box=None) -> np.ndarray:
    """Boolean mask of points kept for Chamfer: z >= floor_z (all when None) and, with `box`,
    inside the scene box — the model's domain, the only space the cameras' clouds cover (a
    random pose can reach past the box's sides)."""
    points = np.asarray(points)
    keep = np.ones(len(points), bool) if floor_z is None else points[:, 2] >= floor_z
    if box is not None:
        lo, hi = (np.asarray(b, np.float32) for b in box)
        keep &= np.all((points >= lo) & (points <= hi), axis=1)
    return keep


def _tree(p) -> cKDTree:
    # Unbalanced trees answer far-away queries (the random baseline) ~3x faster.
    return cKDTree(p, balanced_tree=False, compact_nodes=False)


def _result(acc, comp) -> dict:
    return {
        "chamfer": float(0.5 * (acc + comp)),
        "accuracy": float(acc),
        "completeness": float(comp),
    }


_NAN = {"chamfer": float("nan"), "accuracy": float("nan"), "completeness": float("nan")}


def chamfer_l1(pred, gt) -> dict:
    """Chamfer-L1 = ½(accuracy + completeness), as in the paper's code: accuracy is the mean
    distance from predicted points to their nearest ground-truth point, completeness the
    reverse. Returns {"chamfer", "accuracy", "completeness"} in metres."""
    pred, gt = _check_cloud(pred, "pred"), _check_cloud(gt, "gt")
    acc = _tree(gt).query(pred, workers=-1)[0].mean()
    comp = _tree(pred).query(gt, workers=-1)[0].mean()
    return _result(acc, comp)


def travelling_chamfer(
    pred, gt, gt_body, bodies, gt_tree: cKDTree | None = None
) -> tuple[dict, dict]:
    """(whole-body, travelling-links) Chamfer-L1. For the travelling links each predicted
    point is assigned to the link of its nearest ground-truth point, and only points of
    `bodies` count on both sides. One query pred→gt serves both (a point assigned to a
    travelling link has its nearest travelling point at the same distance)."""
    pred, gt = _check_cloud(pred, "pred"), _check_cloud(gt, "gt")
    gt_body = np.asarray(gt_body)
    if gt_body.shape != (len(gt),):
        raise ValueError(f"gt_body must have shape ({len(gt)},); got {gt_body.shape}")
    d_pg, nearest = (gt_tree or _tree(gt)).query(pred, workers=-1)
    pred_tree = _tree(pred)
    whole = _result(d_pg.mean(), pred_tree.query(gt, workers=-1)[0].mean())
    p_sel = np.isin(gt_body[nearest], bodies)
    g_sel = np.isin(gt_body, bodies)
    if not g_sel.any():
        return whole, dict(_NAN)
    if not p_sel.any():
        # Nothing predicted near the travelling links: accuracy is undefined; completeness
        # to the whole prediction (a lower bound) stands for the Chamfer, not NaN.
        comp = pred_tree.query(gt[g_sel], workers=-1)[0].mean()
        return whole, {
            "chamfer": float(comp),
            "accuracy": float("nan"),
            "completeness": float(comp),
        }
    comp = _tree(pred[p_sel]).query(gt[g_sel], workers=-1)[0].mean()
    return whole, _result(d_pg[p_sel].mean(), comp)


def sample_gt_surface(
    robot,
    q,
    n: int = N_SAMPLES,
    seed: int = 0,
    floor_z: float | None = FLOOR_Z,
    box=None,
    _depth: int = 0,
):
    """n points on the exact posed robot surface above the floor (and inside `box`), and
    their body ids (fewer if almost none of the body is inside)."""

    pts, body = sample_surface(robot, q, int(n * 1.15) + 16, seed=seed)
    keep = above_floor(pts, floor_z, box)
    pts, body = pts[keep], body[keep]
    if len(pts) < n and _depth < 4 and keep.mean() > 0.02:
        more, mb = sample_gt_surface(robot, q, n - len(pts), seed + 7919, floor_z, box, _depth + 1)
        pts, body = np.concatenate([pts, more]), np.concatenate([body, mb])
    return pts[:n], body[:n]


def mesh_samples(
    mesh, n: int = N_SAMPLES, seed: int = 0, floor_z: float | None = FLOOR_Z, box=None
) -> np.ndarray:
    """n points on a mesh above the floor (uniform by area)."""
    rng = np.random.default_rng(seed)
    out, have = [], 0
    for _ in range(20):
        p = mesh_mod.sample_mesh(mesh, int((n - have) * 1.1) + 16, rng)
        p = p[above_floor(p, floor_z, box)]
        out.append(p)
        have += len(p)
        if have >= n:
            break
    p = np.concatenate(out)
    if len(p) < n:
        raise ValueError("the mesh lies (almost) entirely below the floor cut")
    return p[:n]


def travelling_bodies(robot) -> np.ndarray:
    """Body ids of the links that travel (the elbow's body and below)."""
    return np.unique(robot.geom_body[robot.travelling])


def off_surface_points(
    robot, q, surf, surf_body, n: int, seed: int = 0, lo: float = 0.01, hi: float = 0.10
):
    """Points whose exact distance to the posed robot is in [lo, hi] metres (outside: inside,
    the union-of-primitives SDF is only a bound), each with the link of its nearest surface
    sample. Surface samples plus random offsets of length U(lo, 1.2·hi) in random directions;
    those out of range are dropped. Returns (points, exact sdf, body)."""
    rng = np.random.default_rng(seed)
    tree = cKDTree(surf)
    pts, dist, body, have = [], [], [], 0
    for _ in range(20):
        m = 3 * (n - have) + 64
        base = surf[rng.integers(0, len(surf), m)]
        d = rng.normal(size=(m, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        x = (base + d * rng.uniform(lo, 1.2 * hi, (m, 1))).astype(np.float32)
        s = mesh_mod._eval_points(mesh_mod.gt_field(robot, q), x, _CHUNK)  # one compiled shape
        keep = (s >= lo) & (s <= hi)
        pts.append(x[keep])
        dist.append(s[keep])
        body.append(surf_body[tree.query(x[keep], workers=-1)[1]])
        have += int(keep.sum())
        if have >= n:
            break
    return np.concatenate(pts)[:n], np.concatenate(dist)[:n], np.concatenate(body)[:n]


def per_link_sdf(
    field_fn,
    robot,
    q,
    q_wrong,
    n_surface: int = 20_000,
    n_off: int = 20_000,
    seed: int = 0,
    scene_box=None,
) -> dict:
    """Per link: median |SDF| at true surface points and median |error| against the exact SDF
    at points 1–10 cm away, for the model at the true pose and (control) at a wrong pose.
    `field_fn(q) -> mesh.Field`. A field that ignores the pose or is flat near zero scores
    the same on both; a good model is several times better at the true pose.
    Only points inside `scene_box` count (default: the paper's box): that is the model's
    domain, and a random pose can put links under the floor, where no camera sees them."""
    surf, sb = sample_gt_surface(robot, q, n_surface, seed=seed, floor_z=None)
    off, off_d, ob = off_surface_points(robot, q, surf, sb, n_off, seed=seed + 1)
    lo, hi = (np.asarray(b, np.float32) for b in (scene_box or mesh_mod.PAPER_SCENE_BOX))
    lo = lo + np.float32([0, 0, FLOOR_Z or 0.0])
    ins, ino = (np.all((p >= lo) & (p <= hi), axis=1) for p in (surf, off))
    surf, sb, off, off_d, ob = surf[ins], sb[ins], off[ino], off_d[ino], ob[ino]
    chunk = _CHUNK
    right, wrong = field_fn(q), field_fn(q_wrong)
    s_r, s_w = (np.abs(mesh_mod._eval_points(f, surf, chunk)) for f in (right, wrong))
    e_r, e_w = (np.abs(mesh_mod._eval_points(f, off, chunk) - off_d) for f in (right, wrong))
    trav = set(travelling_bodies(robot).tolist())
    out: dict = {"links": {}}

    def summary(sel_s, sel_o):
        return {
            "surface_abs_sdf": float(np.median(s_r[sel_s])) if sel_s.any() else float("nan"),
            "surface_abs_sdf_wrong_pose": float(np.median(s_w[sel_s]))
            if sel_s.any()
            else float("nan"),
            "off_surface_abs_err": float(np.median(e_r[sel_o])) if sel_o.any() else float("nan"),
            "off_surface_abs_err_wrong_pose": float(np.median(e_w[sel_o]))
            if sel_o.any()
            else float("nan"),
            "n_surface": int(sel_s.sum()),
            "n_off_surface": int(sel_o.sum()),
        }

    for b in np.unique(sb):
        out["links"][robot.body_name(b)] = {
            "travelling": int(b) in trav,
            **summary(sb == b, ob == b),
        }
    tb = np.array(sorted(trav))
    out["travelling"] = summary(np.isin(sb, tb), np.isin(ob, tb))
    out["all"] = summary(np.ones(len(sb), bool), np.ones(len(ob), bool))
    return out


# --------------------------------------------------------------------------- baselines


def nearest_pose(train_qpos, q) -> int:
    """Index of the training pose closest to q in joint space (L2)."""
    train_qpos = np.asarray(train_qpos)
    q = np.asarray(q)
    if train_qpos.ndim != 2 or q.shape != train_qpos.shape[1:]:
        raise ValueError(
            f"train_qpos (N, J) and q (J,) expected; got {train_qpos.shape}, {q.shape}"
        )
    return int(np.argmin(np.sum((train_qpos - q) ** 2, axis=1)))


def baseline_indices(
    train_idx, train_qpos, test_qpos, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """For each test pose: the dataset index of its nearest training pose and of a random one."""
    train_idx = np.asarray(train_idx)
    train_qpos = np.asarray(train_qpos)
    if len(train_idx) != len(train_qpos) or len(train_idx) == 0:
        raise ValueError("train_idx and train_qpos must be non-empty and of equal length")
    nn = np.array([train_idx[nearest_pose(train_qpos, q)] for q in np.asarray(test_qpos)])
    rnd = np.random.default_rng(seed).choice(train_idx, size=len(nn))
    return nn, rnd


# --------------------------------------------------------------------------- evaluation


def split_indices(dataset, name: str) -> np.ndarray:
    """Row indices (into dataset.qpos) of a split ("train", "val", "test"), from
    `dataset.split` or `dataset.meta["split"]`. Splits name pose ids; where the dataset
    holds `index` (the pose id of each loaded row) they are mapped to rows."""
    split = getattr(dataset, "split", None)
    if not isinstance(split, dict):
        meta = getattr(dataset, "meta", None) or {}
        split = meta.get("split") if isinstance(meta, dict) else None
    if not isinstance(split, dict) or name not in split:
        raise ValueError(
            f"dataset has no {name!r} split (dataset.split or meta['split'] with train/val/test ids)"
        )
    ids = np.asarray(split[name], np.int64)
    index = getattr(dataset, "index", None)
    if index is None:
        return ids
    index = np.asarray(index)
    rows = np.searchsorted(index, ids)
    ok = (rows < len(index)) & (index[np.minimum(rows, len(index) - 1)] == ids)
    return rows[ok]


def dataset_scene_box(dataset):
    """The dataset's scene box ((x,y,z)_min, (x,y,z)_max), or the paper's."""
    box = getattr(dataset, "scene_box", None)
    if box is None:
        meta = getattr(dataset, "meta", None) or {}
        box = meta.get("scene_box") if isinstance(meta, dict) else None
    if isinstance(box, dict):
        box = (box["min"], box["max"])
    return mesh_mod.PAPER_SCENE_BOX if box is None else tuple(tuple(map(float, b)) for b in box)


def _cloud(dataset, i) -> np.ndarray | None:
    pts = getattr(dataset, "points", None)
    if pts is None:
        return None
    p = np.asarray(pts[i], np.float32).reshape(-1, 3)
    return p[np.all(np.isfinite(p), axis=1)]  # shards may pad clouds with NaN


def _stats(values) -> dict:
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    if len(v) == 0:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(len(v))}


def evaluate_field(
    field_fn,
    dataset,
    robot,
    resolution: int = 256,
    n_poses: int | None = None,
    n_samples: int = N_SAMPLES,
    n_sdf_poses: int | None = None,
    scene_box=None,
    seed: int = 0,
    floor_z: float | None = FLOOR_Z,
    min_component: float = 1.0,
    log=None,
) -> dict:
    """The paper's evaluation of `field_fn(q) -> mesh.Field` on the test split: Chamfer-L1 of
    its mesh against the exact surface (and the fused cloud where the dataset has one),
    travelling-links Chamfer, per-link SDF metrics with a wrong-pose control (on the first
    `n_sdf_poses` poses), and the same Chamfers for the nearest-neighbour and random
    baselines. Returns a JSON-ready dict (metres)."""

    qpos = check_qpos(robot, np.asarray(dataset.qpos, np.float32), "dataset.qpos")
    train, test = split_indices(dataset, "train"), split_indices(dataset, "test")
    if len(test) == 0:
        raise ValueError("the test split is empty")
    test = test[: n_poses or len(test)]
    n_sdf = len(test) if n_sdf_poses is None else min(n_sdf_poses, len(test))
    if scene_box is None:
        scene_box = dataset_scene_box(dataset)
    nn, rnd = baseline_indices(train, qpos[train], qpos[test], seed)
    trav = travelling_bodies(robot)
    rng = np.random.default_rng(seed + 1)
    rows, link_rows = [], []
    for k, i in enumerate(test):
        q = qpos[i]
        tm: dict = {}
        m = mesh_mod.extract_mesh(
            field_fn(q), scene_box, resolution, min_component=min_component, timings=tm
        )
        row: dict = {
            "index": int(i),
            "qpos": q.tolist(),
            "nn_index": int(nn[k]),
            "random_index": int(rnd[k]),
            "mesh_faces": int(len(m.faces)),
            "mesh_seconds": tm["total"],
        }
        gt, gb = sample_gt_surface(
            robot, q, n_samples, seed=seed + int(i), floor_z=floor_z, box=scene_box
        )
        gt_tree = _tree(gt)
        cloud = _cloud(dataset, i)
        if cloud is not None:
            cloud = cloud[above_floor(cloud, floor_z)]
            cloud_tree = _tree(cloud)
        cands = {"ours": None, "nearest": nn[k], "random": rnd[k]}
        for name, j in cands.items():
            if j is None:
                if len(m.faces) == 0:
                    row[name] = {"exact": None, "travelling": None}
                    continue
                pred = mesh_samples(
                    m, n_samples, seed=seed + int(i), floor_z=floor_z, box=scene_box
                )
            else:
                pred = sample_gt_surface(
                    robot,
                    qpos[j],
                    n_samples,
                    seed=seed + int(j) + 1,
                    floor_z=floor_z,
                    box=scene_box,
                )[0]
            whole, travel = travelling_chamfer(pred, gt, gb, trav, gt_tree)
            row[name] = {"exact": whole, "travelling": travel}
            if cloud is not None:
                other = pred if j is None else _cloud(dataset, j)
                other = other[above_floor(other, floor_z)]
                acc = cloud_tree.query(other, workers=-1)[0].mean()
                row[name]["cloud"] = _result(acc, _tree(other).query(cloud, workers=-1)[0].mean())
        if k < n_sdf:
            wrong = qpos[test[(k + 1) % len(test)]] if len(test) > 1 else qpos[rng.choice(train)]
            link_rows.append(
                per_link_sdf(field_fn, robot, q, wrong, seed=seed + int(i), scene_box=scene_box)
            )
        rows.append(row)
        if log:
            o = row["ours"]["exact"]
            log(
                f"pose {k + 1}/{len(test)} (#{i}): chamfer ours "
                f"{o['chamfer'] * 1e3 if o else float('nan'):.2f} mm, nearest "
                f"{row['nearest']['exact']['chamfer'] * 1e3:.2f} mm, random "
                f"{row['random']['exact']['chamfer'] * 1e3:.2f} mm ({tm['total']:.2f} s mesh)"
            )
    return {
        "resolution": resolution,
        "n_samples": n_samples,
        "floor_z": floor_z,
        "min_component": min_component,
        "scene_box": [list(map(float, b)) for b in scene_box],
        "test_indices": test.tolist(),
        "summary": summarize(rows, link_rows),
        "per_pose": rows,
        "per_link_per_pose": link_rows,
    }


def summarize(rows: list, link_rows: list) -> dict:
    """Mean and median over poses of every Chamfer, and of every per-link median."""
    out: dict = {}
    for name in ("ours", "nearest", "random"):
        out[name] = {}
        for kind in ("exact", "travelling", "cloud"):
            vals = [r[name][kind]["chamfer"] for r in rows if (r[name].get(kind) or None)]
            if vals:
                out[name][kind] = _stats(vals)
    sdf: dict = {}
    for lr in link_rows:
        groups = {"all": lr["all"], "travelling": lr["travelling"], **lr["links"]}
        for g, d in groups.items():
            for key, v in d.items():
                if key.startswith(("surface", "off")):
                    sdf.setdefault(g, {}).setdefault(key, []).append(v)
    out["sdf"] = {g: {k: _stats(v)["median"] for k, v in d.items()} for g, d in sdf.items()}
    return out


def evaluate_checkpoint(params, dataset, robot, matmul_dtype: str = "float32", **kw) -> dict:
    """`evaluate_field` for a self-model's params (what `load_checkpoint` returns)."""
    return evaluate_field(
        lambda q: mesh_mod.model_field(params, q, matmul_dtype), dataset, robot, **kw
    )


def evaluate_gt(dataset, robot, **kw) -> dict:
    """The exact SDF through the same pipeline: the oracle (Chamfer ≈ 0 up to the grid)."""
    return evaluate_field(lambda q: mesh_mod.gt_field(robot, q), dataset, robot, **kw)


def poses_only_dataset(robot, num_poses: int, seed: int):
    """The joint angles and split of a collected dataset, rebuilt from its seed alone (pose i
    depends only on (seed, i)): exact-geometry evaluation of a model whose data is not on disk."""
    from types import SimpleNamespace

    split = make_split(num_poses, seed)
    q = pose_qpos(robot, seed, np.arange(num_poses))
    return SimpleNamespace(
        qpos=q, points=None, meta={"split": split}, split=split, index=np.arange(num_poses)
    )


def synthetic_dataset(robot, n_train: int = 9000, n_test: int = 50, seed: int = 0):
    """Poses only (no fused clouds), split train/test: for evaluating against the exact
    geometry when no dataset is on disk."""
    from types import SimpleNamespace

    q = sample_qpos(robot, n_train + n_test, seed)
    split = {
        "train": list(range(n_train)),
        "val": [],
        "test": list(range(n_train, n_train + n_test)),
    }
    return SimpleNamespace(qpos=q, points=None, meta={"split": split}, split=split)
