"""The scene box: the axis-aligned region (metres, robot base frame) that observations are
clipped to and that the network's input normalisation maps to [-1, 1].

One representation everywhere: `SceneBox(lo, hi)`, a named tuple, so `lo, hi = box` and
`box[0]` keep working where a pair of corners was expected. On disk (meta.json, checkpoints)
it is `{"min": [x, y, z], "max": [x, y, z]}`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class SceneBox(NamedTuple):
    lo: tuple[float, float, float]  # (x, y, z) minimum corner, metres
    hi: tuple[float, float, float]  # (x, y, z) maximum corner, metres

    @staticmethod
    def of(box) -> SceneBox:
        """A SceneBox from a SceneBox, a pair of corners, {"min", "max"} or six numbers
        (x0, y0, z0, x1, y1, z1); a ValueError names what is wrong."""
        if isinstance(box, dict):
            if "min" not in box or "max" not in box:
                raise ValueError(f"scene box needs 'min' and 'max'; got keys {sorted(box)}")
            box = (box["min"], box["max"])
        if isinstance(box, str):
            try:
                box = [float(v) for v in box.replace(",", " ").split()]
            except ValueError as e:
                raise ValueError(
                    f"scene box {box!r}: expected six numbers x0,y0,z0,x1,y1,z1"
                ) from e
        try:
            a = np.asarray(box, np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            raise ValueError(f"scene box {box!r} is not numeric") from e
        if a.shape != (6,) or not np.all(np.isfinite(a)):
            raise ValueError(f"scene box must be two finite (x, y, z) corners; got {box!r}")
        lo, hi = tuple(float(v) for v in a[:3]), tuple(float(v) for v in a[3:])
        if not all(h > l for l, h in zip(lo, hi)):
            raise ValueError(f"empty scene box {lo} .. {hi}: every max must exceed its min")
        return SceneBox(lo, hi)

    def to_dict(self) -> dict:
        return {"min": [float(v) for v in self.lo], "max": [float(v) for v in self.hi]}

    @property
    def size(self) -> np.ndarray:
        return np.asarray(self.hi, np.float64) - np.asarray(self.lo, np.float64)

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.hi, np.float64) + np.asarray(self.lo, np.float64)) / 2

    @property
    def longest_side(self) -> float:
        return float(self.size.max())

    def contains(self, points) -> np.ndarray:
        """Boolean mask (...,) of points (..., 3) inside the box (faces included)."""
        p = np.asarray(points)
        return np.all((p >= np.asarray(self.lo)) & (p <= np.asarray(self.hi)), axis=-1)


# The paper's scene box (metres): x, y in +-0.45, z in 0..0.84 (the original code's clip box).
PAPER_SCENE_BOX = SceneBox((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84))
