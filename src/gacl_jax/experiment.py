"""Running a training job: chunks of the jitted scan, progress, logs, checkpoints, resume.

`run(cfg, out_dir, ...)` trains `seeds` seeds together (vmap), `chunk` outer steps per call of
the compiled scan, so the accelerator runs uninterrupted between chunk boundaries. After each
chunk: one progress line (or a tqdm bar) with outer steps, SPS, return, success and
difficulty; the per-step metrics appended to `metrics.csv` (one row per outer step and seed)
and TensorBoard; every `checkpoint_every` chunks and at the end, an atomic orbax checkpoint.
`resume(out_dir)` continues a stopped run from its newest checkpoint and ends with the same
result as a run that was never stopped.
"""
from __future__ import annotations

import csv
import json
import math
import pathlib
import sys
import time
from typing import Any

import jax
import numpy as np

import gacl_jax
from gacl_jax import checkpoint
from gacl_jax.config import Config
from gacl_jax.train import make_train

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_DIR = "checkpoints"
SNAPSHOT_DIR = "snapshots"
POLICY_DIR = "policy"
PROGRESS_KEYS = ("student/return", "student/success", "difficulty", "regret")


class NonFiniteError(RuntimeError):
    """Training produced NaN or inf; the last good checkpoint stays in the run folder."""


def save_run_config(out_dir: pathlib.Path, cfg: Config, seeds: int, seed: int, chunk: int,
                    checkpoint_every: int, reference: str | None) -> None:
    record = {"config": cfg.to_dict(), "version": gacl_jax.__version__, "seeds": seeds, "seed": seed,
              "chunk": chunk, "checkpoint_every": checkpoint_every, "reference": reference,
              "jax": jax.__version__, "backend": jax.default_backend()}
    (out_dir / CONFIG_FILE).write_text(json.dumps(record, indent=2, sort_keys=True))


def load_run_config(out_dir: str | pathlib.Path) -> dict:
    path = pathlib.Path(out_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: not a gacl-jax run folder")
    return json.loads(path.read_text())


def run(cfg: Config, out_dir: str | pathlib.Path, seeds: int = 1, seed: int = 0, chunk: int = 10,
        checkpoint_every: int = 1, reference: Any = None, reference_path: str | None = None,
        progress: bool = True, tensorboard: bool = True, stop_after_chunks: int | None = None,
        time_limit: float | None = None) -> dict:
    """Train `cfg` for `seeds` seeds into `out_dir`; returns {'state', 'metrics_file', 'steps'}.

    stop_after_chunks: stop early after that many chunks (as if killed; `resume` continues).
    time_limit: seconds; after the first chunk that ends past it, checkpoint and stop (`resume`
    continues).
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_run_config(out, cfg, seeds, seed, chunk, checkpoint_every, reference_path)
    (out / METRICS_FILE).unlink(missing_ok=True)
    return _loop(cfg, out, seeds, seed, chunk, checkpoint_every, reference, progress, tensorboard,
                 start_state=None, stop_after_chunks=stop_after_chunks, time_limit=time_limit)


def resume(out_dir: str | pathlib.Path, reference: Any = None, progress: bool = True, tensorboard: bool = True,
           stop_after_chunks: int | None = None, time_limit: float | None = None) -> dict:
    """Continue the run in `out_dir` from its newest checkpoint (metrics past it are dropped)."""
    out = pathlib.Path(out_dir)
    record = load_run_config(out)
    cfg = Config.from_dict(record["config"])
    if reference is None and record.get("reference"):
        from gacl_jax.tasks.reference import load_reference

        reference = load_reference(record["reference"])
    return _loop(cfg, out, record["seeds"], record["seed"], record["chunk"], record["checkpoint_every"], reference,
                 progress, tensorboard, start_state="resume", stop_after_chunks=stop_after_chunks,
                 time_limit=time_limit)


def _loop(cfg, out, seeds, seed, chunk, checkpoint_every, reference, progress, tensorboard, start_state,
          stop_after_chunks, time_limit):
    started = time.perf_counter()
    train = make_train(cfg, reference=reference, verbose=progress)
    keys = jax.random.split(jax.random.PRNGKey(seed), seeds)
    state = jax.jit(over_seeds(train.init, seeds))(keys)
    done = 0
    if start_state == "resume":
        state, meta = checkpoint.restore(out / CHECKPOINT_DIR, state)
        done = int(meta["step"])
        _truncate_metrics(out / METRICS_FILE, done)

    run_chunk = {}

    def run_steps(s, n):
        if n not in run_chunk:
            run_chunk[n] = jax.jit(over_seeds(lambda st: train.run(st, n), seeds), donate_argnums=0)
        return run_chunk[n](s)

    writer = _tensorboard(out) if tensorboard else None
    steps_per_outer = cfg.num_envs * cfg.rollout_steps * seeds
    total = cfg.num_outer_steps
    bar = _progress_bar(total, done) if progress else None
    chunks_done = 0
    while done < total:
        n = min(chunk, total - done)
        t0 = time.perf_counter()
        state, metrics = run_steps(state, n)
        metrics = jax.device_get(metrics)
        elapsed = time.perf_counter() - t0
        _append_metrics(out / METRICS_FILE, metrics, done)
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
            checkpoint.save(out / POLICY_DIR, done, state.student, meta)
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
    return {"state": state, "metrics_file": out / METRICS_FILE, "steps": done}


def over_seeds(fn, seeds: int):
    """fn over a leading seed axis: `jax.vmap` for several seeds; for one seed the plain function
    with the axis added (same numbers, and it avoids a hang of vmapped runs seen on the CPU)."""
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
    flags = {k: np.asarray(v) for k, v in metrics.items() if k.endswith("nonfinite")}
    culprit = [k.split("/")[0] for k, v in flags.items() if k != "nonfinite" and v.max() > 0] or ["unknown agent"]
    first = int(np.argmax(np.asarray(metrics["nonfinite"]).max(0) > 0))
    raise NonFiniteError(f"non-finite loss, gradient or parameters in {', '.join(sorted(set(culprit)))} at outer "
                         f"step {done + first}; the last good checkpoint is in {out / CHECKPOINT_DIR}")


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


def _append_metrics(path: pathlib.Path, metrics: dict, start: int) -> None:
    """One row per (outer step, seed); metrics arrive as [seeds, n]."""
    names = sorted(k for k, v in metrics.items() if np.ndim(v) == 2)
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.writer(f)
        if new:
            w.writerow(["step", "seed", *names])
        seeds, n = np.shape(metrics[names[0]])
        for i in range(n):
            for s in range(seeds):
                w.writerow([start + i + 1, s, *(_fmt(metrics[k][s, i]) for k in names)])


def _save_snapshot(folder: pathlib.Path, snapshot: Any, step: int) -> None:
    """The tasks of the first seed's first slots at `step`, as snapshots/step_XXXXXXXX.npz."""
    folder.mkdir(exist_ok=True)
    arrays = {k: np.asarray(v)[0] for k, v in vars(jax.device_get(snapshot)).items()}
    np.savez_compressed(folder / f"step_{step:08d}.npz", **arrays)


def load_snapshots(out_dir: str | pathlib.Path) -> dict[int, dict[str, np.ndarray]]:
    """{step: {field: array [k, ...]}} of the tasks kept after each chunk."""
    out = {}
    for f in sorted((pathlib.Path(out_dir) / SNAPSHOT_DIR).glob("step_*.npz")):
        with np.load(f) as z:
            out[int(f.stem.split("_")[1])] = {k: z[k] for k in z.files}
    return out


def _fmt(x) -> str:
    x = float(x)
    return repr(x) if math.isfinite(x) else str(x)


def _truncate_metrics(path: pathlib.Path, step: int) -> None:
    if not path.exists():
        return
    with path.open() as f:
        rows = list(csv.reader(f))
    kept = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= step]
    with path.open("w", newline="") as f:
        csv.writer(f).writerows(kept)


def read_metrics(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """metrics.csv -> {column: array [rows]}."""
    with open(path) as f:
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
    checkpoint of the run in `out_dir`."""
    from gacl_jax import domains
    from gacl_jax.agents import networks, ppo

    out = pathlib.Path(out_dir)
    record = load_run_config(out)
    cfg = Config.from_dict(record["config"])
    env = domains.make_env(cfg)
    network = networks.make_network(cfg.student, env.action_size)
    keys = jax.random.split(jax.random.PRNGKey(0), record["seeds"])
    template = jax.vmap(lambda k: ppo.init_agent(cfg.student, network, k, env.observation_size))(keys)
    agents, _ = checkpoint.restore(out / POLICY_DIR, template)
    return cfg, agents


def load_policy(out_dir: str | pathlib.Path, seed: int = 0, deterministic: bool = True):
    """A jittable `policy(obs [..., obs_size]) -> action [..., action_size]` (in [-1, 1]) from the
    newest checkpoint of the run in `out_dir`, for seed index `seed`; the mean action unless
    `deterministic=False` (then `policy(obs, key)` samples)."""
    from gacl_jax import domains
    from gacl_jax.agents import networks, ppo

    cfg, agents = load_agents(out_dir)
    seeds = jax.tree.leaves(agents)[0].shape[0]
    if not 0 <= seed < seeds:
        raise ValueError(f"seed must be in [0, {seeds}), got {seed}")
    agent = jax.tree.map(lambda x: x[seed], agents)
    network = networks.make_network(cfg.student, domains.make_env(cfg).action_size)

    if deterministic:
        def policy(obs):
            action, _, _ = ppo.act(cfg.student, network, agent, obs, jax.random.PRNGKey(0), deterministic=True)
            return jax.numpy.clip(action, -1.0, 1.0)
    else:
        def policy(obs, key):
            action, _, _ = ppo.act(cfg.student, network, agent, obs, key)
            return jax.numpy.clip(action, -1.0, 1.0)
    return policy
