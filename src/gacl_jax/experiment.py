"""Running a training job: chunks of the jitted scan, progress, logs, checkpoints, resume.

`run(cfg, out_dir, ...)` trains `seeds` seeds together (vmap), `chunk` outer steps per call of
the compiled scan, so the accelerator runs uninterrupted between chunk boundaries. After each
chunk: one progress line (or a tqdm bar) with outer steps, SPS, return, success and
difficulty; the per-step metrics appended to `metrics.csv` (one row per outer step and seed)
and TensorBoard; every `checkpoint_every` chunks and at the end, an atomic orbax checkpoint.
`resume(out_dir)` continues a stopped run from its newest checkpoint and ends with the same
result as a run that was never stopped.

A run folder survives kills and damage: every file is written atomically (a temporary file
renamed over it) or appended to (metrics.csv, whose rows past the resumed checkpoint, a torn
last line included, are dropped on resume); checkpoints carry checksums and a resume falls
back to the newest one that passes, setting the others aside as `<step>.damaged`; `policy/`
catches up with the checkpoint a resume starts from. config.json is checked whole, the
reference set is copied into the folder and checked by its hash, and a run or resume holds the
folder's lock (run.lock) throughout.

Sweeps: `sweep={'field': 'curriculum.epsilon', 'values': [0.1, 0.25, 0.5]}` (a field of
`train.SWEEPABLE`) trains values x seeds runs in one vmapped program; metrics.csv gets a
`sweep_value` column, and `sweep_summary.json` the final step's mean and std over seeds per value.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime
import fcntl
import gzip
import hashlib
import importlib.metadata
import io
import json
import os
import pathlib
import socket
import subprocess
import sys
import time
from typing import Any

import jax
import numpy as np

import gacl_jax
from gacl_jax import checkpoint
from gacl_jax.config import Config, upgrade_fields
from gacl_jax.validation import ConfigError
from gacl_jax.train import check_hparams, make_train, sweep_field
from gacl_jax.validation import GaclError, positive, require

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
METRICS_ARCHIVE = "metrics.csv.gz"  # a finished run's metrics.csv gzipped, as benchmarks/data keeps them (`archive_metrics`)
ARCHIVE_DIGITS = 5  # significant digits of an archived metric (`archive_metrics`)
CHECKPOINT_DIR = "checkpoints"
SNAPSHOT_DIR = "snapshots"
POLICY_DIR = "policy"
POLICY_FILE = "policy.npz"  # a kept policy (export_policy): the students' weights without optimiser state
SWEEP_FILE = "sweep_summary.json"
REFERENCE_FILE = "reference.npz"
LOCK_FILE = "run.lock"
RECORDED_PACKAGES = ("jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "brax", "orbax-checkpoint", "numpy")
PROGRESS_KEYS = ("student/return", "student/success", "difficulty", "regret")


class NonFiniteError(GaclError, RuntimeError):
    """Training produced NaN or inf; the last good checkpoint stays in the run folder."""


class RunFolderError(GaclError, ValueError):
    """A run folder's files are incomplete, damaged or do not match each other."""


class NoRunFolderError(RunFolderError, FileNotFoundError):
    """A folder given as a run folder is missing or holds no config.json."""


class RunFolderExistsError(GaclError, FileExistsError):
    """A new run's folder already holds a run or the user's own files."""


class RunInUseError(GaclError, RuntimeError):
    """Another process holds the run folder's lock (it is training or resuming there)."""


# the fields of config.json that a resume reads: (types, what a value must satisfy)
RECORD_FIELDS = {"config": (dict,), "version": (str,), "seeds": (int,), "seed": (int,), "chunk": (int,),
                 "checkpoint_every": (int,), "reference": (str, type(None)), "reference_sha256": (str, type(None)),
                 "sweep": (dict, type(None))}


def save_run_config(out_dir: pathlib.Path, cfg: Config, seeds: int, seed: int, chunk: int,
                    checkpoint_every: int, reference: str | None, sweep: dict | None = None,
                    reference_sha256: str | None = None) -> None:
    """config.json (atomically): what a resume needs (RECORD_FIELDS), plus the versions of the
    packages and the git commit the run was made with (None where unknown)."""
    record = {"config": cfg.to_dict(), "version": gacl_jax.__version__, "seeds": seeds, "seed": seed,
              "chunk": chunk, "checkpoint_every": checkpoint_every, "reference": reference,
              "reference_sha256": reference_sha256, "sweep": sweep, "jax": jax.__version__,
              "backend": jax.default_backend(), "packages": _package_versions(), "git": _git_commit()}
    checkpoint.write_atomic(out_dir / CONFIG_FILE, json.dumps(record, indent=2, sort_keys=True).encode())


def _package_versions() -> dict[str, str | None]:
    versions = {}
    for name in RECORDED_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _git_commit() -> dict | None:
    """{'commit', 'dirty'} of the git checkout the package is imported from; None outside one
    (an installed package, no git)."""
    here = pathlib.Path(__file__).resolve()
    try:
        def git(*args):
            return subprocess.run(["git", "-C", str(here.parent), *args], capture_output=True, text=True,
                                  timeout=10, check=True).stdout

        git("ls-files", "--error-unmatch", here.name)  # the package's own file is tracked there
        commit = git("rev-parse", "HEAD").strip()
        dirty = bool(git("status", "--porcelain", "--untracked-files=no").strip())
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def load_run_config(out_dir: str | pathlib.Path) -> dict:
    """config.json of the run in `out_dir`, checked whole: NoRunFolderError (a FileNotFoundError)
    without one;
    RunFolderError naming the file and the field when it is not JSON, lacks a field of
    RECORD_FIELDS or of the config (a saved config is complete: nothing falls back to a
    default), or holds a value that a new run could not have written."""
    path = pathlib.Path(out_dir) / CONFIG_FILE
    if not path.exists():
        raise NoRunFolderError(f"{path} not found: not a gacl-jax run folder")
    try:
        record = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:
        raise RunFolderError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(record, dict):
        raise RunFolderError(f"{path}: expected a JSON object, got {type(record).__name__}")
    for name, types in RECORD_FIELDS.items():
        if name not in record:
            raise RunFolderError(f"{path}: field '{name}' is missing (a saved config.json is complete)")
        if not isinstance(record[name], types) or isinstance(record[name], bool):
            raise RunFolderError(f"{path}: {name}: expected {' or '.join(t.__name__ for t in types)}, "
                                 f"got {record[name]!r}")
    for name in ("seeds", "chunk", "checkpoint_every"):
        if record[name] < 1:
            raise RunFolderError(f"{path}: {name}: must be >= 1, got {record[name]}")
    if (record["reference"] is None) != (record["reference_sha256"] is None):
        raise RunFolderError(f"{path}: reference and reference_sha256 go together")
    missing = _missing_fields(Config, record["config"], "config.")
    if missing:
        raise RunFolderError(f"{path}: {', '.join(missing)} missing (a saved config is complete; nothing takes "
                             "a default)")
    try:
        cfg = Config.from_dict(record["config"])
        if record["sweep"] is not None:
            if check_sweep(cfg, record["sweep"]) != record["sweep"]:
                raise ConfigError(f"sweep: not as a run writes it: {record['sweep']}")
    except (ConfigError, KeyError, TypeError) as e:
        raise RunFolderError(f"{path}: {e}") from None
    return record


def _missing_fields(cls, d: dict, prefix: str) -> list[str]:
    """The dotted fields of dataclass `cls` (sections included) that the dict `d` lacks (fields
    under the names they had before they moved, and fields added since with the value older runs
    ran with, count: `config.upgrade_fields`)."""
    d = upgrade_fields(cls, d)
    missing = []
    for f in dataclasses.fields(cls):
        if f.name not in d:
            missing.append(prefix + f.name)
        elif isinstance(d[f.name], dict) and dataclasses.is_dataclass(f.default):
            missing += _missing_fields(type(f.default), d[f.name], f"{prefix}{f.name}.")
    return missing


@contextlib.contextmanager
def lock_run(out_dir: str | pathlib.Path):
    """Hold the run folder's lock (an exclusive `fcntl.flock` on run.lock, which the operating
    system releases when the holder ends, killed or not: a lock is never stale) for the block;
    RunInUseError naming the holder's pid, host and start time when another process holds it."""
    path = pathlib.Path(out_dir) / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise RunInUseError(f"{pathlib.Path(out_dir)} is in use by {holder}: wait until it ends or stop it, "
                            "then resume") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on host {socket.gethostname()} since "
                      f"{datetime.datetime.now().isoformat(timespec='seconds')}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def _lead_lock(out: pathlib.Path):
    """The run folder's lock in the first process (under jax.distributed every process runs the
    loop; the first writes the run's files)."""
    return lock_run(out) if jax.process_index() == 0 else contextlib.nullcontext()


def tasks_sha256(tasks: Any) -> str:
    """SHA-256 of a task batch's arrays (their paths in the pytree, dtypes, shapes and bytes)."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(tasks))[0]:
        a = np.ascontiguousarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def run(cfg: Config, out_dir: str | pathlib.Path, seeds: int = 1, seed: int = 0, chunk: int = 10,
        checkpoint_every: int = 1, reference: Any = None, reference_path: str | None = None,
        progress: bool = True, tensorboard: bool = True, stop_after_chunks: int | None = None,
        time_limit: float | None = None, sweep: dict | None = None) -> dict:
    """Train `cfg` for `seeds` seeds into `out_dir`; returns {'state', 'metrics_file', 'steps',
    'sweep'}.

    stop_after_chunks: stop early after that many chunks (as if killed; `resume` continues).
    time_limit: seconds; after the first chunk that ends past it, checkpoint and stop (`resume`
    continues).
    sweep: {'field': a SWEEPABLE field (or its last part), 'values': [v1, v2, ...]}: train every
    value with the same `seeds` seeds, values x seeds runs in one program (state and metrics:
    run r has value r // seeds and seed r % seeds).
    seeds, chunk and checkpoint_every must be integers > 0: `ConfigError` naming the argument
    otherwise, before anything is written or compiled.
    """
    for name, value in (("seeds", seeds), ("chunk", chunk), ("checkpoint_every", checkpoint_every)):
        positive(name, value, integer=True)
    out = pathlib.Path(out_dir)
    sweep = check_sweep(cfg, sweep)
    if reference is None and reference_path is not None:
        from gacl_jax.tasks.reference import load_reference

        reference = load_reference(reference_path)
    _check_new_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    with _lead_lock(out):
        _check_new_folder(out, LOCK_FILE)  # another run may have started there meanwhile
        digest = None
        if reference is not None:
            digest = tasks_sha256(reference)
            if reference_path is not None and jax.process_index() == 0:
                checkpoint.write_atomic(out / REFERENCE_FILE, pathlib.Path(reference_path).read_bytes())
        if jax.process_index() == 0:
            save_run_config(out, cfg, seeds, seed, chunk, checkpoint_every,
                            None if reference is None else str(reference_path or "<in memory>"), sweep, digest)
        return _loop(cfg, out, seeds, seed, chunk, checkpoint_every, reference, progress, tensorboard,
                     resume_step=None, stop_after_chunks=stop_after_chunks, time_limit=time_limit, sweep=sweep)


def _check_new_folder(out: pathlib.Path, *allowed: str) -> None:
    """RunFolderExistsError unless `out` is absent or holds nothing but `allowed`: a new run never
    writes into a folder that holds anything (a run, or the user's own files)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise RunFolderExistsError(f"{out} exists and is not a folder: train into a new folder")
    with contextlib.suppress(FileNotFoundError, RunFolderError):
        load_run_config(out)
        raise RunFolderExistsError(f"{out} already holds a run: continue it with resume / --resume {out}, "
                              "or train into a new folder")
    others = sorted(p.name for p in out.iterdir() if p.name not in allowed)
    if others:
        raise RunFolderExistsError(f"{out} is not empty and not a run folder (it holds {', '.join(others[:3])}"
                              f"{', ...' if len(others) > 3 else ''}): train into a new or empty folder; "
                              "nothing there was changed")


def resume(out_dir: str | pathlib.Path, reference: Any = None, progress: bool = True, tensorboard: bool = True,
           stop_after_chunks: int | None = None, time_limit: float | None = None) -> dict:
    """Continue the run in `out_dir` from its newest checkpoint that passes its checksums (the
    newer ones are set aside, each named in one printed line; without any checkpoint, from the
    start); metrics past it are dropped and `policy/` catches up with it.

    The run's config.json is checked whole (`load_run_config`) and must match the checkpoint's;
    the reference set is the copy in the run folder (or `reference`, for a run given one in
    memory), and must have the hash recorded when the run started. RunFolderError otherwise;
    RunInUseError while another process holds the folder."""
    out = pathlib.Path(out_dir)
    record = load_run_config(out)
    cfg = Config.from_dict(record["config"])
    with _lead_lock(out):
        reference = _run_reference(out, record, reference)
        step = _resume_step(out, cfg)
        return _loop(cfg, out, record["seeds"], record["seed"], record["chunk"], record["checkpoint_every"],
                     reference, progress, tensorboard, resume_step=step, stop_after_chunks=stop_after_chunks,
                     time_limit=time_limit, sweep=record["sweep"])


def _resume_step(out: pathlib.Path, cfg: Config) -> int:
    """The step a resume starts from: the newest checkpoint that passes its checksums (the newer
    ones set aside, one printed line each), 0 when the run never checkpointed. RunFolderError
    when config.json no longer matches that checkpoint's config."""
    folder = out / CHECKPOINT_DIR
    if not checkpoint.committed_steps(folder):
        print(f"{out}: no checkpoint yet; starting from outer step 0", flush=True)
        return 0
    step, skipped = checkpoint.newest_good(folder)
    for bad, why in skipped:
        where = checkpoint.set_aside(folder, bad) if jax.process_index() == 0 else folder / str(bad)
        print(f"skipped checkpoint step {bad} ({why}); set aside as {where.name}; resuming from step {step}",
              flush=True)
    saved, meta = json.loads(cfg.to_json()), checkpoint.restore_metadata(folder, step)
    if meta.get("config") != saved:
        raise RunFolderError(f"{out}: {CONFIG_FILE} differs from the config of checkpoint step {step} in "
                             f"{_differences(meta.get('config'), saved)}: was it edited?")
    return step


def _run_reference(out: pathlib.Path, record: dict, reference: Any) -> Any:
    """The reference set a resumed run trains on, checked against the hash in config.json."""
    expected = record["reference_sha256"]
    if expected is None:
        if reference is not None:
            raise RunFolderError(f"{out}: the run trains on the generated reference set; resume it without one")
        return None
    if reference is None:
        copy = out / REFERENCE_FILE
        if not copy.exists():
            raise RunFolderError(f"{out}: the run was given its reference set in memory "
                                 f"({record['reference']}) and holds no {REFERENCE_FILE}: pass the same set to resume")
        from gacl_jax.tasks.reference import load_reference

        reference = load_reference(copy)
    if tasks_sha256(reference) != expected:
        raise RunFolderError(f"{out}: the reference set differs from the one the run started with "
                             f"(sha256 {expected[:12]}..., recorded in {CONFIG_FILE}): resuming would change training")
    return reference


def check_sweep(cfg: Config, sweep: dict | None) -> dict | None:
    """The sweep with its field resolved (`sweep_field`) and values as floats; ConfigError for a
    field that cannot be swept, repeated or no values, or a value the field does not take."""
    if sweep is None:
        return None
    field = sweep_field(sweep["field"])
    values = [float(x) for x in sweep["values"]]
    require(len(values) >= 1 and len(set(values)) == len(values), field, f"a sweep needs distinct values, got {values}")
    check_hparams(cfg, {field: values})
    return {"field": field, "values": values}


def sweep_layout(seeds: int, seed: int, sweep: dict | None) -> tuple[jax.Array, dict, list | None]:
    """(keys [R, 2], hparams {field: float32 [R]} ({} without a sweep), value of each run [R] or
    None) for R = values x seeds runs: run r has value r // seeds and seed r % seeds, so every
    value trains the same seeds (paired comparisons)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    if sweep is None:
        return keys, {}, None
    per_run = [x for x in sweep["values"] for _ in range(seeds)]
    keys = jax.numpy.tile(keys, (len(sweep["values"]), 1))
    return keys, {sweep["field"]: jax.numpy.asarray(per_run, jax.numpy.float32)}, per_run


def _loop(cfg, out, seeds, seed, chunk, checkpoint_every, reference, progress, tensorboard, resume_step,
          stop_after_chunks, time_limit, sweep=None):
    started = time.perf_counter()
    train = make_train(cfg, reference=reference, verbose=progress)
    keys, hparams, run_values = sweep_layout(seeds, seed, sweep)
    runs = int(keys.shape[0])
    state = jax.jit(over_seeds(lambda kh: train.init(*kh), runs))((keys, hparams))
    done = 0
    if resume_step is not None:
        state, done = _resume_state(out, state, resume_step)

    run_chunk = {}

    def run_steps(s, n):
        if n not in run_chunk:
            run_chunk[n] = jax.jit(over_seeds(lambda st: train.run(st, n), runs), donate_argnums=0)
        return run_chunk[n](s)

    # under jax.distributed every process runs this loop; only the first writes the run's files
    # (metrics, snapshots, tensorboard), while all of them save checkpoints (orbax writes jointly)
    lead = jax.process_index() == 0
    writer = _tensorboard(out) if tensorboard and lead else None
    steps_per_outer = cfg.num_envs * cfg.rollout_steps * runs
    total = cfg.num_outer_steps
    bar = _progress_bar(total, done) if progress else None
    chunks_done = 0
    while done < total:
        n = min(chunk, total - done)
        t0 = time.perf_counter()
        state, metrics = run_steps(state, n)
        metrics = jax.device_get(metrics)
        elapsed = time.perf_counter() - t0
        if lead:
            _append_metrics(out / METRICS_FILE, metrics, done, seeds, run_values)
            _save_snapshot(out / SNAPSHOT_DIR, state.snapshot, done + n)
        if writer is not None:
            _write_tensorboard(writer, metrics, done)
        if float(np.max(np.asarray(state.nonfinite))) > 0:
            _raise_nonfinite(metrics, done, out)
        done += n
        chunks_done += 1
        sps = n * steps_per_outer / elapsed
        if bar is not None:
            bar.update(n)
            bar.set_postfix_str(_summary(metrics, sps))
        out_of_time = time_limit is not None and time.perf_counter() - started >= time_limit
        if chunks_done % checkpoint_every == 0 or done == total or out_of_time:
            meta = {"step": done, "config": cfg.to_dict(), "version": gacl_jax.__version__}
            checkpoint.save(out / CHECKPOINT_DIR, done, state, meta)
            checkpoint.save(out / POLICY_DIR, done, state.student, meta)  # a kill before it: resume catches up
        if out_of_time:
            print(f"time limit of {time_limit:.0f} s reached after {done} outer steps; checkpointed, "
                  f"continue with --resume {out}", flush=True)
            break
        if stop_after_chunks is not None and chunks_done >= stop_after_chunks:
            break
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    if sweep is not None and lead:
        checkpoint.write_atomic(out / SWEEP_FILE, json.dumps(sweep_summary(out / METRICS_FILE), indent=2).encode())
    return {"state": state, "metrics_file": out / METRICS_FILE, "steps": done, "sweep": sweep}


def _resume_state(out: pathlib.Path, state: Any, step: int) -> tuple[Any, int]:
    """(state, outer steps done) at checkpoint `step` (`state` itself for 0); metrics.csv is cut
    back to that step and policy/ brought to it."""
    meta = None
    if step:
        state, meta = checkpoint.restore(out / CHECKPOINT_DIR, state, step)
    if jax.process_index() == 0:
        _truncate_metrics(out / METRICS_FILE, step)
        _catch_up_policy(out / POLICY_DIR, step, state.student, meta)
    return state, step


def _differences(a: Any, b: Any, prefix: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        return ", ".join(_differences(a.get(k), b.get(k), f"{prefix}{k}.") for k in sorted(set(a) | set(b))
                         if a.get(k) != b.get(k))
    return prefix.rstrip(".") or "the config"


def _catch_up_policy(folder: pathlib.Path, done: int, student: Any, meta: dict | None) -> None:
    """policy/ ends at step `done` like the checkpoints a resume starts from: newer policy steps
    (of chunks being redone) are dropped, and a missing or damaged step `done` is saved again
    from `student` (a run killed between saving checkpoints/ and policy/)."""
    checkpoint.discard_after(folder, done)
    if meta is None:
        return
    if done in checkpoint.steps(folder):
        try:
            checkpoint.verify(folder, done)
            return
        except checkpoint.CheckpointError:
            pass
    checkpoint.discard_after(folder, done - 1)
    checkpoint.save(folder, done, student, meta)


def over_seeds(fn, seeds: int):
    """fn over a leading seed axis: `jax.vmap` for several seeds; for one seed the plain function
    with the axis added (exactly the numbers of an unbatched `train`, in a program without the
    batching)."""
    if seeds > 1:
        return jax.vmap(fn)

    def one(x):
        return jax.tree.map(lambda y: y[None], fn(jax.tree.map(lambda y: y[0], x)))

    return one


def _summary(metrics: dict, sps: float) -> str:
    parts = [f"SPS {sps:,.0f}"]
    for k in PROGRESS_KEYS:
        if k in metrics:
            parts.append(f"{k.split('/')[-1]} {float(np.mean(metrics[k][:, -1])):.3g}")
    return " ".join(parts)


def _raise_nonfinite(metrics: dict, done: int, out: pathlib.Path):
    """NonFiniteError naming the agents (student, antagonist, teacher: their `<agent>/nonfinite`
    flags) that went NaN/inf at the chunk's first bad outer step, that step as metrics.csv numbers
    it (`done` + 1 is the chunk's first), the runs (under vmap) and the newest checkpoint, which
    predates the fault (the last good one).
    Later steps are not used: NaN spreads from one agent to the others within a few steps."""
    bad = np.asarray(metrics["nonfinite"]) > 0  # [runs, n], carried: once set it stays set
    first = int(np.argmax(bad.any(axis=0)))
    runs = np.flatnonzero(bad[:, first])
    agents = sorted(k.split("/")[0] for k, v in metrics.items()
                    if k.endswith("/nonfinite") and (np.asarray(v)[runs, first] > 0).any()) or ["an unknown agent"]
    in_runs = f" in run(s) {runs.tolist()} of {bad.shape[0]}" if bad.shape[0] > 1 else ""
    kept = checkpoint.steps(out / CHECKPOINT_DIR)  # none is written once the flag is set
    last = (f"the newest checkpoint, step {kept[-1]}, is from before it: {out / CHECKPOINT_DIR}" if kept
            else "no checkpoint was written before it")
    raise NonFiniteError(f"non-finite loss, gradient or parameters in {' and '.join(agents)} at outer step "
                         f"{done + first + 1}{in_runs}; {last}")


def _progress_bar(total: int, initial: int):
    """A tqdm bar on a terminal; one line per chunk in a log (stderr not a terminal)."""
    if not sys.stderr.isatty():
        return _ChunkLines(total, initial)
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="outer step", dynamic_ncols=True)


class _ChunkLines:
    """tqdm's update / set_postfix_str / close as one printed line per chunk."""

    def __init__(self, total: int, initial: int):
        self.total, self.n, self.started = total, initial, time.perf_counter()

    def update(self, n: int) -> None:
        self.n += n

    def set_postfix_str(self, text: str) -> None:
        print(f"outer step {self.n}/{self.total} [{time.perf_counter() - self.started:.0f} s] {text}", flush=True)

    def close(self) -> None:
        pass


def _append_metrics(path: pathlib.Path, metrics: dict, start: int, seeds: int | None = None,
                    run_values: list | None = None) -> None:
    """One row per (outer step, run); metrics arrive as [runs, n]. A run's seed is r % seeds; a
    sweep (`run_values`: each run's value) adds the column `sweep_value`."""
    names = sorted(k for k, v in metrics.items() if np.ndim(v) == 2)
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["step", "seed", *(["sweep_value"] if run_values is not None else []), *names])
        runs, n = np.shape(metrics[names[0]])
        seeds = seeds or runs
        for i in range(n):
            for r in range(runs):
                value = [] if run_values is None else [_fmt(run_values[r])]
                w.writerow([start + i + 1, r % seeds, *value, *(_fmt(metrics[k][r, i]) for k in names)])


def sweep_summary(path: str | pathlib.Path) -> dict:
    """{value (as text): {metric: {'mean', 'std'}}} over the seeds of each swept value at the
    last outer step of the sweep's metrics.csv."""
    m = read_metrics(path)
    if "sweep_value" not in m:
        raise ValueError(f"{path}: not the metrics of a sweep (no sweep_value column)")
    last = m["step"] == m["step"].max()
    summary = {}
    for value in np.unique(m["sweep_value"][last]):
        rows = last & (m["sweep_value"] == value)
        summary[repr(float(value))] = {k: {"mean": float(np.mean(x[rows])), "std": float(np.std(x[rows]))}
                                       for k, x in m.items() if k not in ("step", "seed", "sweep_value")}
    return summary


def _save_snapshot(folder: pathlib.Path, snapshot: Any, step: int) -> None:
    """The tasks of the first seed's first slots at `step`, as snapshots/step_XXXXXXXX.npz."""
    folder.mkdir(exist_ok=True)
    arrays = {k: np.asarray(v)[0] for k, v in vars(jax.device_get(snapshot)).items()}
    data = io.BytesIO()
    np.savez_compressed(data, **arrays)
    checkpoint.write_atomic(folder / f"step_{step:08d}.npz", data.getvalue())


def load_snapshots(out_dir: str | pathlib.Path) -> dict[int, dict[str, np.ndarray]]:
    """{step: {field: array [k, ...]}} of the tasks kept after each chunk."""
    out = {}
    for f in sorted((pathlib.Path(out_dir) / SNAPSHOT_DIR).glob("step_*.npz")):
        with np.load(f) as z:
            out[int(f.stem.split("_")[1])] = {k: z[k] for k in z.files}
    return out


def _fmt(x) -> str:
    """The shortest text that reads back as the same value of its own float type: a float32 metric
    takes at most 9 significant digits, not float64's 17 (a third fewer bytes gzipped), and loses
    nothing; integers and bools as floats (`1.0`), non-finite values as `nan`, `inf`, `-inf`."""
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    return str(x[()])


def _truncate_metrics(path: pathlib.Path, step: int) -> None:
    """Keep metrics.csv's header and its rows up to outer step `step`, byte for byte; a torn last
    line (a kill mid-append) goes too. Rewritten atomically: a kill leaves the old file or the
    new one. A file without a header (killed as it was created) is removed."""
    if not path.exists():
        return
    lines = path.read_bytes().splitlines(keepends=True)
    if lines and not lines[-1].endswith(b"\n"):
        lines.pop()
    if not lines:
        path.unlink()
        return
    kept = [lines[0]]
    for i, line in enumerate(lines[1:], start=2):
        try:
            row_step = int(line.split(b",", 1)[0])
        except ValueError:
            raise RunFolderError(f"{path}: line {i} is not a metrics row: {line[:80]!r}") from None
        if row_step <= step:
            kept.append(line)
    checkpoint.write_atomic(path, b"".join(kept))


def archive_metrics(source: str | pathlib.Path, dest: str | pathlib.Path, digits: int = ARCHIVE_DIGITS) -> pathlib.Path:
    """Write metrics.csv `source` (or its gzip, a path ending in .gz) to `dest` as a gzip whose
    values keep `digits` significant digits: an integral value (step, seed, env step counts,
    episodes) is written whole, NaN and inf as they were, any other as `%.{digits}g`. What
    benchmarks/data commits for every run: the tree travels to the device under a size limit,
    and five digits take fewer bytes than float32's shortest repr (up to nine) while every
    curve and statistic the analysis tools draw stays the same at the precision they print
    (RESULTS.md, session 22). The header and row order are kept; `dest` is written atomically (a
    fixed gzip mtime, so the same metrics give the same bytes). ValueError naming the line for
    a cell that is not a number."""
    source, dest = pathlib.Path(source), pathlib.Path(dest)
    with _open_metrics(source) as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{source}: empty, not a metrics.csv")
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(rows[0])
    for line, row in enumerate(rows[1:], start=2):
        try:
            values = [float(cell) for cell in row]
        except ValueError:
            raise ValueError(f"{source}: line {line} holds a cell that is not a number: {row[:6]!r}") from None
        writer.writerow([cell if not np.isfinite(x) else _archived(x, digits) for cell, x in zip(row, values)])
    checkpoint.write_atomic(dest, gzip.compress(out.getvalue().encode(), compresslevel=9, mtime=0))
    return dest


def _archived(x: float, digits: int) -> str:
    """Finite `x` as `archive_metrics` writes it: rounded to `digits` significant digits unless
    integral, then written whole when the rounded value is integral. Rounding first makes
    archiving its own output change nothing (1.2346e+08, read back, is integral)."""
    value = x if x.is_integer() else float(f"{x:.{digits}g}")
    return str(int(value)) if value.is_integer() and abs(value) < 2 ** 53 else f"{value:.{digits}g}"


def find_metrics(folder: str | pathlib.Path) -> pathlib.Path:
    """The metrics of run folder `folder`: its metrics.csv, else its gzipped copy metrics.csv.gz."""
    folder = pathlib.Path(folder)
    for name in (METRICS_FILE, METRICS_ARCHIVE):
        if (folder / name).is_file():
            return folder / name
    raise FileNotFoundError(f"{folder} holds neither {METRICS_FILE} nor {METRICS_ARCHIVE}: not a run folder, "
                            "or a run with no outer step yet")


def _open_metrics(path: str | pathlib.Path):
    """metrics.csv, or its gzip (a path ending in .gz), opened as text for csv.reader."""
    return (gzip.open if str(path).endswith(".gz") else open)(path, "rt", newline="")


def read_metrics(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """metrics.csv (or its gzip, a path ending in .gz) -> {column: array [rows]}."""
    with _open_metrics(path) as f:
        rows = list(csv.reader(f))
    header, body = rows[0], np.array(rows[1:], dtype=float)
    return {h: body[:, i] for i, h in enumerate(header)}


def _tensorboard(out: pathlib.Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional: CSV always works
        return None
    return SummaryWriter(str(out / "tensorboard"))


def _write_tensorboard(writer, metrics: dict, start: int) -> None:
    for k, v in metrics.items():
        if np.ndim(v) != 2:
            continue
        mean = np.asarray(v).mean(0)
        for i, x in enumerate(mean):
            if np.isfinite(x):  # NaN marks "no such slot this step" (e.g. no grounded task)
                writer.add_scalar(k, float(x), start + i + 1)


def load_agents(out_dir: str | pathlib.Path) -> tuple[Config, Any]:
    """(config, student agent states with a leading seed axis) from the newest policy
    checkpoint of the run in `out_dir` (a sweep's: one per run, value-major, see `sweep_layout`);
    RunFolderError when policy/ is behind checkpoints/ (a run stopped between the two saves)."""
    from gacl_jax import domains
    from gacl_jax.agents import networks, ppo

    out = pathlib.Path(out_dir)
    record = load_run_config(out)
    cfg = Config.from_dict(record["config"])
    trained, kept = checkpoint.steps(out / CHECKPOINT_DIR), checkpoint.steps(out / POLICY_DIR)
    if trained and (not kept or kept[-1] < trained[-1]):
        raise RunFolderError(f"{out}: {POLICY_DIR}/ holds step {kept[-1] if kept else 'none'} but "
                             f"{CHECKPOINT_DIR}/ step {trained[-1]} (the run stopped between the two saves): "
                             f"resume it (run.py --resume {out}) to bring {POLICY_DIR}/ up to date")
    env = domains.make_env(cfg)
    network = networks.make_network(cfg.student, env.action_size)
    sweep = record.get("sweep")
    keys = jax.random.split(jax.random.PRNGKey(0), record["seeds"] * (len(sweep["values"]) if sweep else 1))
    template = jax.vmap(lambda k: ppo.init_agent(cfg.student, network, k, env.observation_size))(keys)
    if not kept and (out / POLICY_FILE).is_file():
        return cfg, _read_kept_policy(out / POLICY_FILE, template)
    agents, _ = checkpoint.restore(out / POLICY_DIR, template)
    return cfg, agents


_KEPT = ("params", "obs_stats")  # the parts of each student's AgentState that a kept policy holds


def _is_critic(leaf_name: str) -> bool:
    """Whether a leaf (a `keystr` path under _KEPT) belongs to the critic (networks.ActorCritic's
    critic_* layers), which a kept policy leaves out."""
    return "['critic_" in leaf_name


def export_policy(out_dir: str | pathlib.Path, dest: str | pathlib.Path, seeds=(0, 1, 2)) -> pathlib.Path:
    """Keep the final students of `seeds` of the run in `out_dir` as a small folder that
    `load_policy` / `load_agents` and experiments/evaluate.py read like a run: `dest`/config.json
    (the run's, with `seeds` = how many are kept and `kept_seeds` = which) and `dest`/policy.npz
    (what acting needs: the actor's parameters, with any shared torso, and the observation
    statistics, float32; not the critic, its value-target statistics or the optimiser state, which
    only training reads: half the size of the parameters, so that kept students fit the device's
    carried tree). Returns `dest`."""
    out, dest = pathlib.Path(out_dir), pathlib.Path(dest)
    record = load_run_config(out)
    _, agents = load_agents(out)
    count = jax.tree.leaves(agents)[0].shape[0]
    seeds = [int(s) for s in seeds]
    require(len(seeds) > 0 and all(0 <= s < count for s in seeds) and len(set(seeds)) == len(seeds), "seeds",
            f"must be distinct seed indices in [0, {count}), got {seeds}")
    require(record.get("sweep") is None, "seeds", "a sweep's runs are not kept by export_policy (one value per folder)")
    chosen = jax.tree.map(lambda x: np.asarray(x)[seeds], {k: getattr(agents, k) for k in _KEPT})
    arrays = {name: leaf for path, leaf in jax.tree_util.tree_flatten_with_path(chosen)[0]
              if not _is_critic(name := jax.tree_util.keystr(path))}
    dest.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    checkpoint.write_atomic(dest / POLICY_FILE, buffer.getvalue())
    kept_record = {**record, "seeds": len(seeds), "kept_seeds": seeds, "kept_from": str(out)}
    checkpoint.write_atomic(dest / CONFIG_FILE, json.dumps(kept_record, indent=2, sort_keys=True).encode())
    return dest


def _read_kept_policy(path: pathlib.Path, template):
    """A kept policy.npz into `template` (agent states with a seed axis); RunFolderError naming
    the file when its arrays do not fit the config's network."""
    chosen = {k: getattr(template, k) for k in _KEPT}
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {name: f[name] for name in f.files}
    except (OSError, ValueError) as e:
        raise RunFolderError(f"{path}: cannot be read as a kept policy ({e})") from e
    leaves, treedef = jax.tree_util.tree_flatten_with_path(chosen)
    filled = []
    for key_path, leaf in leaves:
        name = jax.tree_util.keystr(key_path)
        if _is_critic(name) and name not in arrays:
            filled.append(leaf)  # not kept: the template's initial critic (acting never reads it)
            continue
        if name not in arrays or arrays[name].shape != leaf.shape:
            found = arrays[name].shape if name in arrays else "nothing"
            raise RunFolderError(f"{path}: {name} should be {tuple(leaf.shape)} for the config beside it, found {found}")
        filled.append(jax.numpy.asarray(arrays[name], leaf.dtype))
    return template.replace(**jax.tree_util.tree_unflatten(treedef, filled))


def load_policy(out_dir: str | pathlib.Path, seed: int = 0, deterministic: bool = True):
    """A jittable `policy(obs [..., obs_size]) -> action [..., action_size]` (in [-1, 1]) from the
    newest checkpoint of the run in `out_dir`, for seed index `seed` (in a sweep: the run index);
    the mean action unless `deterministic=False` (then `policy(obs, key)` samples).

    A recurrent student (student.recurrent != "none"): `policy(obs, hidden) -> (action, hidden)`
    (`policy(obs, hidden, key)` when sampling), starting from `policy.zero_hidden(batch_shape)`
    (zeros [*batch_shape, recurrent_size]); zero the hidden state again at every episode start.
    An observation whose last axis is not the env's observation size (`policy.observation_size`;
    `policy.action_size` the action's) raises ValueError."""
    from gacl_jax import domains
    from gacl_jax.agents import networks, ppo

    cfg, agents = load_agents(out_dir)
    seeds = jax.tree.leaves(agents)[0].shape[0]
    if not 0 <= seed < seeds:
        raise ValueError(f"seed must be in [0, {seeds}), got {seed}")
    agent = jax.tree.map(lambda x: x[seed], agents)
    env = domains.make_env(cfg)
    network = networks.make_network(cfg.student, env.action_size)

    def check(obs):
        if jax.numpy.shape(obs)[-1:] != (env.observation_size,):
            raise ValueError(f"policy: obs must have shape [..., {env.observation_size}] (the {cfg.env} env's "
                             f"observation), got {list(jax.numpy.shape(obs))}")

    if network.is_recurrent:
        def policy(obs, hidden, key=None):
            check(obs)
            action, _, _, hidden = ppo.act(cfg.student, network, agent, obs,
                                           jax.random.PRNGKey(0) if deterministic else key,
                                           deterministic=deterministic, hidden=hidden)
            return jax.numpy.clip(action, -1.0, 1.0), hidden

        policy.zero_hidden = network.zero_hidden
    elif deterministic:
        def policy(obs):
            check(obs)
            action, _, _ = ppo.act(cfg.student, network, agent, obs, jax.random.PRNGKey(0), deterministic=True)
            return jax.numpy.clip(action, -1.0, 1.0)
    else:
        def policy(obs, key):
            check(obs)
            action, _, _ = ppo.act(cfg.student, network, agent, obs, key)
            return jax.numpy.clip(action, -1.0, 1.0)
    policy.observation_size, policy.action_size = env.observation_size, env.action_size
    return policy
