"""BARN-style navigation tasks: the cellular-automaton generator, solvability and difficulty.

Geometry (as in the published BARN worlds; other components rely on it exactly): 30 x 30
cells of 0.15 m; rows run across the direction of travel (y), columns along it (x); cell
(r, c) has its centre at x = (c + 0.5) * 0.15, y = (r + 0.5) * 0.15, so the field spans
x, y in [0, 4.5] m. Rows 0 and 29 are walls; a walled entry corridor x in [-5, 0] continues
them. The robot starts at (x, y, yaw) = (-2.25, 2.25, 0) and the goal is (7.75, 2.25):
2.25 m before the field in the middle, 10 m ahead (past the field the space is open).

C-space: a robot of radius r cells fits at a cell when the (2r + 1) x (2r + 1) square around
it holds no obstacle (cells off the grid do not count), as in BARN's generator. The robot
moves between free C-space cells in 8-connectivity, never diagonally between two blocked
cells (BARN's A* rule; reachability is therefore the same as in 4-connectivity); steps cost
1 and sqrt(2) cells. A map is solvable when such a path joins column 0 to column 29 (the
corridor reaches every row of column 0, the open space behind the field every row of 29).

The generator is BARN's (Perille et al. 2020, github.com/dperille/jackal-map-creation):
walls in rows 0 and 29 from the start, every other cell an obstacle with the fill
probability, then synchronous smoothing passes (an obstacle with >= 5 obstacle neighbours of
8, free with <= 1, else unchanged; off-grid neighbours above and below count as obstacles,
off-grid columns as free, as BARN counted them), and maps without a path thrown away.
The published worlds hold the map as BARN's world writer wrote it, with no cylinder on an
obstacle cell whose 8 neighbours are all obstacles, and the reference file (rebuilt from
those cylinders) has no free cell enclosed by 8 obstacles: `BarnConfig.published_form`
applies both. They leave the C-space outside enclosed pockets, hence paths, solvability and
BARN's metrics, unchanged, but not the cells: solid CA maps are 0.197 dense, 0.50 in rows 1
and 28, and one more smoothing pass would change 3.9 of their cells; published-form maps
0.187, 0.43 and 9.7; the reference maps 0.185, 0.43 and 9.9 (a NumPy model, 480 maps).

Measured: 500 maps of `generate(jax.random.key(0), 500)` against the 250 maps of
shared/data/barn/barn_train.npz (means; path and metrics from `difficulty`: BARN's metrics in
cells, along our shortest paths; the acceptance tests allow 0.02, 10 % and 15 %):

    statistic                         generated  reference
    obstacle density                     0.1876     0.1853   (solid CA form: 0.1979)
    shortest path length (m)             4.5826     4.5893
    distance to closest obstacle         1.9961     1.9289
    average visibility                   6.4251     6.3345
    dispersion                           4.2654     4.3156
    characteristic dimension             4.2659     4.0511
    tortuosity                           1.0412     1.0421
    clearance (m)                        0.3864     0.3852
    D_nav                                0.1256     0.1296
"""
from __future__ import annotations

import dataclasses
import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gacl_jax import validation as v

GRID_SIZE = 30
CELL_SIZE = 0.15  # metres
MAX_PATH = 128  # capacity of NavTask.path
FIELD_SIZE = GRID_SIZE * CELL_SIZE  # 4.5 m
WALL_ROWS = (0, GRID_SIZE - 1)
OBSTACLE_RADIUS = 0.075  # each obstacle cell is a cylinder of this radius at the cell centre
CORRIDOR_LENGTH = 5.0  # the walled entry corridor spans x in [-5, 0]
START_POSE = (-2.25, 2.25, 0.0)  # (x, y, yaw)
GOAL_XY = (7.75, 2.25)
DISPERSION_RADIUS = 3  # BARN's dispersion radius, cells


@struct.dataclass
class NavTask:
    """One navigation task (add a leading axis for a batch).

    grid:        uint8 [30, 30], 1 = obstacle cell.
    start:       float32 [3], (x, y, yaw) in metres / radians, world frame.
    goal:        float32 [2], (x, y) in metres.
    path:        int32 [MAX_PATH, 2], the reference path as (row, col) cells, padded with -1.
    path_length: int32 [], number of valid cells in `path`.
    """

    grid: jax.Array
    start: jax.Array
    goal: jax.Array
    path: jax.Array
    path_length: jax.Array


@dataclasses.dataclass(frozen=True)
class BarnConfig:
    """The map generator and the difficulty measure.

    fill_probabilities, min/max_smoothing_passes: each map draws one of each uniformly (BARN
        made 25 worlds for each of its 12 combinations).
    robot_radius_cells: the C-space radius (BARN: 2, the Jackal with its inflation).
    published_form: store maps as the published BARN worlds hold them (see the module doc).
    max_draws: redraws per map before the fallback (see `generate`).
    candidate_pool: candidate maps tested in parallel per round of rejection sampling; it
        changes the speed only, never the maps.
    path_length_weight, clearance_weight, difficulty_offset: D_nav = weight * path_length
        (m) - weight * clearance (m) - offset. Defaults: D_nav = 0 for the straight 29-cell
        path (4.35 m) at the least clearance a C-space path has (0.375 m); the 250 reference
        maps then span [-0.15, 0.95] (243 of them in [0, 0.95], median 0.07).
    """

    fill_probabilities: tuple[float, ...] = (0.15, 0.20, 0.25, 0.30)
    min_smoothing_passes: int = 2
    max_smoothing_passes: int = 4
    robot_radius_cells: int = 2
    published_form: bool = True
    max_draws: int = 1 << 16
    candidate_pool: int = 4096
    path_length_weight: float = 0.55
    clearance_weight: float = 0.2
    difficulty_offset: float = 0.55 * 4.35 - 0.2 * 0.375

    def __post_init__(self):
        v.require(isinstance(self.fill_probabilities, tuple), "barn.fill_probabilities",
                  f"must be a tuple, got {type(self.fill_probabilities).__name__}")
        v.require(len(self.fill_probabilities) > 0, "barn.fill_probabilities", "must not be empty")
        for p in self.fill_probabilities:
            v.in_range("barn.fill_probabilities", p, 0.0, 1.0)
        for name in ("min_smoothing_passes", "max_smoothing_passes"):
            value = getattr(self, name)
            v.require(isinstance(value, int) and not isinstance(value, bool), f"barn.{name}",
                      f"must be an integer, got {value!r}")
        v.require(0 <= self.min_smoothing_passes <= self.max_smoothing_passes, "barn.min_smoothing_passes",
                  "must satisfy 0 <= min_smoothing_passes <= max_smoothing_passes")
        v.positive("barn.robot_radius_cells", self.robot_radius_cells, integer=True)
        v.require(self.robot_radius_cells <= _MAX_ROBOT_RADIUS, "barn.robot_radius_cells",
                  f"must be <= {_MAX_ROBOT_RADIUS} (the robot must fit between the walls), got {self.robot_radius_cells}")
        v.require(isinstance(self.published_form, bool), "barn.published_form", f"must be a bool, got {self.published_form!r}")
        v.positive("barn.max_draws", self.max_draws, integer=True)
        v.positive("barn.candidate_pool", self.candidate_pool, integer=True)
        v.non_negative("barn.path_length_weight", self.path_length_weight)
        v.non_negative("barn.clearance_weight", self.clearance_weight)
        v.require(isinstance(self.difficulty_offset, (int, float)) and math.isfinite(self.difficulty_offset),
                  "barn.difficulty_offset", f"must be a finite number, got {self.difficulty_offset!r}")


_MAX_ROBOT_RADIUS = GRID_SIZE // 2 - 3  # the fallback corridor (2r + 2 rows) fits between the walls
_DEFAULT = BarnConfig()
_WALLS = np.asarray(WALL_ROWS)
_ROWS_MASK = (1 << GRID_SIZE) - 1  # a packed row: bit c = column c
_LAST_COLUMN_BIT = 1 << (GRID_SIZE - 1)
# The 8 moves (dr, dc), forward first: ties between equally short paths go forward.
_MOVES = ((0, 1), (-1, 1), (1, 1), (-1, 0), (1, 0), (-1, -1), (1, -1), (0, -1))
_MOVE_COSTS = tuple(math.hypot(dr, dc) for dr, dc in _MOVES)
# BARN's 16 dispersion rays, in BARN's order (its third quadrant is out of angular order; the
# change count follows that order, as BARN's does).
_DISPERSION_RAYS = ((0, 1), (1, 2), (1, 1), (2, 1), (1, 0), (2, -1), (1, -1), (1, -2), (0, -1), (-2, -1), (-1, -1),
                    (-1, -2), (-1, 0), (-2, 1), (-1, 1), (-1, 2))
# The cells each dispersion ray checks: steps while BARN's step count is below the radius; a
# step counts 2 when a component of the ray is +2 (BARN tests `== 2`, so the 4 rays with a -2
# component count 1 a step and look further, as BARN's did).
_DISPERSION_STEPS = tuple(tuple((k * dr, k * dc) for k in range(1, -(-DISPERSION_RADIUS // (2 if 2 in (dr, dc) else 1)) + 1))
                          for dr, dc in _DISPERSION_RAYS)
# BARN's 4 characteristic-dimension axes, as indices of a move and of its opposite in _MOVES.
_AXES = tuple((_MOVES.index(a), _MOVES.index((-a[0], -a[1]))) for a in ((0, 1), (1, 1), (1, 0), (1, -1)))


# ---- geometry ---------------------------------------------------------------------------------


def cell_centre(rc) -> jax.Array:
    """(row, col) cells [..., 2] -> cell centres (x, y) in metres, float32 [..., 2]."""
    rc = jnp.asarray(rc, jnp.float32)
    return (rc[..., ::-1] + 0.5) * CELL_SIZE


def world_to_cell(xy) -> jax.Array:
    """Points (x, y) in metres [..., 2] -> the (row, col) cells holding them, int32 [..., 2].
    Points off the field give cells outside [0, 30) (no clipping)."""
    xy = jnp.asarray(xy, jnp.float32)
    return jnp.floor(xy[..., ::-1] / CELL_SIZE).astype(jnp.int32)


# ---- packed rows: a map as uint32 [..., 30], bit c of row r = cell (r, c) ----------------------
# Rejection sampling tests ~1000 candidate maps for each map of fill probability 0.3 (BARN's
# acceptance there is ~1e-3), so the generator works on bit-packed rows: a smoothing pass, the
# C-space dilation and a flood-fill sweep are a few dozen integer ops per row.


def _pack(cells: jax.Array) -> jax.Array:
    """bool [..., 30, 30] -> uint32 [..., 30]."""
    weights = jnp.left_shift(jnp.uint32(1), jnp.arange(GRID_SIZE, dtype=jnp.uint32))
    return jnp.sum(jnp.where(cells, weights, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)


def _unpack(rows: jax.Array) -> jax.Array:
    """uint32 [..., 30] -> bool [..., 30, 30]."""
    return ((rows[..., None] >> jnp.arange(GRID_SIZE, dtype=jnp.uint32)) & 1).astype(bool)


def _rows_from(rows: jax.Array, offset: int, fill) -> jax.Array:
    """y[r] = rows[r + offset] along the last axis, `fill` where r + offset is off the grid."""
    pad = jnp.full(rows.shape[:-1] + (abs(offset),), fill, jnp.uint32)
    if offset > 0:
        return jnp.concatenate([rows[..., offset:], pad], axis=-1)
    return jnp.concatenate([pad, rows[..., :offset]], axis=-1)


def _from_left(rows, k: int):
    """Bit c holds column c - k (0 off the grid)."""
    return (rows << k) & _ROWS_MASK


def _from_right(rows, k: int):
    """Bit c holds column c + k (0 off the grid)."""
    return rows >> k


def _neighbour_planes(rows: jax.Array, off_grid_row: int) -> list[jax.Array]:
    """The 8 neighbours of every cell as packed planes. Off-grid columns read 0; the rows above
    row 0 and below row 29 read `off_grid_row` in all three of their columns (BARN's smoothing
    counts them, corners included, as obstacles: pass `_ROWS_MASK`)."""
    planes = [_from_left(rows, 1), _from_right(rows, 1)]
    for offset in (-1, 1):
        for plane in (_from_left(rows, 1), rows, _from_right(rows, 1)):
            planes.append(_rows_from(plane, offset, off_grid_row))
    return planes


def _smooth_bits(rows: jax.Array) -> jax.Array:
    """One synchronous BARN smoothing pass on packed maps [..., 30]."""
    p = _neighbour_planes(rows, _ROWS_MASK)

    # Bit-sliced addition of the 8 one-bit planes into a 4-bit count (b3 b2 b1 b0) per cell.
    def full_add(a, b, c):
        return a ^ b ^ c, (a & b) | (c & (a ^ b))

    s1, c1 = full_add(p[0], p[1], p[2])
    s2, c2 = full_add(p[3], p[4], p[5])
    s3, c3 = p[6] ^ p[7], p[6] & p[7]
    b0, c4 = full_add(s1, s2, s3)
    t1, k1 = full_add(c1, c2, c3)
    b1, k2 = t1 ^ c4, t1 & c4
    b2, b3 = k1 ^ k2, k1 & k2
    at_least_5 = b3 | (b2 & (b1 | b0))
    at_most_1 = ~(b3 | b2 | b1)
    return (at_least_5 | (rows & ~at_most_1)) & _ROWS_MASK


def _published_bits(rows: jax.Array) -> jax.Array:
    """Packed maps as the published BARN worlds store them (module doc): drop obstacle cells
    whose 8 neighbours are all obstacles, then fill free cells enclosed by 8 obstacles."""

    def enclosed(x):
        out = jnp.full_like(x, _ROWS_MASK)
        for plane in _neighbour_planes(x, 0):
            out = out & plane
        return out

    kept = rows & ~enclosed(rows)
    return kept | (enclosed(kept) & ~kept)


def _cspace_bits(rows: jax.Array, radius: int) -> jax.Array:
    """Packed maps -> packed C-space obstacles: cells within Chebyshev distance `radius` of an
    obstacle (off-grid cells are free)."""
    across = rows
    for k in range(1, radius + 1):
        across = across | _from_left(rows, k) | _from_right(rows, k)
    blocked = across
    for k in range(1, radius + 1):
        blocked = blocked | _rows_from(across, k, 0) | _rows_from(across, -k, 0)
    return blocked


def _fill_runs(seeds, free, shift_in):
    """Kogge-Stone occluded fill: spread `seeds` (a subset of `free`) through runs of `free`
    in the direction `shift_in` brings bits from, 5 doublings (runs of up to 32)."""
    for k in (1, 2, 4, 8, 16):
        seeds = seeds | (free & shift_in(seeds, k))
        free = free & shift_in(free, k)
    return seeds


def _reachable_bits(free: jax.Array) -> jax.Array:
    """Cells of packed free space [..., 30] 4-connected to a free cell of column 0: scans down
    and up the rows (each row filled along its free runs, then passed on to the next) until
    nothing changes."""
    free = jnp.moveaxis(free, -1, 0)

    def scan_rows(reached, reverse):
        def step(above, row):
            mine, room = row
            mine = mine | (room & above)
            mine = _fill_runs(_fill_runs(mine, room, _from_left), room, _from_right)
            return mine, mine

        return jax.lax.scan(step, jnp.zeros_like(reached[0]), (reached, free), reverse=reverse)[1]

    def sweep(reached):
        return scan_rows(scan_rows(reached, False), True)

    seeds = free & 1
    reached, _ = jax.lax.while_loop(lambda c: jnp.any(c[0] != c[1]), lambda c: (sweep(c[0]), c[0]),
                                    (sweep(seeds), seeds))
    return jnp.moveaxis(reached, 0, -1)


def _solvable_bits(rows: jax.Array, radius: int) -> jax.Array:
    """Packed maps [..., 30] -> bool [...]: a robot of `radius` cells gets from column 0 to 29."""
    free = ~_cspace_bits(rows, radius) & _ROWS_MASK
    return jnp.any(_reachable_bits(free) & _LAST_COLUMN_BIT, axis=-1)


# ---- the generator ------------------------------------------------------------------------------


def _candidate(key, fill_probability, passes, max_passes: int) -> jax.Array:
    """One unfiltered BARN map, packed [30]: walls, random fill, `passes` smoothing passes.
    Each cell compares a 16-bit uniform (half of a random word: 3x quicker than
    `jax.random.uniform` here) with the fill probability, resolution 2^-16."""
    words = jax.random.bits(key, (GRID_SIZE, GRID_SIZE // 2), jnp.uint32)
    uniform16 = jnp.concatenate([words >> 16, words & 0xFFFF], axis=-1)
    cells = uniform16 < jnp.round(fill_probability * 65536.0).astype(jnp.uint32)
    cells = cells.at[_WALLS, :].set(True)
    rows = _pack(cells)
    return jax.lax.fori_loop(0, max_passes, lambda i, r: jnp.where(i < passes, _smooth_bits(r), r), rows)


def _fallback_corridor(rows: jax.Array, radius: int) -> jax.Array:
    """Clear the 2 * radius + 2 middle rows: a straight free corridor for the robot."""
    lo = GRID_SIZE // 2 - 1 - radius
    clear = (jnp.arange(GRID_SIZE) >= lo) & (jnp.arange(GRID_SIZE) < lo + 2 * radius + 2)
    return jnp.where(clear, jnp.uint32(0), rows)


@functools.partial(jax.jit, static_argnames=("n", "config", "return_grids"))
def generate(key: jax.Array, n: int, config: BarnConfig = _DEFAULT, *, return_grids: bool = False):
    """n BARN maps -> NavTask [n] (`make_tasks`), or uint8 grids [n, 30, 30] with `return_grids`.

    Map i depends on `key` and i only (`generate(key, 8)[:4]` equals `generate(key, 4)`): it
    draws its fill probability and smoothing passes from `config`, then redraws its map with
    those until a robot of `config.robot_radius_cells` has a path from column 0 to column 29
    (rejection sampling, as BARN did with each of its 12 parameter sets). The redraws run in
    one `lax.while_loop` over rounds of `config.candidate_pool` candidates shared among the
    maps still missing. Fallback: a map with no solvable candidate in `config.max_draws`
    draws (chance about e^-44 per fill-0.3 map with the defaults) takes its next draw with the
    2r + 2 middle rows cleared, a straight corridor. Jittable (n, config static), vmappable.
    """
    v.positive("n", n, integer=True)
    radius = config.robot_radius_cells
    slot_keys = jax.vmap(lambda i: jax.random.split(jax.random.fold_in(key, i)))(jnp.arange(n))
    param_keys, map_keys = slot_keys[:, 0], slot_keys[:, 1]
    u = jax.vmap(lambda k: jax.random.uniform(k, (2,)))(param_keys)
    choices = len(config.fill_probabilities)
    fill = jnp.asarray(config.fill_probabilities, jnp.float32)[jnp.minimum((u[:, 0] * choices).astype(jnp.int32),
                                                                             choices - 1)]
    spread = config.max_smoothing_passes - config.min_smoothing_passes + 1
    passes = config.min_smoothing_passes + jnp.minimum((u[:, 1] * spread).astype(jnp.int32), spread - 1)
    draw = jax.vmap(functools.partial(_candidate, max_passes=config.max_smoothing_passes))
    pool = config.candidate_pool
    entry = jnp.arange(pool)

    def round_(carry):
        rows, done, draws = carry
        count = jnp.maximum(jnp.sum(~done), 1)
        order = jnp.nonzero(~done, size=n, fill_value=0)[0]
        slot = order[entry % count]  # entry j serves the (j mod count)-th missing map ...
        index = draws[slot] + entry // count  # ... with that map's next unused draw index
        candidates = draw(jax.vmap(jax.random.fold_in)(map_keys[slot], index), fill[slot], passes[slot])
        fallback = index >= config.max_draws
        candidates = jnp.where(fallback[:, None], _fallback_corridor(candidates, radius), candidates)
        good = _solvable_bits(candidates, radius)
        first = jnp.full(n, pool).at[slot].min(jnp.where(good, entry, pool))  # its lowest draw index
        found = first < pool
        rows = jnp.where(found[:, None], candidates[jnp.minimum(first, pool - 1)], rows)
        return rows, done | found, draws.at[slot].add(1)

    init = (jnp.zeros((n, GRID_SIZE), jnp.uint32), jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))
    rows = jax.lax.while_loop(lambda c: jnp.any(~c[1]), round_, init)[0]
    if config.published_form:
        rows = _published_bits(rows)
    grids = _unpack(rows).astype(jnp.uint8)
    return grids if return_grids else make_tasks(grids, robot_radius=radius)


def random_grids(key: jax.Array, n: int, max_density: float = 0.5) -> jax.Array:
    """n task-agnostic random maps, uint8 [n, 30, 30]: the walls of rows 0 and 29 (the map
    format's), every other cell an obstacle independently with a probability drawn per map from
    U(0, max_density); no smoothing, no solvability check. The "random levels" of CLUTR's task
    VAE (Azad et al. 2023): they know the task format, not the generator of the test maps."""
    v.positive("n", n, integer=True)
    v.in_range("max_density", max_density, 0.0, 1.0)
    k_density, k_cells = jax.random.split(key)
    density = jax.random.uniform(k_density, (n, 1, 1), maxval=max_density)
    cells = jax.random.uniform(k_cells, (n, GRID_SIZE, GRID_SIZE)) < density
    walls = jnp.zeros((GRID_SIZE, 1), bool).at[jnp.array([0, GRID_SIZE - 1])].set(True)
    return (cells | walls).astype(jnp.uint8)


# ---- C-space, shortest paths ------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _flat_index(offsets: tuple, stacked: bool) -> tuple[int, np.ndarray]:
    """(pad, flat indices int32 [K, 30, 30]) into a grid padded by `pad` on each side (into
    the k-th of K padded grids when `stacked`) of the cells (r + dr_k, c + dc_k)."""
    pad = max(max(abs(dr), abs(dc)) for dr, dc in offsets)
    size = GRID_SIZE + 2 * pad
    r, c = np.meshgrid(np.arange(GRID_SIZE), np.arange(GRID_SIZE), indexing="ij")
    index = np.stack([(r + pad + dr) * size + c + pad + dc for dr, dc in offsets])
    if stacked:
        index = index + (np.arange(len(offsets)) * size * size)[:, None, None]
    return pad, index.astype(np.int32)


def _neighbours(x: jax.Array, offsets: tuple, fill) -> jax.Array:
    """[30, 30] -> [K, 30, 30]: y[k, r, c] = x[r + dr_k, c + dc_k], `fill` off the grid (one
    gather rather than K pads and slices: much quicker to compile)."""
    pad, index = _flat_index(offsets, False)
    return jnp.pad(x, pad, constant_values=fill).reshape(-1)[index]


def _neighbours_each(x: jax.Array, offsets: tuple, fill) -> jax.Array:
    """[K, 30, 30] -> [K, 30, 30]: y[k, r, c] = x[k, r + dr_k, c + dc_k], `fill` off the grid."""
    pad, index = _flat_index(offsets, True)
    return jnp.pad(x, ((0, 0), (pad, pad), (pad, pad)), constant_values=fill).reshape(-1)[index]


def cspace(grid: jax.Array, robot_radius: int = _DEFAULT.robot_radius_cells) -> jax.Array:
    """Occupancy [30, 30] -> bool [30, 30], True where a robot of `robot_radius` cells does not
    fit (an obstacle within the (2r + 1)-square around the cell)."""
    chex.assert_shape(grid, (GRID_SIZE, GRID_SIZE))
    return _unpack(_cspace_bits(_pack(grid != 0), robot_radius))


@functools.partial(jax.jit, static_argnames="robot_radius")
def is_solvable(grid: jax.Array, robot_radius: int = _DEFAULT.robot_radius_cells) -> jax.Array:
    """Occupancy [30, 30] (1 = obstacle) -> bool []: a robot of `robot_radius` cells has a
    path from column 0 to column 29 (module doc). Jittable, vmappable."""
    chex.assert_shape(grid, (GRID_SIZE, GRID_SIZE))
    return _solvable_bits(_pack(grid != 0), robot_radius)


def _moves_allowed(blocked: jax.Array) -> jax.Array:
    """bool [8, 30, 30]: move k of _MOVES from each cell stays in free C-space and does not cut
    between two blocked cells."""
    ahead = _neighbours(blocked, _MOVES, True)
    allowed = []
    for k, (dr, dc) in enumerate(_MOVES):
        ok = ~blocked & ~ahead[k]
        if dr and dc:
            ok = ok & ~(ahead[_MOVES.index((dr, 0))] & ahead[_MOVES.index((0, dc))])
        allowed.append(ok)
    return jnp.stack(allowed)


def _distance_to_exit(allowed: jax.Array, free: jax.Array) -> jax.Array:
    """Shortest path length (cells) from every cell to any free cell of column 29, float32
    [30, 30], inf where none: Bellman-Ford relaxation to its fixed point in a while_loop."""
    exit_cells = free & (jnp.arange(GRID_SIZE) == GRID_SIZE - 1)[None, :]
    start = jnp.where(exit_cells, 0.0, jnp.inf).astype(jnp.float32)

    costs = jnp.asarray(_MOVE_COSTS, jnp.float32)[:, None, None]

    def relax(d):
        via = jnp.where(allowed, costs + _neighbours(d, _MOVES, jnp.inf), jnp.inf)
        return jnp.minimum(d, jnp.min(via, axis=0))

    d, _ = jax.lax.while_loop(lambda c: jnp.any(c[0] != c[1]), lambda c: (relax(c[0]), c[0]), (relax(start), start))
    return d


def _entry_cell(d: jax.Array) -> jax.Array:
    """The column-0 cell with the shortest path; ties go to the row nearest the middle."""
    column = d[:, 0]
    rows = jnp.arange(GRID_SIZE)
    tied = column <= jnp.min(column) + 1e-4
    return jnp.stack([jnp.argmin(jnp.where(tied, jnp.abs(rows - (GRID_SIZE - 1) / 2), jnp.inf)), 0]).astype(jnp.int32)


def _trace(allowed: jax.Array, d: jax.Array, capacity: int):
    """Follow the shortest path from `_entry_cell` down `d` to column 29 (a while_loop that
    stops on arrival). -> (cells int32 [capacity, 2] padded with -1, count int32 []); count 0
    when unsolvable; a path longer than `capacity` is cut to its first `capacity` cells."""
    moves = jnp.asarray(_MOVES, jnp.int32)
    costs = jnp.asarray(_MOVE_COSTS, jnp.float32)

    def walk(carry):
        cells, cell, count = carry
        nxt = jnp.clip(cell + moves, 0, GRID_SIZE - 1)
        via = jnp.where(allowed[:, cell[0], cell[1]], costs + d[nxt[:, 0], nxt[:, 1]], jnp.inf)
        return cells.at[count].set(cell), nxt[jnp.argmin(via)], count + 1

    def walking(carry):
        cells, _, count = carry
        return (count < capacity) & ((count == 0) | (cells[jnp.maximum(count - 1, 0), 1] < GRID_SIZE - 1))

    solvable = jnp.isfinite(jnp.min(d[:, 0]))
    empty = jnp.full((capacity, 2), -1, jnp.int32)
    cells, _, count = jax.lax.while_loop(lambda c: solvable & walking(c), walk, (empty, _entry_cell(d), 0))
    return cells, jnp.asarray(count, jnp.int32)


def _shortest_path(grid: jax.Array, robot_radius: int, capacity: int):
    """Occupancy [30, 30] -> (C-space blocked, cells [capacity, 2], count, length in cells)."""
    blocked = cspace(grid, robot_radius)
    allowed = _moves_allowed(blocked)
    d = _distance_to_exit(allowed, ~blocked)
    cells, count = _trace(allowed, d, capacity)
    return blocked, cells, count, d[cells[0, 0], cells[0, 1]]


@functools.partial(jax.jit, static_argnames="robot_radius")
def make_tasks(grids: jax.Array, robot_radius: int = _DEFAULT.robot_radius_cells) -> NavTask:
    """Occupancy grids [n, 30, 30] -> NavTask [n]: BARN's start and goal, and the shortest
    C-space path from column 0 to column 29 as the reference path (cells [MAX_PATH, 2], -1
    padded; path_length 0 for an unsolvable map; longer paths keep their first MAX_PATH
    cells). Repair: rows 0 and 29 are set to walls, as in every BARN world. Jittable."""
    chex.assert_rank(grids, 3)
    chex.assert_axis_dimension(grids, 1, GRID_SIZE)
    chex.assert_axis_dimension(grids, 2, GRID_SIZE)
    n = grids.shape[0]
    grids = (grids != 0).astype(jnp.uint8).at[:, _WALLS, :].set(1)
    _, path, length, _ = jax.vmap(lambda g: _shortest_path(g, robot_radius, MAX_PATH))(grids)
    return NavTask(grid=grids, start=jnp.tile(jnp.asarray(START_POSE, jnp.float32), (n, 1)),
                   goal=jnp.tile(jnp.asarray(GOAL_XY, jnp.float32), (n, 1)), path=path, path_length=length)


# ---- difficulty ---------------------------------------------------------------------------------


def _distance_to_nearest(mask: jax.Array) -> jax.Array:
    """Exact Euclidean distance (cells) from every cell to the nearest True cell, float32
    [30, 30], inf if none: the separable decomposition, each 1-D pass by brute force."""
    idx = jnp.arange(GRID_SIZE, dtype=jnp.float32)
    gap = jnp.abs(idx[:, None] - idx[None, :])  # [a, b] = |a - b|
    along_row = jnp.min(jnp.where(mask[:, None, :], gap[None], jnp.inf), axis=-1)  # [r, c]
    squared = jnp.min(gap[:, :, None] ** 2 + along_row[None, :, :] ** 2, axis=1)  # min over r'
    return jnp.sqrt(squared)


def _ray_runs(free: jax.Array) -> jax.Array:
    """int32 [8, 30, 30]: along each move of _MOVES, the number of consecutive free cells
    starting at the cell itself (0 on a blocked cell), stopping at the grid's edge."""

    def extend(_, runs):
        return free * (1 + _neighbours_each(runs, _MOVES, 0))

    return jax.lax.fori_loop(0, GRID_SIZE, extend, jnp.zeros((len(_MOVES), GRID_SIZE, GRID_SIZE), jnp.int32))


def _dispersion(blocked: jax.Array) -> jax.Array:
    """BARN's dispersion per cell, int32 [30, 30]: changes between 'hits an obstacle' and not
    around its 16 rays (`_DISPERSION_STEPS`), in BARN's ray order."""
    seen = _neighbours(blocked, tuple(step for ray in _DISPERSION_STEPS for step in ray), False)
    starts = np.cumsum([0] + [len(ray) for ray in _DISPERSION_STEPS])
    hits = jnp.stack([jnp.any(seen[i:j], axis=0) for i, j in zip(starts[:-1], starts[1:])])
    return jnp.sum(hits != jnp.roll(hits, -1, axis=0), axis=0)


def barn_metric_maps(blocked: jax.Array) -> dict:
    """BARN's per-cell metrics on a C-space [30, 30] (True = blocked), as its
    difficulty_quant.py computes them (cells; meaningful on free cells): float32 [30, 30]
    each of 'distance_to_closest_obstacle' (Euclidean, to the nearest blocked cell; 14 when
    there is none), 'average_visibility' (mean free length of the 8 rays from the cell, the
    cell itself included, rays leaving the grid counted to the edge), 'dispersion',
    'characteristic_dimension' (the narrowest of 4 axes: free length through the cell both
    ways, the cell itself excluded)."""
    chex.assert_shape(blocked, (GRID_SIZE, GRID_SIZE))
    runs = _ray_runs(~blocked).astype(jnp.float32)
    lengths = jnp.asarray(_MOVE_COSTS, jnp.float32)[:, None, None]
    closest = _distance_to_nearest(blocked)
    widths = jnp.stack([(runs[a] + runs[b] - 2.0) * _MOVE_COSTS[a] for a, b in _AXES])
    return {
        "distance_to_closest_obstacle": jnp.where(jnp.isfinite(closest), closest, (GRID_SIZE - 1) // 2),
        "average_visibility": jnp.mean(runs * lengths, axis=0),
        "dispersion": _dispersion(blocked).astype(jnp.float32),
        "characteristic_dimension": jnp.min(widths, axis=0),
    }


@functools.partial(jax.jit, static_argnames="robot_radius")
def difficulty(grid: jax.Array, alpha=_DEFAULT.path_length_weight, beta=_DEFAULT.clearance_weight,
               offset=_DEFAULT.difficulty_offset, robot_radius: int = _DEFAULT.robot_radius_cells) -> dict:
    """Occupancy [30, 30] -> dict of float32 [] (and 'solvable': bool []):

    path_length: the shortest C-space path from column 0 to column 29, metres.
    clearance:   the least distance from that path (cell centres) to an obstacle's surface
                 (cylinders of OBSTACLE_RADIUS), metres.
    D_nav:       alpha * path_length - beta * clearance - offset (BarnConfig's defaults put
                 the reference maps in about [0, 1]).
    distance_to_closest_obstacle, average_visibility, dispersion, characteristic_dimension:
                 BARN's metrics (Perille et al. 2020; `barn_metric_maps`) on the C-space,
                 averaged over the path's cells; tortuosity: its arc length / chord length.
    An unsolvable map gives NaN for all of these and solvable False. Jittable, vmappable.
    """
    chex.assert_shape(grid, (GRID_SIZE, GRID_SIZE))
    blocked, cells, count, length = _shortest_path(grid, robot_radius, GRID_SIZE * GRID_SIZE)
    on_path = jnp.arange(cells.shape[0]) < count
    r, c = jnp.maximum(cells[:, 0], 0), jnp.maximum(cells[:, 1], 0)
    out = {name: jnp.sum(jnp.where(on_path, grid_[r, c], 0.0)) / jnp.maximum(count, 1)
           for name, grid_ in barn_metric_maps(blocked).items()}
    last = cells[jnp.maximum(count - 1, 0)]
    out["tortuosity"] = length / jnp.linalg.norm((last - cells[0]).astype(jnp.float32))
    to_obstacle = _distance_to_nearest(grid != 0)[r, c] * CELL_SIZE - OBSTACLE_RADIUS
    out["clearance"] = jnp.min(jnp.where(on_path, to_obstacle, jnp.inf))
    out["path_length"] = length * CELL_SIZE
    out["D_nav"] = alpha * out["path_length"] - beta * out["clearance"] - offset
    solvable = count > 0
    out = {name: jnp.where(solvable, value, jnp.nan).astype(jnp.float32) for name, value in out.items()}
    out["solvable"] = solvable
    return out


# ---- validation at public boundaries (outside jit) ---------------------------------------------


def check_grids(grids, *, require_solvable: bool = False,
                robot_radius: int = _DEFAULT.robot_radius_cells) -> np.ndarray:
    """Validate occupancy grids [..., 30, 30] (integer or bool, values 0/1) outside jit and
    return them as uint8. Raises `TaskError` naming the problem; with `require_solvable`,
    also naming the maps a robot of `robot_radius` cells cannot cross."""
    try:
        array = np.asarray(grids)
    except (TypeError, ValueError) as e:
        raise v.TaskError(f"grids: cannot be read as an array ({e})") from e
    if array.dtype == object:
        raise v.TaskError("grids: cannot be read as a numeric array (ragged or non-numeric entries)")
    if array.ndim < 2 or array.shape[-2:] != (GRID_SIZE, GRID_SIZE):
        raise v.TaskError(f"grids: expected shape [..., {GRID_SIZE}, {GRID_SIZE}], got {array.shape}")
    if np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.complexfloating):
        if np.isnan(array).any():
            where = tuple(int(i) for i in np.argwhere(np.isnan(array))[0])
            raise v.TaskError(f"grids: contain NaN ({int(np.isnan(array).sum())} entries, first at {where})")
        raise v.TaskError(f"grids: dtype must be integer or bool (0 = free, 1 = obstacle), got {array.dtype}")
    if not (np.issubdtype(array.dtype, np.integer) or array.dtype == bool):
        raise v.TaskError(f"grids: dtype must be integer or bool (0 = free, 1 = obstacle), got {array.dtype}")
    bad = (array != 0) & (array != 1)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise v.TaskError(f"grids: values must be 0 (free) or 1 (obstacle); {int(bad.sum())} entries are not, "
                          f"the first {array[where]!r} at {where}")
    array = array.astype(np.uint8)
    if require_solvable and array.size:
        flat = array.reshape(-1, GRID_SIZE, GRID_SIZE)
        ok = np.asarray(jax.vmap(functools.partial(is_solvable, robot_radius=robot_radius))(flat))
        if not ok.all():
            lead = array.shape[:-2]
            bad_maps = [tuple(int(i) for i in np.unravel_index(k, lead)) if len(lead) > 1 else int(k)
                        for k in np.flatnonzero(~ok)]
            raise v.TaskError(f"grids: {len(bad_maps)} of {flat.shape[0]} maps have no path for a robot of radius "
                              f"{robot_radius} cells from column 0 to column {GRID_SIZE - 1}: indices {bad_maps}")
    return array
