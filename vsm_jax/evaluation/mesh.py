"""Meshes from signed distance fields: grid evaluation, marching cubes, export.

A *field* is a jitted function on a chunk of points, `fn(points f32[n,3], *ctx) -> f32[n]`,
plus its per-pose context `ctx` (the model's params and kinematic features, or the joint
angles for the exact field). The function is built once and reused for every pose and chunk,
so a whole evaluation compiles it once.

The grid is evaluated coarse to fine: the field at the centre of each block of B³ cells
decides whether the surface can pass through the block (a distance field cannot reach zero
within |sdf| of a point), and only blocks near the surface — the narrow band — are evaluated
at full resolution. Marching cubes runs on their bounding sub-volume, masked to those blocks.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vsm_jax.core.model import PAPER_SCENE_BOX, kinematic_features, sdf_at_points
from vsm_jax.kernels.fused import fold, fused_forward
from vsm_jax.robot import description as robot_mod

# --------------------------------------------------------------------------- fields


@dataclasses.dataclass(frozen=True)
class Field:
    """A signed distance field for one pose: `fn(points, *ctx)`, metres in and out."""

    fn: Callable[..., jax.Array]
    ctx: tuple[Any, ...] = ()

    def __call__(self, points):
        return self.fn(points, *self.ctx)


@jax.jit
def _kin(params, a):
    return kinematic_features(params, a)


@jax.jit
def _kin_bf16(params, a):
    return kinematic_features(params, a, "bfloat16")


def _model_points(params, k, pts, matmul_dtype):
    return sdf_at_points(params, pts, k, matmul_dtype)


_MODEL_FNS = {
    "float32": jax.jit(lambda p, params, k: _model_points(params, k, p, "float32")),
    "bfloat16": jax.jit(lambda p, params, k: _model_points(params, k, p, "bfloat16")),
}


@jax.jit
def _fused_points(p, folded):

    return fused_forward(folded, p[None])[0]


def model_field(params: dict, a, matmul_dtype: str = "float32") -> Field:
    """The self-model at joint angles a f32[J] (radians). The kinematic branch runs once here;
    each chunk only runs the coordinate net and the head. matmul_dtype "fused": the fused
    Pallas kernel (`vsm_jax.fused`, bf16 GEMMs; GPU only)."""
    if matmul_dtype != "fused" and matmul_dtype not in _MODEL_FNS:
        choices = sorted([*_MODEL_FNS, "fused"])
        raise ValueError(f"matmul_dtype must be one of {choices}; got {matmul_dtype!r}")
    J = params["net"]["kin_0"]["kernel"].shape[0]
    a = jnp.asarray(a, jnp.float32)
    if a.shape != (J,):
        raise ValueError(f"joint angles must have shape ({J},) radians; got {a.shape}")
    if matmul_dtype == "fused":
        if jax.default_backend() != "gpu":
            raise ValueError("matmul_dtype='fused' runs the Pallas GPU kernel; no GPU here")
        return Field(_fused_points, (fold(params, a[None]),))
    k = (_kin_bf16 if matmul_dtype == "bfloat16" else _kin)(params, a)
    return Field(_MODEL_FNS[matmul_dtype], (params, k))


_SDF_FNS: dict[int, tuple[Callable, Callable]] = {}


def sdf_field(sdf_fn: Callable, a) -> Field:
    """Any pure `sdf_fn(x f32[3], a f32[J]) -> f32[]` at joint angles a. The vmapped, jitted
    version is cached per `sdf_fn` object, so keep one `sdf_fn` for many poses."""
    key = id(sdf_fn)
    if key not in _SDF_FNS or _SDF_FNS[key][0] is not sdf_fn:
        _SDF_FNS[key] = (sdf_fn, jax.jit(jax.vmap(sdf_fn, in_axes=(0, None))))
    return Field(_SDF_FNS[key][1], (jnp.asarray(a, jnp.float32),))


def gt_field(robot, a) -> Field:
    """The exact ground-truth SDF of the posed robot (the oracle "model")."""

    q = robot_mod.check_qpos(robot, a)
    if q.ndim != 1:
        raise ValueError(f"gt_field takes one pose ({robot.num_joints},); got {q.shape}")
    # robot.py's cached jit(vmap(gt_sdf)): sharing it avoids compiling MJX kinematics twice.
    return Field(robot_mod.batched_gt_sdf(robot), (jnp.asarray(q),))


# --------------------------------------------------------------------------- grid


@dataclasses.dataclass(frozen=True)
class Grid:
    """Isotropic grid of points: point (i, j, k) is origin + spacing * (i, j, k), metres."""

    origin: tuple[float, float, float]
    spacing: float
    shape: tuple[int, int, int]

    def points(self) -> np.ndarray:
        axes = [self.origin[d] + self.spacing * np.arange(self.shape[d]) for d in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)


def make_grid(scene_box=PAPER_SCENE_BOX, resolution: int = 256) -> Grid:
    """`resolution` points along the box's longest side (the paper's 256³ grid for a near-
    cubic box); the other sides get the same spacing, so voxels are cubes."""
    lo, hi = np.asarray(scene_box[0], np.float64), np.asarray(scene_box[1], np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
        raise ValueError(
            f"scene_box must be ((x,y,z)_min, (x,y,z)_max) with max > min; got {scene_box}"
        )
    if not isinstance(resolution, int | np.integer) or resolution < 8:
        raise ValueError(f"resolution must be an integer >= 8; got {resolution!r}")
    h = float(np.max(hi - lo) / (resolution - 1))
    shape = tuple(int(np.floor((hi[d] - lo[d]) / h + 1e-6)) + 1 for d in range(3))
    return Grid(tuple(float(v) for v in lo), h, shape)


# --------------------------------------------------------------------------- evaluation


def _chunks(n: int, chunk: int):
    return [(s, min(s + chunk, n)) for s in range(0, n, chunk)]


def _eval_points(field: Field, pts: np.ndarray | jax.Array, chunk: int) -> np.ndarray:
    """Field at many points in fixed-size chunks (the last one padded: one compiled shape).
    All chunks are dispatched before any result is read, so device work overlaps the host."""
    n = len(pts)
    pad = (-n) % chunk
    pts = jnp.asarray(pts, jnp.float32)
    if pad:
        pts = jnp.concatenate([pts, jnp.broadcast_to(pts[:1], (pad, 3))])
    outs = [field(pts[s:e]) for s, e in _chunks(n + pad, chunk)]
    return np.asarray(jnp.concatenate(outs))[:n]


@jax.jit
def _block_points(blocks, offsets, origin, spacing):
    """Points of whole blocks: blocks int32[nb,3] (block index * B), offsets int32[B³,3]."""
    idx = blocks[:, None, :] + offsets[None, :, :]
    return (origin + spacing * idx.astype(jnp.float32)).reshape(-1, 3)


def evaluate_grid(
    field: Field,
    grid: Grid,
    block: int = 8,
    narrow_band: bool = True,
    band: float = 1.5,
    chunk: int = 1 << 16,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The field on the grid, f32[shape]. With `narrow_band`, only blocks whose centre value
    is within `band` × the block's half-diagonal of zero are evaluated finely (`band` > 1
    leaves a margin for a learned field that is not an exact distance); the others hold the
    centre value, whose sign is right. Returns (volume, mask of finely evaluated cells or
    None)."""
    if not narrow_band:
        return _eval_points(field, grid.points(), chunk).reshape(grid.shape), None
    B = int(block)
    if B < 2 or chunk % (B**3):
        raise ValueError(f"block must be >= 2 and chunk a multiple of block³; got {B}, {chunk}")
    nb = np.array([-(-(s - 1) // B) for s in grid.shape])  # blocks of cells per axis
    origin = np.asarray(grid.origin, np.float32)
    h = grid.spacing
    # Coarse pass: one value per block, at its centre.
    bi = np.stack(np.meshgrid(*[np.arange(n) for n in nb], indexing="ij"), -1).reshape(-1, 3)
    centres = origin + h * B * (bi + 0.5)
    coarse = _eval_points(field, centres, chunk).reshape(tuple(nb))
    half_diag = 0.5 * np.sqrt(3.0) * B * h
    active = np.abs(coarse) <= band * half_diag
    if not active.any():
        return np.broadcast_to(coarse[0, 0, 0], grid.shape).astype(np.float32).copy(), np.zeros(
            grid.shape, bool
        )
    # Cells of block b need grid points B*b .. B*(b+1): those of point-block b and the first
    # row of point-block b+1, so evaluate the point-blocks of active blocks and of their
    # positive neighbours.
    need = np.zeros(tuple(nb + 1), bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                need[dx : dx + nb[0], dy : dy + nb[1], dz : dz + nb[2]] |= active
    blocks = np.argwhere(need).astype(np.int32)
    per = B**3
    per_chunk = chunk // per
    pad = (-len(blocks)) % per_chunk
    blocks_p = np.concatenate([blocks, np.repeat(blocks[:1], pad, 0)]) * B
    off = (
        np.stack(np.meshgrid(*[np.arange(B)] * 3, indexing="ij"), -1)
        .reshape(-1, 3)
        .astype(np.int32)
    )
    off, org, sp = jnp.asarray(off), jnp.asarray(origin), jnp.float32(h)
    blocks_d = jnp.asarray(blocks_p)
    outs = [
        field(_block_points(blocks_d[s:e], off, org, sp))
        for s, e in _chunks(len(blocks_p), per_chunk)
    ]
    fine = np.asarray(jnp.concatenate(outs)).reshape(-1, B, B, B)[: len(blocks)]
    # Assemble on the host, block-major: coarse values everywhere, fine values in the band.
    vb = np.empty((*(nb + 1), B, B, B), np.float32)
    vb[...] = np.pad(coarse, ((0, 1),) * 3, mode="edge")[..., None, None, None]
    vb[blocks[:, 0], blocks[:, 1], blocks[:, 2]] = fine
    vol = vb.transpose(0, 3, 1, 4, 2, 5).reshape(tuple(int(n) * B for n in nb + 1))
    mask = np.repeat(np.repeat(np.repeat(active, B, 0), B, 1), B, 2)
    sx, sy, sz = grid.shape
    mask = np.pad(mask, [(0, max(0, s - m)) for s, m in zip(grid.shape, mask.shape)])
    return np.ascontiguousarray(vol[:sx, :sy, :sz], np.float32), mask[:sx, :sy, :sz]


# --------------------------------------------------------------------------- marching cubes


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A triangle mesh in metres (robot base frame); faces wound with outward normals."""

    vertices: np.ndarray  # f32 (V, 3)
    faces: np.ndarray  # int32 (F, 3)

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def area(self) -> float:
        t = self.vertices[self.faces]
        return float(
            0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
        )


def marching_cubes(
    volume: np.ndarray, grid: Grid, mask: np.ndarray | None = None, level: float = 0.0
) -> Mesh:
    """Zero level set of a volume (negative inside) as a mesh in metres. Only the bounding
    sub-volume of `mask` is marched (marching cubes costs time per cell, not per face)."""
    from skimage import measure

    volume = np.require(volume, np.float32, ["C", "W"])  # skimage wants a writable buffer
    if volume.shape != tuple(grid.shape):
        raise ValueError(f"volume shape {volume.shape} does not match grid {grid.shape}")
    lo = np.zeros(3, int)
    if mask is not None:
        nz = [np.nonzero(mask.any(axis=tuple(a for a in range(3) if a != d)))[0] for d in range(3)]
        if any(len(n) == 0 for n in nz):
            return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))
        lo = np.array([n[0] for n in nz])
        hi = np.array([min(n[-1] + 2, s) for n, s in zip(nz, volume.shape)])  # +1 cell's far corner
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        volume, mask = np.ascontiguousarray(volume[sl]), np.ascontiguousarray(mask[sl])
    if volume.min() > level or volume.max() < level or min(volume.shape) < 2:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))
    # skimage's default 'descent' winding gives outward normals for values growing outward.
    verts, faces, _, _ = measure.marching_cubes(volume, level, mask=mask, allow_degenerate=False)
    verts = (verts + lo) * grid.spacing + np.asarray(grid.origin)
    return Mesh(verts.astype(np.float32), faces.astype(np.int32))


def largest_component(mesh: Mesh, min_fraction: float = 1.0) -> Mesh:
    """The connected component with the most faces (the paper keeps the largest one: it
    drops floating blobs a learned field leaves in empty space). With `min_fraction` < 1,
    every component with at least that fraction of the largest's faces is kept: the robot's
    3 mm plates can fall between 3.5 mm grid points and cut a real part off."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    V, F = len(mesh.vertices), len(mesh.faces)
    if F == 0:
        return mesh
    # marching cubes shares vertices between faces, so vertex connectivity is face adjacency.
    f = mesh.faces
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    g = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(V, V))
    _, label = connected_components(g, directed=False)
    face_label = label[f[:, 0]]
    counts = np.bincount(face_label)
    keep_f = f[counts[face_label] >= min(min_fraction, 1.0) * counts.max()]
    used = np.unique(keep_f)
    remap = np.full(V, -1, np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(mesh.vertices[used], remap[keep_f].astype(np.int32))


def extract_mesh(
    field: Field,
    scene_box=PAPER_SCENE_BOX,
    resolution: int = 256,
    largest: bool = True,
    min_component: float = 1.0,
    narrow_band: bool = True,
    band: float = 1.5,
    chunk: int = 1 << 16,
    timings: dict | None = None,
) -> Mesh:
    """A field's zero level set as a mesh in metres: grid evaluation (coarse to fine),
    marching cubes, largest connected component (or all of at least `min_component` × its
    face count). Pass a dict as `timings` to get the
    seconds spent in each stage."""
    t0 = time.perf_counter()
    grid = make_grid(scene_box, resolution)
    vol, mask = evaluate_grid(field, grid, narrow_band=narrow_band, band=band, chunk=chunk)
    t1 = time.perf_counter()
    mesh = marching_cubes(vol, grid, mask)
    t2 = time.perf_counter()
    if largest:
        mesh = largest_component(mesh, min_component)
    t3 = time.perf_counter()
    if timings is not None:
        timings.update(field=t1 - t0, marching_cubes=t2 - t1, components=t3 - t2, total=t3 - t0)
        if mask is not None:
            timings["band_fraction"] = float(mask.mean())
    return mesh


def sample_mesh(mesh: Mesh, n: int, seed: int | np.random.Generator = 0) -> np.ndarray:
    """n points uniformly (by area) on a mesh's surface, f32 (n, 3)."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if len(mesh.faces) == 0:
        raise ValueError("cannot sample an empty mesh (the field has no zero level set in the box)")
    t = mesh.vertices[mesh.faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    if area.sum() <= 0:
        raise ValueError("cannot sample a mesh of zero area")
    f = rng.choice(len(t), size=n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    tf = t[f]
    return (
        tf[:, 0] + u[:, None] * (tf[:, 1] - tf[:, 0]) + v[:, None] * (tf[:, 2] - tf[:, 0])
    ).astype(np.float32)


def export_mesh(mesh: Mesh, path: str | Path) -> Path:
    """Writes .ply, .glb, .obj or .stl (trimesh picks the format from the suffix)."""
    path = Path(path)
    if path.suffix.lower() not in (".ply", ".glb", ".obj", ".stl"):
        raise ValueError(f"mesh path must end in .ply, .glb, .obj or .stl; got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.to_trimesh().export(path)
    return path
