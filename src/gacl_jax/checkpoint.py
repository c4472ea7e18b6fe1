"""Checkpoints with orbax: atomic saves, checksums, a kept history, clear errors on bad folders.

Orbax writes each step into a temporary folder and renames it only once complete, so a save
that dies half-way leaves the previous checkpoint untouched (a failed save raises
`CheckpointError`; the leftover temporary folder is ignored and replaced by the next save);
`keep` > 1 keeps older steps as well. After orbax commits a step, `save` writes the SHA-256 of
every file in it to `checksums.sha256` there: a step is complete only once that file exists,
and every restore checks it first, so a truncated, overwritten or bit-flipped file is a
`CheckpointError` naming the file, never a silent load. `newest_good` finds the newest
step that passes. Steps only grow: saving a step at or below the newest one is an error,
never a silent skip (orbax's default). A checkpoint folder holds the train state (a pytree of
arrays) and JSON metadata (the resolved config, the package version, the step).
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import pathlib
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gacl_jax.validation import GaclError

CHECKSUM_FILE = "checksums.sha256"
SET_ASIDE_SUFFIX = ".damaged"


class CheckpointError(GaclError, RuntimeError):
    """A checkpoint folder is missing, corrupt, or does not match what is being restored."""


@contextlib.contextmanager
def _quiet():
    """Orbax logs each failure of its worker threads with a traceback (through absl); the
    `CheckpointError` raised here says it once."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _manager(directory: str | os.PathLike, keep: int = 3, create: bool = True) -> ocp.CheckpointManager:
    path = pathlib.Path(directory).absolute()
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
    return ocp.CheckpointManager(path, options=options)


def committed_steps(directory: str | os.PathLike) -> list[int]:
    """Every step orbax committed in `directory`, oldest first, complete or not (`steps`: those
    whose checksums were written too)."""
    path = pathlib.Path(directory)
    if not path.is_dir():
        return []
    with _quiet(), _manager(path, create=False) as mngr:
        return sorted(mngr.all_steps())


def save(directory: str | os.PathLike, step: int, state: Any, metadata: dict | None = None, keep: int = 3) -> None:
    """Write `state` (a pytree of arrays) and `metadata` (JSON-able) as checkpoint `step`, then
    its checksums.

    Steps at or above `step` that orbax committed but whose checksums were never written (a
    save killed between the two) are removed first. Raises `CheckpointError` when `step` is not
    above the newest checkpoint in `directory`, or when writing fails (the checkpoints already
    there stay intact and restorable)."""
    state = jax.device_get(state)
    step = int(step)
    path = pathlib.Path(directory)
    lead = jax.process_index() == 0
    if lead:
        for s in committed_steps(path):
            if s >= step and not (path / str(s) / CHECKSUM_FILE).exists():
                shutil.rmtree(path / str(s))
    try:
        with _quiet(), _manager(path, keep) as mngr:
            newest = mngr.latest_step()
            if newest is not None and step <= newest:
                raise CheckpointError(f"checkpoint folder {directory} already holds step {newest}; cannot save step "
                                      f"{step} (a folder of another run? resume it, or use a new folder)")
            mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                    meta=ocp.args.JsonSave(metadata or {})))
            mngr.wait_until_finished()
        if lead:
            _write_checksums(path / str(step))
    except CheckpointError:
        raise
    except Exception as e:  # orbax and the file system raise many types
        raise CheckpointError(f"saving checkpoint step {step} in {directory} failed ({type(e).__name__}: {_one_line(e)}); "
                              f"the checkpoints saved there before it are intact") from e


def _file_hashes(folder: pathlib.Path) -> dict[str, str]:
    hashes = {}
    for f in sorted(folder.rglob("*")):
        if f.is_file() and f.name != CHECKSUM_FILE:
            h = hashlib.sha256()
            with f.open("rb") as data:
                for block in iter(lambda: data.read(1 << 20), b""):
                    h.update(block)
            hashes[f.relative_to(folder).as_posix()] = h.hexdigest()
    return hashes


def _write_checksums(folder: pathlib.Path) -> None:
    text = "".join(f"{digest}  {name}\n" for name, digest in _file_hashes(folder).items())
    write_atomic(folder / CHECKSUM_FILE, text.encode())


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` so that a kill at any moment leaves the old file or the new one,
    never a part: a temporary file in the same folder, flushed to disk, renamed over `path`."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with tmp.open("wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # the rename itself, on file systems that allow it
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def verify(directory: str | os.PathLike, step: int) -> None:
    """`CheckpointError` unless every file of checkpoint `step` that its save listed is there
    with the SHA-256 it had when written (and the list itself exists)."""
    folder = pathlib.Path(directory) / str(int(step))
    try:
        lines = (folder / CHECKSUM_FILE).read_text().splitlines()
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {directory} step {step} has no {CHECKSUM_FILE}: "
                              "its save did not finish") from None
    expected = {}
    for line in lines:
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64:
            raise CheckpointError(f"checkpoint {directory} step {step} is damaged: {CHECKSUM_FILE} is unreadable")
        expected[name] = digest
    found = _file_hashes(folder)
    for name, digest in expected.items():
        if name not in found:
            raise CheckpointError(f"checkpoint {directory} step {step} is damaged: {name} is missing")
        if found[name] != digest:
            raise CheckpointError(f"checkpoint {directory} step {step} is damaged: {name} does not match "
                                  "its checksum")


def steps(directory: str | os.PathLike) -> list[int]:
    """The complete checkpoints in `directory` (saved and their checksums written), oldest
    first ([] if there are none); `restore` verifies the data."""
    path = pathlib.Path(directory)
    return [s for s in committed_steps(path) if (path / str(s) / CHECKSUM_FILE).exists()]


def restore_metadata(directory: str | os.PathLike, step: int | None = None) -> dict:
    """The JSON metadata of checkpoint `step` (default: the newest), checksums verified."""
    step = _pick_step(directory, step)
    verify(directory, step)
    try:
        with _quiet(), _manager(directory, create=False) as mngr:
            return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])
    except Exception as e:  # orbax raises many types for damaged folders
        raise CheckpointError(f"checkpoint {directory} step {step}: metadata unreadable ({type(e).__name__}: {_one_line(e)})") from e


def restore(directory: str | os.PathLike, template: Any, step: int | None = None) -> tuple[Any, dict]:
    """Restore checkpoint `step` (default: the newest) into the structure of `template`.

    Returns (state, metadata). Raises `CheckpointError` when the folder is missing or holds no
    complete checkpoint, when a file fails its checksum or the data are otherwise damaged, or
    when the stored arrays do not match the template's structure, shapes or dtypes (for example
    a checkpoint of another config).
    """
    step = _pick_step(directory, step)
    verify(directory, step)
    return _restore(directory, template, step)


def newest_good(directory: str | os.PathLike) -> tuple[int, list[tuple[int, str]]]:
    """(step, skipped): the newest checkpoint in `directory` that passes its checksums, and
    (step, why) of each newer one that did not (damaged, or its save did not finish), newest
    first. `CheckpointError` when none passes."""
    skipped = []
    for step in reversed(committed_steps(directory)):
        try:
            verify(directory, step)
        except CheckpointError as e:
            skipped.append((step, str(e)))
            continue
        return step, skipped
    if not skipped:
        raise CheckpointError(f"checkpoint folder {directory} holds no complete checkpoint")
    raise CheckpointError(f"no checkpoint in {directory} passes its checksums: "
                          + "; ".join(why for _, why in skipped))


def set_aside(directory: str | os.PathLike, step: int) -> pathlib.Path:
    """Rename checkpoint `step` to `<step>.damaged` (kept for inspection; orbax no longer sees
    it, so the step can be saved again); returns the new path."""
    folder = pathlib.Path(directory) / str(int(step))
    target, n = folder.with_name(folder.name + SET_ASIDE_SUFFIX), 1
    while target.exists():
        n += 1
        target = folder.with_name(f"{folder.name}{SET_ASIDE_SUFFIX}{n}")
    folder.rename(target)
    return target


def discard_after(directory: str | os.PathLike, step: int) -> list[int]:
    """Delete every checkpoint above `step` in `directory` (complete or not); returns their steps."""
    path = pathlib.Path(directory)
    gone = [s for s in committed_steps(path) if s > step]
    for s in gone:
        shutil.rmtree(path / str(s))
    return gone


def _restore(directory, template, step):
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, jax.device_get(template))
    # Arrays come back as stored (RestoreArgs without a dtype): orbax would otherwise cast them
    # to the template's dtypes silently, and `_check_matches` could not see the difference.
    as_stored = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), abstract)
    try:
        with _quiet(), _manager(directory, create=False) as mngr:
            out = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.PyTreeRestore(item=abstract, restore_args=as_stored), meta=ocp.args.JsonRestore()))
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {directory} step {step} cannot be restored: {type(e).__name__}: {_one_line(e)}. "
            "It may be damaged or written by a run with another config.") from e
    state = out["state"]
    _check_matches(template, state, directory, step)
    return state, dict(out["meta"])


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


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
