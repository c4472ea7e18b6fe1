"""Whole-loop throughput: env steps per second of GACL (student + antagonist rollouts, teacher,
all three updates) and of Base RL, against the number of parallel envs.

    python benchmarks/train_throughput.py --env nav --methods gacl base --envs 128 1024 4096 \\
        --outer-steps 5 --json out.json
    python benchmarks/train_throughput.py --env nav --methods base --envs 128 --devices 1 --compare-plain
    python benchmarks/train_throughput.py --env nav --envs 4096 --set nav.collision=mjx
    python benchmarks/train_throughput.py --env nav --methods base --envs 128 --trace traces

`--devices N` times the sharded program (`Config.num_devices` = N: the envs split over N
devices); `--compare-plain` also times the plain one-device program (num_devices None) in the
same process, before it, and prints the sharded / plain ratio of chunk times.

For each (method, num_envs): compile time of one chunk of `--outer-steps` outer steps, then the
median wall time of `--repeats` further chunks (synchronised with block_until_ready), env steps
per second counting every agent's steps (GACL: student + antagonist) and the student's alone,
the memory the chunk's program needs (XLA's memory analysis: arguments + outputs + temporaries
- donated; its own, whatever ran before) and the device's peak so far where the backend reports
it. Compile time is the chunk's ahead-of-time compile; a warm-up chunk runs before the timings.
Prints a table; --json writes it.
`--trace DIR` profiles one more chunk of each row and prints its device ops per outer step, how
busy the device was and the costliest ops (`investigations/trace_summary.py`): the profile of a missed target.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

import jax

from gacl_jax import cli

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "investigations"))
import trace_summary  # noqa: E402


def program_memory_gib(compiled) -> float | None:
    """The device memory one compiled program needs (XLA's memory analysis: its arguments,
    outputs and temporaries, less the donated buffers its outputs reuse), in GiB; None where the
    backend reports none. Unlike the process's peak, each row's own, whatever ran before it."""
    stats = compiled.memory_analysis()
    if stats is None:
        return None
    total = (stats.argument_size_in_bytes + stats.output_size_in_bytes + stats.temp_size_in_bytes
             - stats.alias_size_in_bytes)
    return total / 2**30


def measure(env: str, method: str, num_envs: int, rollout_steps: int, outer_steps: int, repeats: int,
            seeds: int, reference=None, num_devices: int | None = None, overrides: dict | None = None,
            trace_dir: str | None = None) -> dict:
    """overrides: dotted config fields (as run.py's --set), e.g. {"nav.collision": "mjx"}.
    trace_dir: also run one more chunk under `jax.profiler.trace(trace_dir)` and add its
    `trace_summary.summarise` (per outer step) as the row's "profile"."""
    import gacl_jax as gj
    from gacl_jax.experiment import over_seeds

    cfg = gj.Config.preset(env, "paper", method=method, num_envs=num_envs, rollout_steps=rollout_steps,
                           num_outer_steps=outer_steps * (repeats + 1), num_devices=num_devices,
                           **(overrides or {}))
    t0 = time.perf_counter()
    train = gj.make_train(cfg, reference=reference)
    build_s = time.perf_counter() - t0
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    state = jax.jit(over_seeds(train.init, seeds))(keys)
    t0 = time.perf_counter()
    run = jax.jit(over_seeds(lambda s: train.run(s, outer_steps), seeds), donate_argnums=0).lower(state).compile()
    compile_s = time.perf_counter() - t0
    program_gib = program_memory_gib(run)
    state, metrics = run(state)  # warm-up: first-run allocations and autotuning stay out of the timings
    jax.block_until_ready(state)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = run(state)
        jax.block_until_ready(state)
        times.append(time.perf_counter() - t0)
    wall = statistics.median(times)
    profile = None
    if trace_dir is not None:
        with jax.profiler.trace(trace_dir):
            state, metrics = run(state)
            jax.block_until_ready(state)
        profile = trace_summary.summarise(trace_summary.load_events(trace_dir), per=outer_steps)
    agents = 2 if train.curriculum.needs_antagonist else 1
    student_steps = seeds * num_envs * rollout_steps * outer_steps
    peak = None
    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" in stats:
        peak = stats["peak_bytes_in_use"] / 2**30
    return {"env": env, "method": method, "num_envs": num_envs, "num_devices": num_devices, "seeds": seeds,
            "overrides": overrides or {},
            "rollout_steps": rollout_steps,
            "outer_steps_per_chunk": outer_steps, "build_s": build_s, "compile_s": compile_s,
            "chunk_s_median": wall, "chunk_s_all": times, "sps_total": agents * student_steps / wall,
            "sps_student": student_steps / wall, "outer_steps_per_s": outer_steps / wall, "peak_gib": peak,
            "program_gib": program_gib,
            "device": str(jax.devices()[0].device_kind), "profile": profile}


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="nav", choices=("nav", "quadruped"))
    p.add_argument("--methods", nargs="+", default=["gacl", "base"])
    p.add_argument("--envs", nargs="+", type=cli.positive_int, default=[128, 1024])
    p.add_argument("--rollout-steps", type=cli.positive_int, default=256)
    p.add_argument("--outer-steps", type=cli.positive_int, default=3, help="outer steps per timed chunk")
    p.add_argument("--repeats", type=cli.positive_int, default=3)
    p.add_argument("--seeds", type=cli.positive_int, default=1)
    p.add_argument("--reference", default=None, help=".npz of reference tasks (default: generated)")
    p.add_argument("--devices", type=cli.positive_int, default=None,
                   help="shard the envs over this many devices (Config.num_devices; default: the plain program)")
    p.add_argument("--compare-plain", action="store_true",
                   help="with --devices: also time the plain program in the same process, and the ratio")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field, dotted (repeatable), as in run.py: --set nav.collision=mjx")
    p.add_argument("--trace", default=None, metavar="DIR",
                   help="profile one more chunk per row into DIR/<method>_<envs>_<devices> and print where "
                        "the device time goes (trace_summary.py)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import gacl_jax as gj
    from gacl_jax.config import parse_overrides

    try:  # a bad field or value fails here, before any compile
        overrides = parse_overrides(args.set)
        gj.Config.preset(args.env, "paper", **overrides)
    except gj.ConfigError as e:
        p.error(str(e))
    if args.compare_plain and args.devices is None:
        p.error("--compare-plain needs --devices N (the sharded program to compare with the plain one)")
    variants = [None, args.devices] if args.compare_plain else [args.devices]
    reference = None
    if args.reference:
        from gacl_jax.tasks.reference import load_reference

        reference = load_reference(args.reference)
    rows = []
    print(f"{'method':>8} {'envs':>7} {'devices':>7} {'seeds':>5} {'compile s':>9} {'chunk s':>8} {'SPS total':>12} "
          f"{'SPS student':>12} {'prog GiB':>8} {'peak GiB':>8}", flush=True)
    for method in args.methods:
        for n in args.envs:
            for num_devices in variants:
                trace_dir = None if args.trace is None else f"{args.trace}/{method}_{n}_{num_devices or 'plain'}"
                r = measure(args.env, method, n, args.rollout_steps, args.outer_steps, args.repeats, args.seeds,
                            reference, num_devices, overrides, trace_dir)
                rows.append(r)
                peak, program = (f"{r[k]:.2f}" if r[k] is not None else "-" for k in ("peak_gib", "program_gib"))
                devices = "plain" if num_devices is None else num_devices
                print(f"{method:>8} {n:>7} {devices:>7} {args.seeds:>5} {r['compile_s']:>9.1f} "
                      f"{r['chunk_s_median']:>8.3f} {r['sps_total']:>12,.0f} {r['sps_student']:>12,.0f} "
                      f"{program:>8} {peak:>8}", flush=True)
                if r["profile"] is not None:
                    print(trace_summary.format_summary(r["profile"], "outer step"), flush=True)
            if args.compare_plain:
                plain, sharded = rows[-2], rows[-1]
                sharded["vs_plain"] = sharded["chunk_s_median"] / plain["chunk_s_median"]
                print(f"{method:>8} {n:>7} sharded / plain chunk time: {sharded['vs_plain']:.3f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
