"""Terrains as one tiled heightfield: columns of terrain types, rows of difficulty levels.

Frames: world, z up, metres. The heightfield is centred at the world origin; tile (row, col) has
its centre at ``tile_centers[row, col]``. Each environment starts its episode on a tile drawn by
its terrain type, so one batch mixes terrains. MJX collides spheres (the foot) with heightfields.

Types (the paper's training terrains, "Training scenarios"): ``flat``, ``slope`` (a plane inclined
along world x), ``rough_slope`` (a slope plus uniform bumps), ``stairs`` (steps along world x).
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

TERRAIN_TYPES = ("flat", "slope", "rough_slope", "stairs")


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """Terrain layout and difficulty ranges (all chosen here; 10° must be reachable).

    Attributes:
      types: terrain types present, a subset of TERRAIN_TYPES; ``("flat",)`` uses a plane.
      proportions: relative frequency of each type when episodes pick a tile.
      tile_size_m: side of one square tile [m].
      levels: difficulty levels (rows); level k uses the k-th value of each range.
      slope_deg: (min, max) incline of slope tiles [deg].
      rough_amplitude_m: (min, max) half-range of uniform bumps on rough slopes [m].
      step_height_m: (min, max) stair riser height [m].
      step_width_m: stair tread [m].
      resolution_m: heightfield grid spacing [m].
      seed: seed of the bump pattern.
    """

    types: tuple = ("flat",)
    proportions: tuple = ()
    tile_size_m: float = 6.0
    levels: int = 3
    slope_deg: tuple = (4.0, 12.0)
    rough_amplitude_m: tuple = (0.005, 0.02)
    step_height_m: tuple = (0.02, 0.06)
    step_width_m: float = 0.3
    resolution_m: float = 0.05
    seed: int = 0

    def __post_init__(self):
        bad = [t for t in self.types if t not in TERRAIN_TYPES]
        if bad or not self.types:
            raise ValueError(f"unknown terrain type(s) {bad or self.types}; choose from {TERRAIN_TYPES}")
        if self.proportions and len(self.proportions) != len(self.types):
            raise ValueError("terrain proportions must have one entry per terrain type")
        if self.proportions and (min(self.proportions) < 0 or sum(self.proportions) <= 0):
            raise ValueError("terrain proportions must be non-negative and not all zero")
        for name in ("slope_deg", "rough_amplitude_m", "step_height_m"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"terrain range {name} has min {lo} > max {hi}")
        if self.levels < 1 or self.tile_size_m <= 0 or self.resolution_m <= 0:
            raise ValueError("terrain levels, tile size and resolution must be positive")

    @property
    def is_flat(self) -> bool:
        return tuple(self.types) == ("flat",)

    @property
    def weights(self) -> np.ndarray:
        w = np.asarray(self.proportions or [1.0] * len(self.types), dtype=np.float64)
        return w / w.sum()


@dataclasses.dataclass(frozen=True)
class Heightfield:
    """A built heightfield: heights [m] on a regular grid (rows along y, columns along x)."""

    heights: np.ndarray  # (nrow, ncol), metres, min 0
    half_x: float
    half_y: float
    tile_centers: np.ndarray  # (levels, ntypes, 3): centre of each tile, z = terrain height there
    tile_types: tuple


def _level_value(rng: tuple, level: int, levels: int) -> float:
    lo, hi = rng
    return lo if levels == 1 else lo + (hi - lo) * level / (levels - 1)


def build_heightfield(cfg: TerrainConfig) -> Heightfield:
    """Generate the tiled heightfield for ``cfg`` (deterministic from ``cfg.seed``)."""
    rng = np.random.default_rng(cfg.seed)
    ntypes, levels, tile = len(cfg.types), cfg.levels, cfg.tile_size_m
    per_tile = int(round(tile / cfg.resolution_m))
    ncol, nrow = ntypes * per_tile + 1, levels * per_tile + 1
    half_x, half_y = ntypes * tile / 2.0, levels * tile / 2.0
    xs = np.linspace(-half_x, half_x, ncol)
    ys = np.linspace(-half_y, half_y, nrow)
    gx, gy = np.meshgrid(xs, ys)
    h = np.zeros((nrow, ncol))
    centers = np.zeros((levels, ntypes, 3))
    for lv in range(levels):
        for ti, kind in enumerate(cfg.types):
            cx, cy = -half_x + (ti + 0.5) * tile, -half_y + (lv + 0.5) * tile
            centers[lv, ti, :2] = (cx, cy)
            sel = (np.abs(gx - cx) <= tile / 2 + 1e-9) & (np.abs(gy - cy) <= tile / 2 + 1e-9)
            lx = gx[sel] - (cx - tile / 2)  # 0 … tile along x inside the tile
            if kind == "flat":
                z = np.zeros_like(lx)
            elif kind in ("slope", "rough_slope"):
                z = math.tan(math.radians(_level_value(cfg.slope_deg, lv, levels))) * lx
                if kind == "rough_slope":
                    amp = _level_value(cfg.rough_amplitude_m, lv, levels)
                    z = z + rng.uniform(-amp, amp, size=z.shape) + amp
            else:  # stairs rising along +x
                z = np.floor(lx / cfg.step_width_m) * _level_value(cfg.step_height_m, lv, levels)
            h[sel] = z
    h -= h.min()
    hf = Heightfield(h, half_x, half_y, centers, tuple(cfg.types))
    for lv in range(levels):
        for ti in range(ntypes):
            centers[lv, ti, 2] = float(height_at_np(hf, centers[lv, ti, :2]))
    return hf


def _bilinear(heights, half_x, half_y, xy, xp):
    nrow, ncol = heights.shape
    fx = (xy[..., 0] + half_x) / (2 * half_x) * (ncol - 1)
    fy = (xy[..., 1] + half_y) / (2 * half_y) * (nrow - 1)
    fx = xp.clip(fx, 0.0, ncol - 1.000001)
    fy = xp.clip(fy, 0.0, nrow - 1.000001)
    j0, i0 = xp.floor(fx).astype(np.int32), xp.floor(fy).astype(np.int32)
    tx, ty = fx - j0, fy - i0
    h00, h01 = heights[i0, j0], heights[i0, j0 + 1]
    h10, h11 = heights[i0 + 1, j0], heights[i0 + 1, j0 + 1]
    # MuJoCo splits each cell into two triangles along the (i0, j0)–(i0+1, j0+1) diagonal.
    lower = tx >= ty
    z_lower = h00 + tx * (h01 - h00) + ty * (h11 - h01)
    z_upper = h00 + ty * (h10 - h00) + tx * (h11 - h10)
    return xp.where(lower, z_lower, z_upper)


def height_at_np(hf: Heightfield, xy) -> np.ndarray:
    """Terrain height [m] under world points ``xy`` (..., 2), NumPy version."""
    return _bilinear(hf.heights, hf.half_x, hf.half_y, np.asarray(xy, np.float64), np)


def height_at(heights: jnp.ndarray, half_x: float, half_y: float, xy: jnp.ndarray) -> jnp.ndarray:
    """Terrain height [m] under world points ``xy`` (..., 2), jittable (triangle interpolation
    matching MuJoCo's heightfield triangulation)."""
    return _bilinear(heights, half_x, half_y, xy, jnp)
