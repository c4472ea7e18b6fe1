"""Quadruped tasks: floor + ceiling heightmaps on one fixed grid, and their difficulty.

A `TerrainTask` is a corridor `length` m long (x, the direction of travel, from 0 to `length`)
and `width` m wide (y from -width/2 to width/2). Floor and ceiling heights live on the same
`grid_shape = (nx, ny)` grid of vertices: `floor[i, j]` is the height at
x = i * length / (nx - 1), y = -width/2 + j * width / (ny - 1). The MJX scene triangulates both
maps the same way (see `gacl_jax.envs.quadruped`), so the smallest vertical floor-to-ceiling gap
anywhere in the corridor is the smallest gap at a vertex.

Valid tasks (what `make_tasks` returns and `check_heightmaps` accepts):
  floor in `floor_range`; the gap `ceiling - floor` in [min_clearance, free_gap] at every vertex
  (a gap of `free_gap` means "no obstacle"); the start area x < `start_area` flat and without
  ceiling obstacles; start = (start_x, 0, 0) as (x, y, yaw) and goal = (goal_x, 0).

Difficulty levels of `generate` (one number in [0, 1] per task; each feature scales with it):
  easiest (0.0): flat floor, no ceiling obstacles (gap = free_gap everywhere).
  middle  (0.5): ramps up to max_slope/2, bumps up to bump_height/2, roughness/2; ceiling
                 obstacles as low as free_gap - (free_gap - min_clearance)/2 (0.425 m by default:
                 the robot still passes upright).
  hardest (1.0): ramps up to max_slope, bumps up to bump_height, full roughness; beams and
                 overhangs down to min_clearance (the robot must crouch to pass).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gacl_jax import validation as v


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """The terrain grid, the generator and the difficulty measure D_loc (lengths in metres)."""

    grid_shape: tuple = (64, 32)  # (nx along travel, ny across)
    length: float = 8.0  # corridor extent in x
    width: float = 4.0  # corridor extent in y, centred on y = 0
    floor_range: tuple = (0.0, 0.5)  # floor heights are clipped to this
    min_clearance: float = 0.25  # smallest floor-to-ceiling gap: a crouching robot fits
    free_gap: float = 0.6  # gap where there is no ceiling obstacle (the largest gap)
    upright_gap: float = 0.40  # gaps below this make the robot crouch (defines `density`)
    start_area: float = 1.2  # x < start_area: flat floor, no ceiling obstacles
    blend: float = 0.4  # features fade in over [start_area, start_area + blend]
    start_x: float = 0.5
    goal_x: float = 7.5
    # generator (amplitudes at level 1; everything scales linearly with the level)
    ramp_height: float = 0.25  # ramps stay within [0, ramp_height]
    max_slope: float = 0.3  # rise over run of a ramp segment
    ramp_segment: float = 1.0  # length of one ramp segment
    num_bumps: int = 6
    bump_height: float = 0.15  # pyramid-like bumps, height in [bump_height/2, bump_height]
    bump_halfwidth: tuple = (0.2, 0.5)
    roughness: float = 0.05  # uniform vertex noise in [0, roughness]
    num_beams: int = 3  # low beams: full width, `beam_thickness` thick in x
    beam_thickness: tuple = (0.15, 0.35)
    num_overhangs: int = 2  # overhangs: `overhang_length` long, from one side, `overhang_cover` of the width
    overhang_length: tuple = (0.5, 1.5)
    overhang_cover: tuple = (0.4, 1.0)
    # D_loc = slope_weight * slope + density_weight * density
    slope_weight: float = 1.0
    density_weight: float = 1.0

    def __post_init__(self):
        g = self.grid_shape
        v.require(isinstance(g, tuple) and len(g) == 2 and all(isinstance(n, int) and n >= 2 for n in g),
                  "terrain.grid_shape", f"must be two ints >= 2, got {g!r}")
        v.positive("terrain.length", self.length)
        v.positive("terrain.width", self.width)
        for name in ("floor_range", "bump_halfwidth", "beam_thickness", "overhang_length", "overhang_cover"):
            lo_hi = getattr(self, name)
            v.require(isinstance(lo_hi, tuple) and len(lo_hi) == 2 and lo_hi[0] <= lo_hi[1], f"terrain.{name}",
                      f"must be a (low, high) pair with low <= high, got {lo_hi!r}")
        for name in ("min_clearance", "free_gap", "upright_gap", "start_area", "max_slope", "ramp_segment"):
            v.positive(f"terrain.{name}", getattr(self, name))
        for name in ("blend", "ramp_height", "bump_height", "roughness", "slope_weight", "density_weight"):
            v.non_negative(f"terrain.{name}", getattr(self, name))
        for name in ("num_bumps", "num_beams", "num_overhangs"):
            n = getattr(self, name)
            v.require(isinstance(n, int) and n >= 0, f"terrain.{name}", f"must be an int >= 0, got {n!r}")
        v.require(self.min_clearance < self.upright_gap < self.free_gap, "terrain.upright_gap",
                  "must lie strictly between terrain.min_clearance and terrain.free_gap")
        span = self.floor_range[1] - self.floor_range[0]
        v.require(self.ramp_height + self.bump_height + self.roughness <= span + 1e-9, "terrain.floor_range",
                  f"span {span} must hold ramp_height + bump_height + roughness")
        v.require(0 < self.start_x < self.start_area, "terrain.start_x", "must be in (0, terrain.start_area)")
        v.require(self.start_area + self.blend < self.goal_x < self.length, "terrain.goal_x",
                  "must be in (terrain.start_area + terrain.blend, terrain.length)")
        v.require(self.bump_halfwidth[0] > 0 and self.beam_thickness[0] > 0 and self.overhang_length[0] > 0,
                  "terrain.bump_halfwidth", "feature sizes must be > 0")
        v.require(0 < self.overhang_cover[0] and self.overhang_cover[1] <= 1, "terrain.overhang_cover",
                  "must be fractions of the width in (0, 1]")

    @property
    def spacing(self) -> tuple:
        """Grid spacing (dx, dy) in metres."""
        return self.length / (self.grid_shape[0] - 1), self.width / (self.grid_shape[1] - 1)

    @property
    def ceiling_range(self) -> tuple:
        """(lowest, highest) ceiling height any valid task can have."""
        return self.floor_range[0] + self.min_clearance, self.floor_range[1] + self.free_gap


@struct.dataclass
class TerrainTask:
    """One corridor (leading batch axes allowed on every field).

    floor:   float32 [nx, ny] floor heights (m).
    ceiling: float32 [nx, ny] ceiling heights (m), ceiling - floor in [min_clearance, free_gap].
    start:   float32 [3] (x, y, yaw) of the robot's spawn.
    goal:    float32 [2] (x, y); the episode succeeds once the base passes x = goal[0].
    """

    floor: jax.Array
    ceiling: jax.Array
    start: jax.Array
    goal: jax.Array


def grid_xy(config: TerrainConfig) -> tuple:
    """Vertex coordinates: x float32 [nx], y float32 [ny]."""
    nx, ny = config.grid_shape
    x = jnp.linspace(0.0, config.length, nx, dtype=jnp.float32)
    y = jnp.linspace(-config.width / 2, config.width / 2, ny, dtype=jnp.float32)
    return x, y


def _feature_mask(x: jax.Array, config: TerrainConfig) -> jax.Array:
    """float32 [nx]: 0 in the start area, rising linearly to 1 over `blend` metres."""
    if config.blend == 0:
        return (x >= config.start_area).astype(jnp.float32)
    return jnp.clip((x - config.start_area) / config.blend, 0.0, 1.0)


def _uniform(key: jax.Array, lows_highs: list) -> list:
    """One random draw split into arrays: `lows_highs` is [(low, high, count), ...] and each
    entry becomes float32 [count] uniform in [low, high). (One draw keeps the compiled
    program small: every separate `jax.random` call inlines its own hash.)"""
    counts = [c for _, _, c in lows_highs]
    u = jax.random.uniform(key, (sum(counts),))
    parts = jnp.split(u, np.cumsum(counts)[:-1])
    return [lo + (hi - lo) * p for (lo, hi, _), p in zip(lows_highs, parts)]


def _floor_shape(key: jax.Array, config: TerrainConfig) -> jax.Array:
    """The level-1 floor relief (without the start-area mask), float32 [nx, ny], values in
    [0, ramp_height + bump_height + roughness]."""
    nx, ny = config.grid_shape
    x, y = grid_xy(config)
    k_params, k_rough = jax.random.split(key)
    n_seg, nb = int(np.ceil(config.length / config.ramp_segment)) + 1, config.num_bumps
    slopes, bx, by, bh, bw = _uniform(k_params, [
        (-config.max_slope, config.max_slope, n_seg),
        (config.start_area, config.length, nb),
        (-config.width / 2, config.width / 2, nb),
        (0.5 * config.bump_height, config.bump_height, nb),
        (config.bump_halfwidth[0], config.bump_halfwidth[1], nb),
    ])
    # ramps: piecewise-linear profile along x, one random slope per segment, kept in [0, ramp_height]
    seg = jnp.clip(((x - config.start_area) // config.ramp_segment).astype(jnp.int32), 0, n_seg - 1)
    rise = jnp.where(x > config.start_area, slopes[seg] * config.spacing[0], 0.0)
    ramp = jnp.clip(jnp.cumsum(rise), 0.0, config.ramp_height)
    # bumps: square pyramids; overlapping bumps combine by max, so they stay below bump_height
    cheb = jnp.maximum(jnp.abs(x[None, :, None] - bx[:, None, None]), jnp.abs(y[None, None, :] - by[:, None, None]))
    pyramids = bh[:, None, None] * jnp.clip(1.0 - cheb / bw[:, None, None], 0.0, 1.0)
    bumps = jnp.max(pyramids, axis=0, initial=0.0)
    rough = jax.random.uniform(k_rough, (nx, ny), maxval=config.roughness)
    return ramp[:, None] + bumps + rough


def _obstacle_shape(key: jax.Array, config: TerrainConfig) -> jax.Array:
    """Ceiling obstacles at level 1 as a depth fraction in [0, 1], float32 [nx, ny]: the gap
    there is free_gap - depth * (free_gap - min_clearance)."""
    x, y = grid_xy(config)
    lo, hi = config.start_area + config.blend, config.length
    nb, no = config.num_beams, config.num_overhangs
    beam_x, beam_t, beam_d, oh_x, oh_l, oh_c, oh_s, oh_d = _uniform(key, [
        (lo, hi, nb), (*config.beam_thickness, nb), (0.6, 1.0, nb),
        (lo, hi, no), (*config.overhang_length, no), (*config.overhang_cover, no), (-1.0, 1.0, no), (0.6, 1.0, no),
    ])
    # beams: full width, thin in x
    beams = beam_d[:, None, None] * (jnp.abs(x[None, :, None] - beam_x[:, None, None]) <= beam_t[:, None, None] / 2)
    beams = jnp.broadcast_to(beams, (nb, *config.grid_shape))
    # overhangs: long in x, reaching in from one side (the sign of oh_s) over a share of the width
    in_x = jnp.abs(x[None, :, None] - oh_x[:, None, None]) <= oh_l[:, None, None] / 2
    from_wall = config.width / 2 - jnp.sign(oh_s)[:, None, None] * y[None, None, :]  # in [0, width]
    overhangs = oh_d[:, None, None] * (in_x & (from_wall <= oh_c[:, None, None] * config.width))
    both = jnp.concatenate([beams, overhangs], axis=0)
    return jnp.max(both, axis=0, initial=0.0)


def _start_goal(batch_shape: tuple, config: TerrainConfig) -> tuple:
    start = jnp.broadcast_to(jnp.array([config.start_x, 0.0, 0.0], jnp.float32), (*batch_shape, 3))
    goal = jnp.broadcast_to(jnp.array([config.goal_x, 0.0], jnp.float32), (*batch_shape, 2))
    return start, goal


def _generate_one(key: jax.Array, level: jax.Array, config: TerrainConfig) -> TerrainTask:
    k_floor, k_ceiling = jax.random.split(key)
    x, _ = grid_xy(config)
    mask = _feature_mask(x, config)[:, None]
    floor = config.floor_range[0] + level * mask * _floor_shape(k_floor, config)
    gap = config.free_gap - level * (config.free_gap - config.min_clearance) * mask * _obstacle_shape(k_ceiling, config)
    start, goal = _start_goal((), config)
    return TerrainTask(floor=floor.astype(jnp.float32), ceiling=(floor + gap).astype(jnp.float32),
                       start=start, goal=goal)


def generate(key: jax.Array, n: int, config: TerrainConfig = TerrainConfig(), level=None) -> TerrainTask:
    """`n` random corridors (jittable with `n` static).

    level: None (each task draws its level from U(0, 1)), a number, or float [n], in [0, 1]
    (clipped). The same key gives the same features at every level; only their amplitudes
    scale, so every task's slope grows linearly with the level and its gaps shrink.
    Returns TerrainTask with floor/ceiling float32 [n, nx, ny], start [n, 3], goal [n, 2].
    """
    k_level, k_tasks = jax.random.split(key)
    if level is None:
        level = jax.random.uniform(k_level, (n,))
    level = jnp.clip(jnp.broadcast_to(jnp.asarray(level, jnp.float32), (n,)), 0.0, 1.0)
    return jax.vmap(functools.partial(_generate_one, config=config))(jax.random.split(k_tasks, n), level)


def random_terrain(key: jax.Array, n: int, config: TerrainConfig = TerrainConfig(), coarse: tuple = (8, 4)) -> TerrainTask:
    """n task-agnostic random corridors: floor heights uniform in `floor_range` and gaps uniform
    in [min_clearance, free_gap] on a coarse (8 x 4) grid, interpolated bilinearly onto the
    task grid and made valid by `make_tasks`. The "random levels" of CLUTR's task VAE: they
    know the task format and its limits, not `generate`'s features (ramps, bumps, beams)."""
    v.positive("n", n, integer=True)
    nx, ny = config.grid_shape
    k_floor, k_gap = jax.random.split(key)
    lo, hi = config.floor_range
    floor = jax.random.uniform(k_floor, (n, *coarse), minval=lo, maxval=hi)
    gap = jax.random.uniform(k_gap, (n, *coarse), minval=config.min_clearance, maxval=config.free_gap)
    floor, gap = (jax.image.resize(x, (n, nx, ny), "linear") for x in (floor, gap))
    return make_tasks(floor, floor + gap, config)


def make_tasks(floor: jax.Array, ceiling: jax.Array, config: TerrainConfig = TerrainConfig()) -> TerrainTask:
    """Repair heightmaps into valid tasks (jittable; used on the VAE decoder's output).

    floor, ceiling: float [..., nx, ny]. Repairs, in order: NaN floor -> floor_range[0] and NaN
    ceiling -> no obstacle (+-inf clip like large numbers); floor clipped to `floor_range`; the
    start area's floor set to its mean there; gap ceiling - floor clipped to
    [min_clearance, free_gap]; the start area's gap set to free_gap; start/goal from `config`.
    Valid tasks come back unchanged.
    """
    floor = jnp.asarray(floor, jnp.float32)
    ceiling = jnp.asarray(ceiling, jnp.float32)
    lo, hi = config.floor_range
    floor = jnp.clip(jnp.nan_to_num(floor, nan=lo), lo, hi)
    x, _ = grid_xy(config)
    in_start = (x < config.start_area)[:, None]
    start_mean = jnp.sum(jnp.where(in_start, floor, 0.0), axis=(-2, -1), keepdims=True) / (
        jnp.sum(in_start) * config.grid_shape[1])
    floor = jnp.where(in_start, start_mean, floor)
    gap = jnp.nan_to_num(ceiling - floor, nan=config.free_gap)
    gap = jnp.where(in_start, config.free_gap, jnp.clip(gap, config.min_clearance, config.free_gap))
    start, goal = _start_goal(floor.shape[:-2], config)
    return TerrainTask(floor=floor, ceiling=floor + gap, start=start, goal=goal)


def check_heightmaps(floor, ceiling, config: TerrainConfig = TerrainConfig()) -> tuple:
    """Validate user heightmaps outside jit; returns (floor, ceiling) as float32 numpy arrays.

    floor, ceiling: [nx, ny] or [n, nx, ny], the same shape. Raises `TaskError` naming the
    problem for: non-numeric or ragged data, a wrong or mismatched shape, an empty batch, NaN/inf,
    a floor outside `floor_range`, or a gap ceiling - floor below `min_clearance`. Gaps above `free_gap` are
    accepted (`make_tasks` lowers such a ceiling to free_gap, out of the robot's reach).
    """
    arrays = []
    for name, a in (("floor", floor), ("ceiling", ceiling)):
        try:
            a = np.asarray(a)
        except (TypeError, ValueError) as e:
            raise v.TaskError(f"{name}: cannot be read as an array ({e})") from e
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise v.TaskError(f"{name}: must be a numeric array, got dtype {a.dtype}")
        if a.ndim not in (2, 3) or a.shape[-2:] != tuple(config.grid_shape):
            raise v.TaskError(f"{name}: shape must be {tuple(config.grid_shape)} or "
                              f"(n, {config.grid_shape[0]}, {config.grid_shape[1]}), got {a.shape}")
        if a.size == 0:
            raise v.TaskError(f"{name}: holds no heightmaps (shape {a.shape})")
        bad = ~np.isfinite(a)
        if bad.any():
            raise v.TaskError(f"{name}: {int(bad.sum())} non-finite values (NaN or inf), first at index "
                              f"{tuple(int(i) for i in np.argwhere(bad)[0])}")
        arrays.append(a.astype(np.float32))
    floor, ceiling = arrays
    if floor.shape != ceiling.shape:
        raise v.TaskError(f"floor and ceiling shapes differ: {floor.shape} vs {ceiling.shape}")
    lo, hi = config.floor_range
    if floor.min() < lo - 1e-6 or floor.max() > hi + 1e-6:
        raise v.TaskError(f"floor: heights must be in terrain.floor_range [{lo}, {hi}] m, "
                          f"got [{floor.min():.4g}, {floor.max():.4g}]")
    gap = ceiling - floor
    if gap.min() < config.min_clearance - 1e-6:
        where = tuple(int(i) for i in np.unravel_index(np.argmin(gap), gap.shape))
        raise v.TaskError(f"ceiling: gap ceiling - floor is {gap.min():.4g} m at index {where}, below "
                          f"terrain.min_clearance {config.min_clearance} m (the robot cannot pass)")
    return floor, ceiling


def difficulty(task: TerrainTask, config: TerrainConfig = TerrainConfig()) -> dict:
    """How hard a corridor is (jittable; leading batch axes allowed).

    slope:     mean over vertices of |grad floor| (rise over run), central differences inside the
               grid and one-sided at its edges (as `np.gradient`), with the grid spacing.
    density:   share of vertices whose gap ceiling - floor is below `upright_gap`, where the
               robot cannot walk upright (in [0, 1]).
    clearance: the smallest gap ceiling - floor (m), reported on its own.
    D_loc:     slope_weight * slope + density_weight * density.
    Returns a dict of float32 arrays of the batch shape.
    """
    dx, dy = config.spacing
    gx, gy = jnp.gradient(task.floor, dx, dy, axis=(-2, -1))
    slope = jnp.mean(jnp.sqrt(gx**2 + gy**2), axis=(-2, -1))
    gap = task.ceiling - task.floor
    density = jnp.mean((gap < config.upright_gap).astype(jnp.float32), axis=(-2, -1))
    return {
        "D_loc": config.slope_weight * slope + config.density_weight * density,
        "slope": slope,
        "density": density,
        "clearance": jnp.min(gap, axis=(-2, -1)),
    }


def interpolate(heights: jax.Array, xy: jax.Array, config: TerrainConfig = TerrainConfig()) -> jax.Array:
    """Bilinear interpolation of a heightmap at world points (jittable).

    heights: float [nx, ny] on the task grid; xy: float [..., 2] world (x, y) in metres, clamped
    to the corridor (points outside read the nearest edge). Returns float32 [...].
    """
    nx, ny = config.grid_shape
    dx, dy = config.spacing
    fx = jnp.clip(xy[..., 0] / dx, 0.0, nx - 1)
    fy = jnp.clip((xy[..., 1] + config.width / 2) / dy, 0.0, ny - 1)
    i0 = jnp.clip(jnp.floor(fx).astype(jnp.int32), 0, nx - 2)
    j0 = jnp.clip(jnp.floor(fy).astype(jnp.int32), 0, ny - 2)
    tx, ty = fx - i0, fy - j0
    h00, h10 = heights[i0, j0], heights[i0 + 1, j0]
    h01, h11 = heights[i0, j0 + 1], heights[i0 + 1, j0 + 1]
    return (1 - tx) * ((1 - ty) * h00 + ty * h01) + tx * ((1 - ty) * h10 + ty * h11)
