"""The reference set T_real: the real tasks that ground the curriculum and train the task VAE.

Navigation: `load_reference(path)` reads an .npz in the format of
shared/data/barn/README.md (key `grids` [n, 30, 30] uint8, 1 = obstacle; optional `paths`
[n, K, 2] (row, col) cells padded with -1 and `path_lengths` [n]); `generated_reference` is
the default when the user has no data: maps from BARN's own generator (`barn.generate`).
`load_terrain_reference(path)` reads the quadruped's (floor + ceiling heightmaps). Loading
validates everything outside jit and raises `TaskError` naming the problem. A reference set
given in memory is checked by its domain (`gacl_jax.domains.check_reference`), which starts
from `check_batch` and `check_numbers` here.
"""
from __future__ import annotations

import functools
import pathlib
import warnings
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import validation as v
from gacl_jax.tasks import barn


def generated_reference(key: jax.Array, n: int, config: barn.BarnConfig = barn.BarnConfig()) -> barn.NavTask:
    """n generated BARN maps as a reference set, NavTask [n] (`barn.generate`)."""
    return barn.generate(key, n, config)


def check_batch(tasks, kind: type, maps: tuple[str, ...], env: str) -> dict[str, np.ndarray]:
    """The first checks of a reference set given in memory (a domain's `check_reference` goes
    on from here): `tasks` is a `kind` batch whose `maps` fields are [n, H, W] with n >= 1.
    Returns every field as a numpy array; TaskError naming the field otherwise."""
    if not isinstance(tasks, kind):
        raise v.TaskError(f"reference: expected a {kind.__name__} batch for env {env!r}, got {type(tasks).__name__}")
    arrays = {name: np.asarray(value) for name, value in vars(tasks).items()}
    for name in maps:
        if arrays[name].ndim != 3:
            raise v.TaskError(f"reference.{name}: expected shape [n, H, W] (a batch of tasks), got {arrays[name].shape}")
    if arrays[maps[0]].shape[0] == 0:
        raise v.TaskError("reference: holds no tasks (n = 0)")
    return arrays


def check_numbers(arrays: dict[str, np.ndarray], shapes: dict[str, tuple]) -> None:
    """TaskError naming "reference.<field>" unless each field of `shapes` has exactly that shape
    and holds finite numbers."""
    for name, shape in shapes.items():
        a = arrays[name]
        if a.shape != shape:
            raise v.TaskError(f"reference.{name}: expected shape {list(shape)}, got {list(a.shape)}")
        if not np.issubdtype(a.dtype, np.number) or not np.isfinite(a).all():
            raise v.TaskError(f"reference.{name}: must be finite numbers, got dtype {a.dtype}"
                              + (f" with {int((~np.isfinite(a)).sum())} non-finite values" if a.dtype.kind == "f" else ""))


def _read_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    """All arrays of the .npz at `path`; TaskError naming the path when it is missing, empty,
    not an .npz (a zip archive of .npy files) or unreadable."""
    if not path.is_file():
        raise v.TaskError(f"reference file not found: {path}")
    if path.stat().st_size == 0:
        raise v.TaskError(f"{path}: cannot be read as an .npz file: the file is empty (0 bytes)")
    if not zipfile.is_zipfile(path):
        raise v.TaskError(f"{path}: cannot be read as an .npz file: it is not a zip archive (np.savez writes one)")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {name: f[name] for name in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise v.TaskError(f"{path}: cannot be read as an .npz file ({type(e).__name__}: {e})") from None


def load_reference(path, *, drop_unsolvable: bool = False,
                   robot_radius: int = barn.BarnConfig().robot_radius_cells) -> barn.NavTask:
    """The navigation reference set in the .npz at `path` -> NavTask [n].

    `grids` is required. The file's reference paths are used when it has `paths` and
    `path_lengths` (consecutive repeats of a cell merged: BARN lists the start twice); they
    must run through free cells in 8-neighbour steps from column 0 to column 29. Without
    them the paths are computed (`barn.make_tasks`). Maps a robot of `robot_radius` cells
    cannot cross raise `TaskError` listing their indices, or with `drop_unsolvable` are
    dropped with a warning that lists them.
    """
    path = pathlib.Path(path)
    arrays = _read_npz(path)
    if "grids" not in arrays:
        raise v.TaskError(f"{path}: missing key 'grids' (the file has {sorted(arrays)})")
    try:
        grids = barn.check_grids(arrays["grids"])
    except v.TaskError as e:
        raise v.TaskError(f"{path}: {e}") from e
    if grids.ndim != 3:
        raise v.TaskError(f"{path}: 'grids' must have shape [n, {barn.GRID_SIZE}, {barn.GRID_SIZE}], got {grids.shape}")
    if grids.shape[0] == 0:
        raise v.TaskError(f"{path}: 'grids' holds no maps")
    present = [name for name in ("paths", "path_lengths") if name in arrays]
    if len(present) == 1:
        raise v.TaskError(f"{path}: 'paths' and 'path_lengths' go together; the file has only {present[0]!r}")
    paths = _read_paths(arrays["paths"], arrays["path_lengths"], grids, path) if present else None

    solvable = np.asarray(jax.vmap(functools.partial(barn.is_solvable, robot_radius=robot_radius))(jnp.asarray(grids)))
    if not solvable.all():
        bad = np.flatnonzero(~solvable).tolist()
        message = (f"{path}: {len(bad)} of {len(grids)} maps have no path for a robot of radius {robot_radius} cells "
                   f"from column 0 to column {barn.GRID_SIZE - 1}: indices {bad}")
        if not drop_unsolvable:
            raise v.TaskError(message + " (drop_unsolvable=True drops them)")
        if not solvable.any():
            raise v.TaskError(message + "; no map is left")
        warnings.warn(message + "; dropped", stacklevel=2)
        grids = grids[solvable]
        paths = None if paths is None else (paths[0][solvable], paths[1][solvable])

    tasks = barn.make_tasks(jnp.asarray(grids), robot_radius=robot_radius)
    if paths is not None:
        tasks = tasks.replace(path=jnp.asarray(paths[0]), path_length=jnp.asarray(paths[1]))
    return tasks


def _read_paths(paths, lengths, grids: np.ndarray, path: pathlib.Path) -> tuple[np.ndarray, np.ndarray]:
    """Validated file paths -> (cells int32 [n, MAX_PATH, 2] padded with -1, lengths int32 [n])."""
    n = grids.shape[0]
    paths, lengths = np.asarray(paths), np.asarray(lengths)
    if paths.ndim != 3 or paths.shape[0] != n or paths.shape[2] != 2:
        raise v.TaskError(f"{path}: 'paths' must have shape [{n}, K, 2] ((row, col) cells of each of the {n} maps), "
                          f"got {paths.shape}")
    if lengths.shape != (n,):
        raise v.TaskError(f"{path}: 'path_lengths' must have shape [{n}], got {lengths.shape}")
    for name, array in (("paths", paths), ("path_lengths", lengths)):
        if not np.issubdtype(array.dtype, np.integer):
            raise v.TaskError(f"{path}: '{name}' must be integer, got {array.dtype}")
    out = np.full((n, barn.MAX_PATH, 2), -1, np.int32)
    out_lengths = np.zeros(n, np.int32)
    for i in range(n):
        length = int(lengths[i])
        if not 1 <= length <= paths.shape[1]:
            raise v.TaskError(f"{path}: path_lengths[{i}] = {length} is not in [1, {paths.shape[1]}]")
        cells = paths[i, :length].astype(np.int64)
        if ((cells < 0) | (cells >= barn.GRID_SIZE)).any():
            raise v.TaskError(f"{path}: paths[{i}] has cells off the {barn.GRID_SIZE} x {barn.GRID_SIZE} grid")
        cells = cells[np.r_[True, (np.diff(cells, axis=0) != 0).any(axis=1)]]  # merge repeated cells
        if (np.abs(np.diff(cells, axis=0)) > 1).any():
            raise v.TaskError(f"{path}: paths[{i}] is not a chain of 8-neighbour steps")
        if grids[i][cells[:, 0], cells[:, 1]].any():
            raise v.TaskError(f"{path}: paths[{i}] runs through obstacle cells")
        if cells[0, 1] != 0 or cells[-1, 1] != barn.GRID_SIZE - 1:
            raise v.TaskError(f"{path}: paths[{i}] must run from column 0 to column {barn.GRID_SIZE - 1}, "
                              f"got {tuple(cells[0])} to {tuple(cells[-1])}")
        if len(cells) > barn.MAX_PATH:
            raise v.TaskError(f"{path}: paths[{i}] has {len(cells)} cells, more than MAX_PATH = {barn.MAX_PATH}")
        out[i, :len(cells)] = cells
        out_lengths[i] = len(cells)
    return out, out_lengths


def load_terrain_reference(path, config=None):
    """The quadruped reference set in the .npz at `path` -> TerrainTask [n].

    Keys `floor` and `ceiling`, float [n, nx, ny] heights in metres on the `TerrainConfig` grid
    (`gacl_jax.tasks.terrain`). They are checked by `terrain.check_heightmaps` (a wrong shape,
    NaN/inf, a floor outside floor_range or a gap below min_clearance raise `TaskError` naming
    the file and the problem), then made into tasks by `terrain.make_tasks`, which flattens and
    clears the start area and sets start and goal.
    """
    from gacl_jax.tasks import terrain

    config = terrain.TerrainConfig() if config is None else config
    path = pathlib.Path(path)
    arrays = _read_npz(path)
    missing = [k for k in ("floor", "ceiling") if k not in arrays]
    if missing:
        raise v.TaskError(f"{path}: missing key(s) {missing} (the file has {sorted(arrays)})")
    try:
        floor, ceiling = terrain.check_heightmaps(arrays["floor"], arrays["ceiling"], config)
    except v.TaskError as e:
        raise v.TaskError(f"{path}: {e}") from e
    if floor.ndim != 3 or floor.shape[0] == 0:
        raise v.TaskError(f"{path}: 'floor' and 'ceiling' must have shape [n, {config.grid_shape[0]}, "
                          f"{config.grid_shape[1]}] with n >= 1, got {floor.shape}")
    return terrain.make_tasks(jnp.asarray(floor), jnp.asarray(ceiling), config)
