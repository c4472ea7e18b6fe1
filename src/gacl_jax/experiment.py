"""Running a training job: chunks of the jitted scan, progress, logs, checkpoints, resume.

`run(cfg, out_dir, ...)` trains `seeds` seeds together (vmap), `chunk` outer steps per call of
the compiled scan, so the accelerator runs uninterrupted between chunk boundaries. After each
chunk: one progress line (or a tqdm bar) with outer steps, SPS, return, success and
difficulty; the per-step metrics appended to `metrics.csv` (one row per outer step and seed)
and TensorBoard; every `checkpoint_every` chunks and at the end, an atomic orbax checkpoint.
`resume(out_dir)` continues a stopped run from its newest checkpoint and ends with the same
result as a run that was never stopped.

Sweeps: `sweep={'field': 'curriculum.epsilon', 'values': [0.1, 0.25, 0.5]}` (a field of
`train.SWEEPABLE`) trains values x seeds runs in one vmapped program; metrics.csv gets a
`sweep_value` column, and `sweep_summary.json` the final step's mean and std over seeds per value.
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
from gacl_jax.train import check_hparams, make_train, sweep_field
from gacl_jax.validation import GaclError, positive, require

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
CHECKPOINT_DIR = "checkpoints"
SNAPSHOT_DIR = "snapshots"
POLICY_DIR = "policy"
SWEEP_FILE = "sweep_summary.json"
PROGRESS_KEYS = ("student/return", "student/success", "difficulty", "regret")


class NonFiniteError(GaclError, RuntimeError):
    """Training produced NaN or inf; the last good checkpoint stays in the run folder."""


class RunFolderError(GaclError, FileNotFoundError):
    """A folder given as a run folder is missing or holds no config.json."""


def save_run_config(out_dir: pathlib.Path, cfg: Config, seeds: int, seed: int, chunk: int,
                    checkpoint_every: int, reference: str | None, sweep: dict | None = None) -> None:
    record = {"config": cfg.to_dict(), "version": gacl_jax.__version__, "seeds": seeds, "seed": seed,
              "chunk": chunk, "checkpoint_every": checkpoint_every, "reference": reference, "sweep": sweep,
              "jax": jax.__version__, "backend": jax.default_backend()}
    (out_dir / CONFIG_FILE).write_text(json.dumps(record, indent=2, sort_keys=True))


def load_run_config(out_dir: str | pathlib.Path) -> dict:
    path = pathlib.Path(out_dir) / CONFIG_FILE
    if not path.exists():
        raise RunFolderError(f"{path} not found: not a gacl-jax run folder")
    return json.loads(path.read_text())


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
    if checkpoint.steps(out / CHECKPOINT_DIR):
        raise FileExistsError(f"{out} already holds a run with checkpoints: continue it with resume / --resume, "
                              "or train into a new folder")
    out.mkdir(parents=True, exist_ok=True)
    save_run_config(out, cfg, seeds, seed, chunk, checkpoint_every, reference_path, sweep)
    (out / METRICS_FILE).unlink(missing_ok=True)
    return _loop(cfg, out, seeds, seed, chunk, checkpoint_every, reference, progress, tensorboard,
                 start_state=None, stop_after_chunks=stop_after_chunks, time_limit=time_limit, sweep=sweep)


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
                 time_limit=time_limit, sweep=record.get("sweep"))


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


def _loop(cfg, out, seeds, seed, chunk, checkpoint_every, reference, progress, tensorboard, start_state,
          stop_after_chunks, time_limit, sweep=None):
    started = time.perf_counter()
    train = make_train(cfg, reference=reference, verbose=progress)
    keys, hparams, run_values = sweep_layout(seeds, seed, sweep)
    runs = int(keys.shape[0])
    state = jax.jit(over_seeds(lambda kh: train.init(*kh), runs))((keys, hparams))
    done = 0
    if start_state == "resume":
        state, meta = checkpoint.restore(out / CHECKPOINT_DIR, state)
        done = int(meta["step"])
        _truncate_metrics(out / METRICS_FILE, done)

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
    if sweep is not None and lead:
        (out / SWEEP_FILE).write_text(json.dumps(sweep_summary(out / METRICS_FILE), indent=2))
    return {"state": state, "metrics_file": out / METRICS_FILE, "steps": done, "sweep": sweep}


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
    checkpoint of the run in `out_dir` (a sweep's: one per run, value-major, see `sweep_layout`)."""
    from gacl_jax import domains
    from gacl_jax.agents import networks, ppo

    out = pathlib.Path(out_dir)
    record = load_run_config(out)
    cfg = Config.from_dict(record["config"])
    env = domains.make_env(cfg)
    network = networks.make_network(cfg.student, env.action_size)
    sweep = record.get("sweep")
    keys = jax.random.split(jax.random.PRNGKey(0), record["seeds"] * (len(sweep["values"]) if sweep else 1))
    template = jax.vmap(lambda k: ppo.init_agent(cfg.student, network, k, env.observation_size))(keys)
    agents, _ = checkpoint.restore(out / POLICY_DIR, template)
    return cfg, agents


def load_policy(out_dir: str | pathlib.Path, seed: int = 0, deterministic: bool = True):
    """A jittable `policy(obs [..., obs_size]) -> action [..., action_size]` (in [-1, 1]) from the
    newest checkpoint of the run in `out_dir`, for seed index `seed` (in a sweep: the run index);
    the mean action unless `deterministic=False` (then `policy(obs, key)` samples).

    A recurrent student (student.recurrent != "none"): `policy(obs, hidden) -> (action, hidden)`
    (`policy(obs, hidden, key)` when sampling), starting from `policy.zero_hidden(batch_shape)`
    (zeros [*batch_shape, recurrent_size]); zero the hidden state again at every episode start.
    An observation whose last axis is not the env's observation size raises ValueError."""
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
    return policy
