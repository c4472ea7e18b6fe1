"""The "nav" domain: a wheeled robot crossing a BARN occupancy map (envs/navigation.py).

Task: `barn.NavTask` (grid uint8 [30, 30], 1 = obstacle; start, goal, reference path). Its
image is the grid itself, C = 1, with a Bernoulli likelihood (the decoder emits logits). A
decoded map is thresholded (obstacle where p > vae.threshold), then repaired (`repair_grids`):
walls set, start and goal areas cleared, an unsolvable map carved along the cheapest robot-wide
path (vae.unsolvable = "carve") or not (vae.unsolvable = "reference"), and a map still
unsolvable replaced by a reference task. Difficulty: `barn.difficulty`'s
D_nav.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gacl_jax import domains
from gacl_jax import validation as v
from gacl_jax.tasks import barn
from gacl_jax.tasks import reference as ref_lib

METRICS = ("success", "collision", "timeout", "progress", "steps_success", "speed", "return")
_CLEAR_COST = 1000.0  # repair: cost of clearing one obstacle cell, in path steps


@dataclasses.dataclass(frozen=True)
class NavCodec:
    """`domains.TaskCodec` of BARN maps. threshold: a decoded cell is an obstacle where its
    probability exceeds it; iou_loss_weight: weight (nats per map) of `soft_jaccard_loss` added
    to the Bernoulli NLL in training; carve: an unsolvable decoded map is carved
    (`tasks_from_grids`), else replaced by a reference task (vae.unsolvable)."""

    barn: barn.BarnConfig
    threshold: float
    iou_loss_weight: float
    carve: bool = True
    name: str = "nav"
    shape: tuple[int, int] = (barn.GRID_SIZE, barn.GRID_SIZE)
    channels: int = 1
    flip_axes: tuple[int, ...] = (1, 2)  # a map mirrored across or along the corridor is a map

    def check(self, tasks: Any) -> None:
        if not hasattr(tasks, "grid"):
            raise v.TaskError(f"tasks: expected a NavTask batch for env 'nav', got {type(tasks).__name__}")
        shape = tuple(tasks.grid.shape)
        if len(shape) != 3 or shape[1:] != self.shape or shape[0] < 1:
            raise v.TaskError(f"tasks.grid: expected shape [n, {self.shape[0]}, {self.shape[1]}] with n >= 1 "
                              f"(a batch; add a leading axis for one task), got {shape}")
        if not isinstance(tasks.grid, jax.core.Tracer):
            barn.check_grids(np.asarray(tasks.grid))

    def to_image(self, tasks: Any) -> jax.Array:
        return tasks.grid.astype(jnp.float32)[..., None]

    def nll(self, out, target):
        return optax.sigmoid_binary_cross_entropy(out, target).sum((1, 2, 3))

    def loss(self, out, target):
        nll = self.nll(out, target)
        if self.iou_loss_weight:
            return nll + self.iou_loss_weight * soft_jaccard_loss(out, target)
        return nll

    def reconstruction(self, out):
        """Per-cell obstacle probabilities float32 [n, 30, 30]."""
        return jax.nn.sigmoid(out[..., 0])

    def to_tasks(self, out, reference, key):
        obstacle = jax.nn.sigmoid(out[..., 0]) > self.threshold
        return tasks_from_grids(self.barn.robot_radius_cells, obstacle.astype(jnp.uint8), reference, key,
                                carve=self.carve)

    def random_images(self, key, n):
        return barn.random_grids(key, n).astype(jnp.float32)[..., None]

    def generator_images(self, key, n):
        return barn.generate(key, n, self.barn, return_grids=True).astype(jnp.float32)[..., None]

    def direct_writer(self, reference):
        """One obstacle logit per cell (obstacle where > 0), then `tasks_from_grids`' repair."""
        def write(action, key):
            grids = (action.reshape(-1, barn.GRID_SIZE, barn.GRID_SIZE) > 0).astype(jnp.uint8)
            return tasks_from_grids(self.barn.robot_radius_cells, grids, reference, key, carve=self.carve)

        return barn.GRID_SIZE * barn.GRID_SIZE, write


def soft_jaccard_loss(logits, target):
    """1 - soft IoU per map [n] of sigmoid(logits) against target, both [n, H, W, C]:
    1 - sum(p t) / (sum(p) + sum(t) - sum(p t)), 0 for two empty maps. Hand-written:
    optax.losses.dice_loss(alpha=1, beta=1) computes it only in optax releases newer than the
    0.2.5 that pyproject allows (its alpha and beta came in late 2025)."""
    p = jax.nn.sigmoid(logits)
    inter = (p * target).sum((1, 2, 3))
    union = p.sum((1, 2, 3)) + target.sum((1, 2, 3)) - inter
    return 1.0 - jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 1.0)


# ---- repair -----------------------------------------------------------------------------------


def tasks_from_grids(radius: int, grids, reference=None, key=None, carve: bool = True):
    """Occupancy grids uint8 [n, 30, 30] -> (valid NavTask [n], stats) for a robot of `radius`
    cells: `repair_grids` (with `carve` False, only walls and the start and goal areas), then a
    map still unsolvable is replaced by a task of `reference` drawn with `key` (or by the open
    field when no reference is given). stats: 'repaired' (carved), 'replaced' bool [n].
    Jittable."""
    grids, repaired, valid = repair_grids(grids, radius, carve)
    stats = {"repaired": repaired, "replaced": ~valid}
    if reference is None:
        open_field = clear_start_goal(jnp.zeros_like(grids[0]), radius)
        return barn.make_tasks(jnp.where(valid[:, None, None], grids, open_field), radius), stats
    tasks = barn.make_tasks(grids, radius)
    index = jax.random.randint(key, (grids.shape[0],), 0, reference.grid.shape[0])
    drawn = jax.tree.map(lambda r: r[index], reference)
    tasks = jax.tree.map(lambda a, b: jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), tasks, drawn)
    return tasks, stats


def repair_grids(grids, radius: int, carve: bool = True):
    """Make occupancy grids uint8 [n, 30, 30] valid where possible: walls set, start and goal
    areas cleared (`clear_start_goal`), then each map `barn.is_solvable` rejects carved
    (`carve_cheapest_path`), unless `carve` is False. Returns (grids [n, 30, 30], repaired bool
    [n]: it was carved, valid bool [n]: solvable now). Jittable."""
    solvable_fn = jax.vmap(functools.partial(barn.is_solvable, robot_radius=radius))
    grids = clear_start_goal(grids, radius)
    solvable = solvable_fn(grids)
    if not carve:
        return grids, jnp.zeros_like(solvable), solvable
    carved = jax.vmap(carve_cheapest_path, in_axes=(0, None))(grids, radius)
    grids = jnp.where(solvable[:, None, None], grids, carved)
    return grids, ~solvable, solvable_fn(grids)


def start_goal_rows(radius: int) -> tuple[int, int]:
    """Rows [lo, hi) of the start and goal areas: every cell that a robot of `radius` cells
    covers when centred on a row next to the start line (y of `barn.START_POSE`, 2.25 m)."""
    centre = barn.START_POSE[1] / barn.CELL_SIZE - 0.5  # 14.5: between rows 14 and 15
    return math.floor(centre) - radius, math.ceil(centre) + radius + 1


def clear_start_goal(grids, radius: int):
    """Set walls (rows 0 and 29) and free the start area (columns [0, radius], rows of
    `start_goal_rows`) and the goal area (the last radius + 1 columns, same rows) of grids
    uint8 [..., 30, 30]."""
    n = barn.GRID_SIZE
    rows, cols = jnp.arange(n)[:, None], jnp.arange(n)[None, :]
    lo, hi = start_goal_rows(radius)
    area = (rows >= lo) & (rows < hi) & ((cols <= radius) | (cols >= n - 1 - radius))
    wall = (rows == 0) | (rows == n - 1)
    return jnp.where(wall, 1, jnp.where(area, 0, grids)).astype(jnp.uint8)


_STEPS4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


def carve_cheapest_path(grid, radius: int):
    """Clear the footprints along the cheapest robot path from column 0 to column 29.
    grid uint8 [30, 30] -> uint8 [30, 30].

    A robot centre may sit on rows [1 + radius, 28 - radius] (its footprint, the square of
    side 2 * radius + 1, misses the walls); entering a centre costs 1 plus _CLEAR_COST per
    obstacle cell in its footprint. The cheapest 4-connected path (BARN's robot moves reach
    exactly the 4-connected C-space) comes from a Bellman-Ford relaxation (neighbour-min
    sweeps in a `lax.while_loop`: a priority-queue Dijkstra does not vectorise) and a
    backtrack; clearing every footprint on it makes the map solvable whatever the rest holds.
    """
    side = 2 * radius + 1
    counts = jax.lax.reduce_window(grid.astype(jnp.float32), 0.0, jax.lax.add, (side, side), (1, 1), "SAME")
    rows = jnp.arange(grid.shape[0])[:, None]
    centre_ok = (rows >= 1 + radius) & (rows <= grid.shape[0] - 2 - radius)
    cost = jnp.where(centre_ok, 1.0 + _CLEAR_COST * counts, jnp.inf)
    dist = _cheapest_from_left(cost)
    path = _backtrack(dist, jnp.argmin(dist[:, -1]))
    cleared = jax.lax.reduce_window(path, False, jax.lax.bitwise_or, (side, side), (1, 1), "SAME")
    return jnp.where(cleared, 0, grid).astype(grid.dtype)


def _neighbours4(x):
    """x [H, W] -> [4, H, W]: each cell's neighbour at each of _STEPS4 (inf off the grid)."""
    p = jnp.pad(x, 1, constant_values=jnp.inf)
    h, w = x.shape
    return jnp.stack([p[1 + dr:1 + dr + h, 1 + dc:1 + dc + w] for dr, dc in _STEPS4])


def _cheapest_from_left(cost):
    """Cheapest 4-connected path cost [H, W] to each cell from any cell of column 0 (both ends'
    costs included); inf where unreachable."""
    h, w = cost.shape
    dist = jnp.where(jnp.arange(w)[None, :] == 0, cost, jnp.inf)

    def sweep(carry):
        dist, _, i = carry
        new = jnp.minimum(dist, _neighbours4(dist).min(0) + cost)
        return new, jnp.any(new < dist), i + 1

    dist, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < h * w), sweep, (dist, True, 0))
    return dist


def _backtrack(dist, end_row):
    """bool [H, W]: the cells of a cheapest path, walked back from (end_row, W - 1) to column 0
    by always stepping to the cheapest neighbour (dist falls strictly, so the walk ends)."""
    h, w = dist.shape
    neighbours = _neighbours4(dist)
    steps = jnp.array(_STEPS4)

    def walk(carry):
        cell, path, _, i = carry
        path = path.at[cell[0], cell[1]].set(True)
        nxt = cell + steps[jnp.argmin(neighbours[:, cell[0], cell[1]])]
        return nxt, path, cell[1] == 0, i + 1

    start = (jnp.stack([end_row, w - 1]).astype(jnp.int32), jnp.zeros((h, w), bool), False, 0)
    _, path, _, _ = jax.lax.while_loop(lambda c: ~c[2] & (c[3] < h * w), walk, start)
    return path


# ---- the spec ---------------------------------------------------------------------------------


def check_reference(cfg, tasks):
    """A NavTask [n], n >= 1, whose grids pass `barn.check_grids` and can all be crossed by a
    robot of `cfg.barn.robot_radius_cells`, with finite start [n, 3], goal [n, 2], paths
    [n, MAX_PATH, 2] and path_length [n] in [1, MAX_PATH]."""
    arrays = ref_lib.check_batch(tasks, barn.NavTask, ("grid",), "nav")
    n = arrays["grid"].shape[0]
    try:
        barn.check_grids(arrays["grid"], require_solvable=True, robot_radius=cfg.barn.robot_radius_cells)
    except v.TaskError as e:
        raise v.TaskError(f"reference: {e}") from e
    ref_lib.check_numbers(arrays, {"start": (n, 3), "goal": (n, 2), "path": (n, barn.MAX_PATH, 2),
                                   "path_length": (n,)})
    lengths = arrays["path_length"]
    bad = np.flatnonzero((lengths < 1) | (lengths > barn.MAX_PATH))
    if bad.size:
        raise v.TaskError(f"reference.path_length: must be in [1, {barn.MAX_PATH}], got {lengths[bad[0]]} "
                          f"at index {int(bad[0])} ({bad.size} tasks out of range)")
    return tasks


def check_config(cfg) -> None:
    """The velocity actuators' time constant is mass / gain: its shortest randomised value must
    still hold the substep that NavEnvConfig checks against the nominal one."""
    from gacl_jax.envs.navigation import ACTUATOR_TIME_CONSTANT

    fastest = cfg.physics.motor[1] / cfg.physics.mass[0]
    substep = cfg.nav.control_dt / cfg.nav.substeps
    v.require(substep * fastest <= ACTUATOR_TIME_CONSTANT + 1e-9, "physics.motor",
              f"with nav, motor high / mass low = {fastest:.3g} shortens the actuator time constant to "
              f"{ACTUATOR_TIME_CONSTANT / fastest:.3g} s, below the substep nav.control_dt / nav.substeps = "
              f"{substep:.3g} s (explicit Euler); lower it or raise nav.substeps")


def draw_task(fig, position, task):
    """The occupancy grid as an image (obstacles black)."""
    ax = fig.add_subplot(*position)
    ax.imshow(np.asarray(task["grid"]), cmap="gray_r", vmin=0, vmax=1, origin="lower")
    ax.set_xticks([])
    ax.set_yticks([])
    return ax


def _make_env(cfg):
    from gacl_jax.envs.navigation import NavEnv

    return NavEnv(cfg.nav, barn_config=cfg.barn)


SPEC = domains.DomainSpec(
    make_env=_make_env,
    default_reference=lambda cfg, key, n: barn.generate(key, n, cfg.barn),
    check_reference=check_reference,
    difficulty=lambda cfg, tasks: jax.vmap(lambda g: barn.difficulty(g)["D_nav"])(tasks.grid),
    codec=lambda cfg: NavCodec(cfg.barn, cfg.vae.threshold, cfg.vae.iou_loss_weight,
                               carve=cfg.vae.unsolvable == "carve"),
    metrics=METRICS,
    check_config=check_config,
    draw_task=draw_task,
    controllers=("straight_line", "path_follower"),
)
