"""Checkpoints with orbax: atomic saves, a kept history, clear errors on bad folders.

Orbax writes each step into a temporary folder and renames it only once complete, so a save
that dies half-way leaves the previous checkpoint untouched (a failed save raises
`CheckpointError`; the leftover temporary folder is ignored and replaced by the next save);
`keep` > 1 keeps older steps as well. Steps only grow: saving a step at or below the newest one
is an error, never a silent skip (orbax's default). A checkpoint folder holds the train state
(a pytree of arrays) and JSON metadata (the resolved config, the package version, the step).
"""
from __future__ import annotations

import os
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gacl_jax.validation import GaclError


class CheckpointError(GaclError, RuntimeError):
    """A checkpoint folder is missing, corrupt, or does not match what is being restored."""


def _manager(directory: str | os.PathLike, keep: int = 3, create: bool = True) -> ocp.CheckpointManager:
    path = pathlib.Path(directory).absolute()
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
    return ocp.CheckpointManager(path, options=options)


def save(directory: str | os.PathLike, step: int, state: Any, metadata: dict | None = None, keep: int = 3) -> None:
    """Write `state` (a pytree of arrays) and `metadata` (JSON-able) as checkpoint `step`.

    Raises `CheckpointError` when `step` is not above the newest checkpoint in `directory`, or
    when writing fails (the checkpoints already there stay intact and restorable)."""
    state = jax.device_get(state)
    step = int(step)
    with _manager(directory, keep) as mngr:
        newest = mngr.latest_step()
        if newest is not None and step <= newest:
            raise CheckpointError(f"checkpoint folder {directory} already holds step {newest}; cannot save step {step} "
                                  "(a folder of another run? resume it, or use a new folder)")
        try:
            mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                    meta=ocp.args.JsonSave(metadata or {})))
            mngr.wait_until_finished()
        except Exception as e:  # orbax and the file system raise many types
            raise CheckpointError(f"saving checkpoint step {step} in {directory} failed ({type(e).__name__}: {e}); "
                                  f"the checkpoints there before it are intact") from e


def steps(directory: str | os.PathLike) -> list[int]:
    """The complete checkpoints in `directory`, oldest first ([] if there are none)."""
    path = pathlib.Path(directory)
    if not path.is_dir():
        return []
    with _manager(path, create=False) as mngr:
        return sorted(mngr.all_steps())


def restore_metadata(directory: str | os.PathLike, step: int | None = None) -> dict:
    """The JSON metadata of checkpoint `step` (default: the newest)."""
    step = _pick_step(directory, step)
    try:
        with _manager(directory, create=False) as mngr:
            return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
    except Exception as e:  # orbax raises many types for damaged folders
        raise CheckpointError(f"checkpoint {directory} step {step}: metadata unreadable ({type(e).__name__}: {e})") from e


def restore(directory: str | os.PathLike, template: Any, step: int | None = None) -> tuple[Any, dict]:
    """Restore checkpoint `step` (default: the newest) into the structure of `template`.

    Returns (state, metadata). Raises `CheckpointError` when the folder is missing or holds no
    complete checkpoint, when the data are damaged, or when the stored arrays do not match the
    template's structure, shapes or dtypes (for example a checkpoint of another config).
    """
    step = _pick_step(directory, step)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, jax.device_get(template))
    # Arrays come back as stored (RestoreArgs without a dtype): orbax would otherwise cast them
    # to the template's dtypes silently, and `_check_matches` could not see the difference.
    as_stored = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), abstract)
    try:
        with _manager(directory, create=False) as mngr:
            out = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.PyTreeRestore(item=abstract, restore_args=as_stored), meta=ocp.args.JsonRestore()))
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {directory} step {step} cannot be restored: {type(e).__name__}: {e}. "
            "It may be damaged or written by a run with another config.") from e
    state = out["state"]
    _check_matches(template, state, directory, step)
    return state, dict(out["meta"])


def _pick_step(directory, step):
    path = pathlib.Path(directory)
    if not path.is_dir():
        raise CheckpointError(f"checkpoint folder {path} does not exist")
    available = steps(path)
    if not available:
        raise CheckpointError(f"checkpoint folder {path} holds no complete checkpoint")
    if step is None:
        return available[-1]
    if step not in available:
        raise CheckpointError(f"checkpoint folder {path} has no step {step}; it has {available}")
    return step


def _check_matches(template, restored, directory, step):
    t_leaves, t_def = jax.tree_util.tree_flatten_with_path(template)
    r_leaves, r_def = jax.tree_util.tree_flatten_with_path(restored)
    if t_def != r_def:
        raise CheckpointError(f"checkpoint {directory} step {step} has another structure than expected")
    for (path, a), (_, b) in zip(t_leaves, r_leaves):
        if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise CheckpointError(
                f"checkpoint {directory} step {step}: {jax.tree_util.keystr(path) or 'the state'} is "
                f"{np.asarray(b).dtype}{list(np.shape(b))}, expected {np.asarray(a).dtype}{list(np.shape(a))} "
                "(a checkpoint of another config?)")
