"""Where the time of one outer step goes, and how far each part is from the card's limits.

    python benchmarks/investigations/cost_split.py --env nav --envs 128 --rollout-steps 256 [--trace DIR] --json split.json

Times each part of the loop as its own jitted sub-program (compiled first, then the median of
`--repeats` calls, synchronised), on the same batch as the training loop. Each returns all it
computes (the whole env state, the whole agent): a program that returned one field of a loop's
carry would let XLA drop the rest of the loop's work (a rollout returning only observations
skipped about 40 % of the nav env step's ops).

  physics        n_substeps vmapped mjx.step per env step (per-env heightfields), x T
  env step       the whole env step (physics + LiDAR or height sampling + obs + reward +
                 auto-reset), x T
  sensing        nav: the LiDAR scans alone (one per env step: the next episode's first
                 scan is cached), x T; quadruped: part of the env step (not split out)
  policy         the student's forward pass (sample + value) on [B, obs], x T
  ppo update     one student update over T x B transitions (GAE, epochs x minibatches)
  vae decode     decoding B latents into valid tasks (gacl's proposal), once per outer step
  outer step     `train.run(state, 1)` of gacl and of base: the whole loop, for the shares

For each part it reports XLA's cost analysis of the compiled program (FLOPs and bytes accessed)
and the achieved rates beside the card's limits, measured in the same run: an f32 and a bf16
matmul (8192^3) and a large device copy (bytes/s). Shares are of the gacl outer step; parts
overlap (policy and sensing run inside the env-step rollout), so the shares are estimates.

With `--trace DIR` each part also runs once more under `jax.profiler.trace` and reports the
device ops that call executed (on a GPU one kernel launch each: a traced call runs op by op,
without the CUDA graphs of an untraced one; see `trace_summary.py`), its device-to-host copies
and how busy the device was: where a part is far from both limits, launches and loop iterations
are the bound, and these columns say which part's ops to cut.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import re
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import cli

_HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(_HERE), str(_HERE.parent)]  # trace_summary here, env_throughput in benchmarks/
from env_throughput import env_rollout, lidar_rollout, per_task_models, physics_rollout, sample_tasks  # noqa: E402
import trace_summary  # noqa: E402


def _time(compiled, *args, repeats: int) -> float:
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(name: str, fn, *args, repeats: int, trace_dir: str | None = None) -> dict:
    """Compile jit(fn) on args (one outer step's worth of the part), time it; FLOPs / bytes from
    XLA's cost analysis; with trace_dir, the executed device ops of one more call."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    seconds = _time(compiled, *args, repeats=repeats)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else (cost or {})
    flops, nbytes = float(cost.get("flops", np.nan)), float(cost.get("bytes accessed", np.nan))
    row = {"part": name, "compile_s": compile_s, "per_outer_s": seconds,
           "flops": flops, "bytes": nbytes, "flops_per_s": flops / seconds, "bytes_per_s": nbytes / seconds}
    if trace_dir is not None:
        part_dir = f"{trace_dir}/{re.sub(r'[^a-z0-9]+', '_', name.lower()).strip('_')}"
        with jax.profiler.trace(part_dir):
            jax.block_until_ready(compiled(*args))
        profile = trace_summary.summarise(trace_summary.load_events(part_dir))
        row.update(device_ops=profile["ops"], host_syncs=profile["host_syncs"], busy_share=profile["busy_share"])
    return row


def card_limits(repeats: int) -> dict:
    """Measured peak rates: matmul FLOP/s in f32 and bf16, device copy bytes/s."""
    out = {}
    n = 8192 if jax.default_backend() == "gpu" else 1024
    for dtype in (jnp.float32, jnp.bfloat16):
        a = jnp.ones((n, n), dtype)
        f = jax.jit(lambda x: x @ x).lower(a).compile()
        out[f"matmul_{jnp.dtype(dtype).name}_flops_per_s"] = 2 * n ** 3 / _time(f, a, repeats=repeats)
    x = jnp.ones((2 ** 28 if jax.default_backend() == "gpu" else 2 ** 24,), jnp.float32)
    f = jax.jit(lambda x: x * 1.0001).lower(x).compile()
    out["copy_bytes_per_s"] = 2 * x.nbytes / _time(f, x, repeats=repeats)
    return out


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=("nav", "quadruped"), default="nav")
    p.add_argument("--envs", type=cli.positive_int, default=128)
    p.add_argument("--rollout-steps", type=cli.positive_int, default=256)
    p.add_argument("--repeats", type=cli.positive_int, default=3)
    p.add_argument("--preset", default="paper", help="sizes of the networks and the VAE")
    p.add_argument("--trace", default=None, metavar="DIR", help="also count each part's executed device ops")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    import gacl_jax as gj
    from gacl_jax import domains
    from gacl_jax.agents import networks, ppo
    from gacl_jax.experiment import over_seeds

    B, T = args.envs, args.rollout_steps
    key = jax.random.PRNGKey(0)
    cfg = gj.Config.preset(args.env, args.preset, method="gacl", num_envs=B, rollout_steps=T, num_outer_steps=1)
    env = domains.make_env(cfg)
    tasks = sample_tasks(env, key, B)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key, B), tasks)
    rows = []

    leaves, model_of = per_task_models(env, tasks)
    physics = physics_rollout(env, model_of, T)
    rows.append(measure("physics", physics, leaves, state.data, key, repeats=args.repeats, trace_dir=args.trace))

    network = networks.make_network(cfg.student, env.action_size)
    agent = ppo.init_agent(cfg.student, network, key, env.observation_size)

    rows.append(measure("env step", env_rollout(env, T), state, key, repeats=args.repeats, trace_dir=args.trace))
    if args.env == "nav":
        rows.append(measure("sensing (LiDAR scans)", lidar_rollout(env, T), state.info["scene"], state.data.qpos, key,
                            repeats=args.repeats, trace_dir=args.trace))

    def policy(agent, obs, k):
        def body(c, k):
            a, lp, v = ppo.act(cfg.student, network, agent, obs, k)
            return c + a.sum() + lp.sum() + v.sum(), None
        return jax.lax.scan(body, 0.0, jax.random.split(k, T))[0]

    rows.append(measure("policy", policy, agent, state.obs, key, repeats=args.repeats, trace_dir=args.trace))

    _, transitions, last_value = jax.jit(lambda a, s, k: ppo.rollout(cfg.student, network, a, env, s, k, T))(
        agent, state, key)
    rows.append(measure("ppo update", lambda a, t, v, k: ppo.update(cfg.student, network, a, t, v, k)[0],
                        agent, transitions, last_value, key, repeats=args.repeats, trace_dir=args.trace))

    for method in ("gacl", "base"):
        mcfg = cfg.override({"method": method})
        train = gj.make_train(mcfg)
        if method == "gacl":
            from gacl_jax.curriculum.methods import task_vae

            decode, _ = task_vae(mcfg, domains.make(mcfg))  # the cached VAE make_train used
            z = jax.random.normal(key, (B, mcfg.vae.latent_dim))
            rows.append(measure("vae decode", lambda z, k: jax.tree.leaves(decode(z, k)), z, key,
                                repeats=args.repeats, trace_dir=args.trace))
        s = jax.jit(over_seeds(train.init, 1))(jax.random.split(key, 1))
        rows.append(measure(f"outer step ({method})", lambda s: over_seeds(lambda x: train.run(x, 1), 1)(s),
                            s, repeats=args.repeats, trace_dir=args.trace))

    limits = card_limits(args.repeats)
    outer = next(r for r in rows if r["part"] == "outer step (gacl)")["per_outer_s"]
    print(f"# {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, {args.env}, "
          f"B={B}, T={T}; limits: f32 matmul {limits['matmul_float32_flops_per_s'] / 1e12:.1f} TFLOP/s, bf16 "
          f"{limits['matmul_bfloat16_flops_per_s'] / 1e12:.1f} TFLOP/s, copy {limits['copy_bytes_per_s'] / 1e9:.0f} GB/s")
    ops_header = f" {'device ops':>10s} {'D2H':>6s} {'busy':>5s}" if args.trace else ""
    print(f"{'part':40s} {'compile s':>9s} {'s/outer':>9s} {'share':>6s} {'GFLOP':>9s} {'GB':>8s} "
          f"{'% f32 peak':>10s} {'% copy bw':>9s}{ops_header}")
    for r in rows:
        r["share_of_gacl_outer"] = r["per_outer_s"] / outer
        r["flops_vs_f32_peak"] = r["flops_per_s"] / limits["matmul_float32_flops_per_s"]
        r["bytes_vs_copy_bw"] = r["bytes_per_s"] / limits["copy_bytes_per_s"]
        ops = (f" {r['device_ops']:10,d} {r['host_syncs']:6,d} {100 * r['busy_share']:4.0f}%"
               if args.trace else "")
        print(f"{r['part']:40s} {r['compile_s']:9.1f} {r['per_outer_s']:9.4f} {100 * r['share_of_gacl_outer']:5.1f}% "
              f"{r['flops'] / 1e9:9.2f} {r['bytes'] / 1e9:8.3f} {100 * r['flops_vs_f32_peak']:9.2f}% "
              f"{100 * r['bytes_vs_copy_bw']:8.2f}%{ops}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "env": args.env, "num_envs": B, "rollout_steps": T,
                       "limits": limits, "parts": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
