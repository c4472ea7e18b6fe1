"""Environment throughput: env steps/s of jit(vmap(env.step)) in a lax.scan, beside the bare MJX
physics of the same model (vmapped `mjx.step` x n_substeps, random ctrl, per-env task models).

    python benchmarks/env_throughput.py --env nav --batch 1024 4096 16384 32768 --steps 50 \\
        [--brax-ant] [--json results.json]
    python benchmarks/env_throughput.py --env quadruped --batch 4096 --variant contacts=full \\
        --variant contacts=feet --variant contacts=feet,solver_iterations=1,ls_iterations=5
    python benchmarks/env_throughput.py --env nav --batch 4096 --variant substeps=5 --variant substeps=4
    python benchmarks/env_throughput.py --env nav --batch 16384 --variant lidar_scan=spans \
        --variant lidar_scan=reference

Works for any env of `gacl_jax.envs.make` that exposes `sys`, `mj_model`, `n_substeps` and
`model_for_task(task)` (nav and quadruped). `--variant FIELD=V,...` times the env with those
overrides of its config, one row per variant, in one process. The per-env physics models batch
only the model leaves that `model_for_task` changes (the heightfields). `--brax-ant` also times
brax's MJX `ant` on a flat floor, the reference cost of a 3D legged model. For navigation a
third column times the LiDAR alone (720-beam scans of the same cached scenes, "scans/s", with
the env's `lidar_scan`: `--variant lidar_scan=reference` times the brute-force baseline), so
that an env step splits into physics, LiDAR and the rest (observation, reward, auto-reset).
`--trace DIR` profiles one more call of the env rollout and of the LiDAR rollout (into
DIR/<row>_<part>) and prints where their device time goes, by op kind and by the source line
that made each op (`investigations/trace_summary.py`): what the env step's rest is made of. A
traced call runs op by op on a GPU (no command buffers), so its times are not the timed run's.
Timings exclude compilation (reported apart); nothing here needs a GPU, but the numbers only
mean something on one.
"""
from __future__ import annotations

import argparse
import functools
import json
import pathlib
import platform
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import gacl_jax as gj
from gacl_jax import cli
from gacl_jax.config import parse_overrides
from gacl_jax.envs.navigation import LIDAR_SCANS, NavEnv, NavEnvConfig
from gacl_jax.envs.quadruped import QuadrupedEnvConfig
from mujoco import mjx  # after gacl_jax, which imports MJX without its warp noise

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "investigations"))
import trace_summary  # noqa: E402


def timed(fn, *args, steps: int, trace_dir: str | None = None) -> dict:
    """Compile `fn` (jitted) once, then time one call; fn runs `steps` steps per call. With
    `trace_dir`, one more call under `jax.profiler.trace`, summarised per step ("profile")."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up (allocations)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    run_s = time.perf_counter() - t0
    out = {"compile_s": compile_s, "run_s": run_s, "steps_per_call": steps}
    if trace_dir is not None:
        with jax.profiler.trace(trace_dir):
            jax.block_until_ready(compiled(*args))
        out["profile"] = trace_summary.summarise(trace_summary.load_events(trace_dir), per=steps, top=12,
                                                 sources=trace_summary.hlo_sources(compiled.as_text()))
    return out


def env_rollout(env, steps: int):
    """jit(state, key) -> state: `steps` vmapped env steps with uniform random actions."""
    step = jax.vmap(env.step)

    def rollout(state, key):
        def body(state, key):
            action = jax.random.uniform(key, (state.obs.shape[0], env.action_size), minval=-1.0, maxval=1.0)
            state = step(state, action)
            return state, state.reward.mean()

        state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state

    return jax.jit(rollout)


def per_task_models(env, tasks):
    """(batched leaves [B, ...] that model_for_task changes, fn(leaves) -> mjx.Model)."""
    base, treedef = jax.tree_util.tree_flatten(env.sys)
    first = jax.tree_util.tree_leaves(env.model_for_task(jax.tree.map(lambda x: x[0], tasks)))
    changed = [i for i, (a, b) in enumerate(zip(base, first))
               if np.shape(a) != np.shape(b) or not np.array_equal(np.asarray(a), np.asarray(b))]
    leaves = jax.jit(jax.vmap(lambda t: [jax.tree_util.tree_leaves(env.model_for_task(t))[i] for i in changed]))(tasks)

    def model(values):
        full = list(base)
        for i, value in zip(changed, values):
            full[i] = value
        return jax.tree_util.tree_unflatten(treedef, full)

    return leaves, model


def physics_rollout(env, model_of, steps: int):
    """jit(leaves, data, key) -> data: `steps` x n_substeps vmapped mjx.step, random ctrl."""
    m = env.mj_model
    low = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 0], -1.0).astype(np.float32)
    high = np.where(m.actuator_ctrllimited, m.actuator_ctrlrange[:, 1], 1.0).astype(np.float32)

    def one_env(values, data, key):
        model = model_of(values)
        data = data.replace(ctrl=jax.random.uniform(key, (m.nu,), minval=low, maxval=high))
        return jax.lax.fori_loop(0, env.n_substeps, lambda _, d: mjx.step(model, d), data)

    step = jax.vmap(one_env)

    def rollout(values, data, key):
        def body(data, key):
            return step(values, data, jax.random.split(key, data.qpos.shape[0])), None

        data, _ = jax.lax.scan(body, data, jax.random.split(key, steps))
        return data

    return jax.jit(rollout)


def lidar_rollout(env, steps: int):
    """jit(scenes, poses, key) -> float32 []: `steps` vmapped LiDAR scans of the cached scenes
    from poses jittered every step (so that no scan can be hoisted out of the loop): what the
    nav env's observation costs by itself (the env's `lidar_scan`)."""
    scan = jax.vmap(functools.partial(LIDAR_SCANS[env.config.lidar_scan], max_range=env.config.lidar_range))

    def rollout(scenes, poses, key):
        def body(total, key):
            jitter = jax.random.uniform(key, poses.shape, minval=-0.05, maxval=0.05)
            return total + jnp.sum(scan(scenes, poses + jitter)), None

        return jax.lax.scan(body, jnp.float32(0.0), jax.random.split(key, steps))[0]

    return jax.jit(rollout)


def sample_tasks(env, key, n: int):
    try:
        return env.sample_target_tasks(key, n)
    except (ImportError, AttributeError) as e:
        if not isinstance(env, NavEnv):
            raise
        print(f"# sample_target_tasks unavailable ({e}); timing on i.i.d. 15 % obstacle maps", file=sys.stderr)
        from gacl_jax.tasks import barn

        grids = (jax.random.uniform(key, (n, barn.GRID_SIZE, barn.GRID_SIZE)) < 0.15).astype(jnp.uint8)
        return barn.NavTask(grid=grids, start=jnp.tile(jnp.array([-2.25, 2.25, 0.0]), (n, 1)),
                            goal=jnp.tile(jnp.array([7.75, 2.25]), (n, 1)),
                            path=-jnp.ones((n, barn.MAX_PATH, 2), jnp.int32), path_length=jnp.zeros(n, jnp.int32))


ENV_CONFIGS = {"nav": NavEnvConfig, "quadruped": QuadrupedEnvConfig}


def parse_variant(text: str, env: str) -> dict:
    """'contacts=feet,solver_iterations=1' -> {field: value} overrides of the env's config
    section (`Config.nav` / `Config.quadruped`), read and validated by `Config.override` as
    run.py's --set; argparse.ArgumentTypeError naming the bad field or value."""
    try:
        overrides = parse_overrides(text.split(","))
        section = getattr(gj.Config(env=env).override({f"{env}.{k}": x for k, x in overrides.items()}), env)
    except gj.ConfigError as e:
        raise argparse.ArgumentTypeError(f"--variant: {e}") from e
    return {k: getattr(section, k) for k in overrides}


def bench_env(name: str, batch: int, steps: int, seed: int = 0, variant: dict | None = None,
              trace_dir: str | None = None) -> dict:
    """variant: overrides of the env's config (ENV_CONFIGS); None for its defaults. trace_dir:
    also profile the env rollout and the LiDAR rollout (their "env_profile", "lidar_profile")."""
    config = None if variant is None else ENV_CONFIGS[name](**variant)
    env = gj.envs.make(name, config)
    key_tasks, key_reset, key_run = jax.random.split(jax.random.key(seed), 3)
    tasks = sample_tasks(env, key_tasks, batch)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key_reset, batch), tasks)
    label = name if variant is None else f"{name}[{','.join(f'{k}={x}' for k, x in variant.items())}]"
    out = {"env": label, "batch": batch, "n_substeps": env.n_substeps, "n_contacts": getattr(env, "n_contacts", None)}
    part_dir = None if trace_dir is None else f"{trace_dir}/{re.sub(r'[^A-Za-z0-9]+', '_', label)}_{batch}"
    t = timed(env_rollout(env, steps), state, key_run, steps=steps,
              trace_dir=None if part_dir is None else part_dir + "_env")
    out.update(env_compile_s=t["compile_s"], env_steps_per_s=batch * steps / t["run_s"])
    if "profile" in t:
        out["env_profile"] = t["profile"]
    leaves, model_of = per_task_models(env, tasks)
    t = timed(physics_rollout(env, model_of, steps), leaves, state.data, key_run, steps=steps)
    out.update(physics_compile_s=t["compile_s"], physics_env_steps_per_s=batch * steps / t["run_s"],
               physics_substeps_per_s=batch * steps * env.n_substeps / t["run_s"])
    if isinstance(env, NavEnv):
        t = timed(lidar_rollout(env, steps), state.info["scene"], state.data.qpos, key_run, steps=steps,
                  trace_dir=None if part_dir is None else part_dir + "_lidar")
        out.update(lidar_compile_s=t["compile_s"], lidar_scans_per_s=batch * steps / t["run_s"])
        if "profile" in t:
            out["lidar_profile"] = t["profile"]
    return out


def bench_brax_ant(batch: int, steps: int, seed: int = 0) -> dict:
    from brax import envs as brax_envs

    env = brax_envs.get_environment("ant", backend="mjx")
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(seed), batch))
    step = jax.vmap(env.step)

    def rollout(state, key):
        def body(state, key):
            action = jax.random.uniform(key, (batch, env.action_size), minval=-1.0, maxval=1.0)
            return step(state, action), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    t = timed(jax.jit(rollout), state, jax.random.key(seed + 1), steps=steps)
    n_frames = int(round(float(env.dt) / float(env.sys.opt.timestep)))
    return {"env": "brax_ant", "batch": batch, "n_substeps": n_frames, "env_compile_s": t["compile_s"],
            "env_steps_per_s": batch * steps / t["run_s"],
            "physics_substeps_per_s": batch * steps * n_frames / t["run_s"]}


def _row(r: dict) -> str:
    def num(key, fmt):
        return format(r[key], fmt) if key in r else "-"

    return (f"{r['env']:<10} {r['batch']:>6} {r['n_substeps']:>8} {num('env_compile_s', '.1f'):>9} "
            f"{num('env_steps_per_s', '.0f'):>12} {num('physics_compile_s', '.1f'):>14} "
            f"{num('physics_env_steps_per_s', '.0f'):>15} {num('physics_substeps_per_s', '.0f'):>12} "
            f"{num('lidar_scans_per_s', '.0f'):>12}")


@cli.entry_point
def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="nav", choices=gj.envs.ENV_NAMES)
    parser.add_argument("--batch", type=cli.positive_int, nargs="+", default=[1024])
    parser.add_argument("--steps", type=cli.positive_int, default=50, help="env steps per timed call")
    parser.add_argument("--brax-ant", action="store_true", help="also time brax's MJX ant (flat floor)")
    parser.add_argument("--variant", action="append",
                        help="time the env with these overrides of its config (NavEnvConfig, "
                             "QuadrupedEnvConfig), e.g. substeps=3 or "
                             "contacts=feet,solver_iterations=1 (repeatable; default: the env's defaults)")
    parser.add_argument("--trace", metavar="DIR", help="profile the env and LiDAR rollouts into DIR and print "
                                                        "their costliest ops and source lines")
    parser.add_argument("--json", type=pathlib.Path, help="write the results here")
    args = parser.parse_args(argv)
    try:
        variants = [parse_variant(text, args.env) for text in args.variant or []]
    except argparse.ArgumentTypeError as e:
        parser.error(str(e))

    results = []
    print(f"# {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"{args.steps} env steps per timed call")
    print(f"{'env':<10} {'batch':>6} {'substeps':>8} {'compile s':>9} {'env steps/s':>12} "
          f"{'phys compile s':>14} {'physics steps/s':>15} {'substeps/s':>12} {'scans/s':>12}")
    for batch in args.batch:
        rows = [bench_env(args.env, batch, args.steps, variant=x, trace_dir=args.trace) for x in variants or [None]]
        if args.brax_ant:
            rows.append(bench_brax_ant(batch, args.steps))
        for r in rows:
            print(_row(r), flush=True)
            for part in ("env", "lidar"):
                if f"{part}_profile" in r:
                    print(f"# {r['env']} at {batch} envs, the {part} rollout traced:\n"
                          + trace_summary.format_summary(r[f"{part}_profile"], "env step"), flush=True)
        results.extend(rows)
    if args.json:
        meta = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "jax": jax.__version__,
                "python": platform.python_version(), "steps_per_call": args.steps}
        args.json.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    return results


if __name__ == "__main__":
    cli.set_xla_defaults()
    main()
