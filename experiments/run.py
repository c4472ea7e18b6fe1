"""Train GACL or a baseline from the command line.

    python experiments/run.py --env nav --preset quick
    python experiments/run.py --env quadruped --method base --seeds 3 --out runs/quad
    python experiments/run.py --env nav --set curriculum.epsilon=0.5 --set student.learning_rate=1e-3
    python experiments/run.py --env nav --seeds 3 --sweep epsilon=0.1,0.25,0.5
    python experiments/run.py --resume runs/quad
    python experiments/run.py --env nav --preset session --devices 4     # envs split over 4 GPUs
    python experiments/run.py --env nav --preset session --distributed  # on every host (jax.distributed)
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax

from gacl_jax import cli


def parse_args(argv=None):
    from gacl_jax.config import ENVS, METHODS, PRESETS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # the flags of a new run default to None (their defaults are NEW_RUN_DEFAULTS), so that
    # --resume can tell that one was given
    p.add_argument("--env", choices=ENVS, default=None, help="default: nav")
    p.add_argument("--method", choices=METHODS, default=None, help="default: the preset's (gacl)")
    p.add_argument("--preset", choices=PRESETS, default=None,
                   help="sizes; default by the backend: quick on a CPU (shows the pipeline learning), "
                        "session on a GPU or TPU (a size that trains a robot)")
    p.add_argument("--seeds", type=cli.positive_int, default=None, help="seeds trained together through vmap (default 1)")
    p.add_argument("--seed", type=int, default=None, help="default 0")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field, dotted (repeatable): --set vae.latent_dim=16")
    p.add_argument("--sweep", default=None, metavar="FIELD=V1,V2,...",
                   help="train every value of one hyperparameter (x --seeds) in one vmapped program: "
                        "curriculum.epsilon or a student PPO coefficient (learning_rate, ent_coef, ...)")
    p.add_argument("--devices", type=cli.positive_int, default=None, metavar="N",
                   help="split the envs over the first N devices (config num_devices; default: the plain "
                        "one-device program); with --distributed: default every device of every process")
    p.add_argument("--distributed", action="store_true",
                   help="join a multi-host run first (jax.distributed.initialize): the same command on every host, "
                        "with a cluster JAX detects (SLURM, Open MPI, ...) or JAX_COORDINATOR_ADDRESS, "
                        "JAX_NUM_PROCESSES and JAX_PROCESS_ID set")
    p.add_argument("--reference", default=None, help=".npz of the user's reference tasks (BARN format)")
    p.add_argument("--out", default=None, help="run folder (default runs/<env>-<method>-<time>)")
    p.add_argument("--chunk", type=cli.positive_int, default=None,
                   help="outer steps per compiled call (default: ~20 per run)")
    p.add_argument("--checkpoint-every", type=cli.positive_int, default=None, help="chunks between checkpoints (default 5)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in DIR as its config.json describes (the flags of a new run are refused)")
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                   help="checkpoint and stop after the chunk that ends past this wall time (--resume continues)")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation at the end")
    p.add_argument("--eval-tasks", type=cli.positive_int, default=100, help="held-out tasks of the final evaluation")
    args = p.parse_args(argv)
    if args.resume is not None:
        given = [f"--{name.replace('_', '-')}" for name in NEW_RUN_FLAGS if getattr(args, name) not in (None, [])]
        if given:
            raise SystemExit(f"--resume continues the run as its config.json describes; {', '.join(given)} "
                             f"appl{'ies' if len(given) == 1 else 'y'} to a new run (train one instead)")
    for name, default in NEW_RUN_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    return args


NEW_RUN_DEFAULTS = {"env": "nav", "seeds": 1, "seed": 0, "checkpoint_every": 5}  # the preset's: by the backend
NEW_RUN_FLAGS = ("env", "method", "preset", "seeds", "seed", "set", "sweep", "devices", "reference", "out", "chunk",
                 "checkpoint_every")


@cli.entry_point
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.distributed:  # before anything asks jax for its devices
        initialize_distributed()
    return train_and_evaluate(args)


def train_and_evaluate(args) -> int:
    """main's work; the library's errors propagate (cli.entry_point turns each into one line)."""
    import gacl_jax as gj
    from gacl_jax import checkpoint, domains, evaluation, experiment
    from gacl_jax.config import parse_overrides
    from gacl_jax.train import make_mesh

    if args.resume:
        out = pathlib.Path(args.resume)
        record = experiment.load_run_config(out)
        result = experiment.resume(out, time_limit=_seconds(args.time_limit))
        cfg, args.seed = gj.Config.from_dict(record["config"]), record["seed"]
    else:
        if args.preset is None:
            args.preset = default_preset(jax.default_backend())
            print(f"preset {args.preset}: chosen for the {jax.default_backend()} backend (quick on a CPU, session "
                  "on a GPU or TPU); --preset overrides it", flush=True)
        overrides = parse_overrides(args.set)
        if args.method:
            overrides["method"] = args.method
        if args.devices is not None or args.distributed:
            overrides["num_devices"] = args.devices if args.devices is not None else jax.device_count()
        cfg = gj.Config.preset(args.env, args.preset, **overrides)
        make_mesh(cfg.num_devices)  # too few devices: an error before a run folder is made
        reference = None
        if args.reference:
            from gacl_jax.tasks.reference import load_reference

            reference = load_reference(args.reference)
        out = pathlib.Path(args.out or f"runs/{cfg.env}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}")
        chunk = args.chunk or max(1, cfg.num_outer_steps // 20)
        print(f"gacl-jax {gj.__version__} on {jax.default_backend()}: env={cfg.env} method={cfg.method} "
              f"preset={args.preset} envs={cfg.num_envs} T={cfg.rollout_steps} outer steps={cfg.num_outer_steps} "
              f"seeds={args.seeds} devices={cfg.num_devices or 'plain'} -> {out}", flush=True)
        sweep = parse_sweep(args.sweep)
        result = experiment.run(cfg, out, seeds=args.seeds, seed=args.seed, chunk=chunk,
                                checkpoint_every=args.checkpoint_every, reference=reference,
                                reference_path=args.reference, time_limit=_seconds(args.time_limit), sweep=sweep)
    if result["steps"] < cfg.num_outer_steps:  # stopped by --time-limit: evaluate the finished run, not this one
        print(f"stopped at outer step {result['steps']} of {cfg.num_outer_steps}: no held-out evaluation until "
              f"--resume {out} finishes the run")
    elif not args.no_eval:
        report = gj.evaluate(cfg, result["state"], jax.random.PRNGKey(args.seed + 1), num_tasks=args.eval_tasks)
        record = evaluation.json_report(report)
        sweep = result["sweep"]
        seeds = f"{args.seeds} seeds, mean ± std over seeds" if args.seeds > 1 else "1 seed"
        title = f"held-out evaluation ({report['num_tasks']} tasks, {seeds})"
        metrics = domains.get(cfg.env).metrics
        if sweep is None:
            print(f"{title}:\n{evaluation.format_report(report, metrics, args.seeds)}")
        else:
            record["per_value"] = per_value_reports(report, sweep)
            for value, r in record["per_value"].items():
                print(f"{title}, {sweep['field']}={value}:\n{evaluation.format_report(r, metrics, args.seeds)}")
        checkpoint.write_atomic(out / "evaluation.json", json.dumps(record, indent=2).encode())
    print(f"results in {out}")
    return 0


def default_preset(backend: str) -> str:
    """The preset a run without --preset gets on `backend` (jax.default_backend()): quick on a CPU,
    where session would take hours, and session on an accelerator, where quick learns little."""
    return "quick" if backend == "cpu" else "session"


def initialize_distributed() -> None:
    """`jax.distributed.initialize()`. On a cluster that JAX detects (SLURM, Open MPI, Kubernetes,
    Cloud TPU) it needs nothing; elsewhere set JAX_COORDINATOR_ADDRESS (host:port of process 0,
    which jax reads), JAX_NUM_PROCESSES and JAX_PROCESS_ID (which jax does not read: read here)."""
    count, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
    jax.distributed.initialize(num_processes=None if count is None else int(count),
                               process_id=None if index is None else int(index))


def parse_sweep(text):
    """'FIELD=V1,V2,...' -> experiment.run's sweep ({'field', 'values'}); None for None."""
    if text is None:
        return None
    field, sep, values = text.partition("=")
    try:
        numbers = [float(x) for x in values.split(",") if x.strip()]
    except ValueError:
        numbers = None
    if not sep or not field.strip() or not numbers:
        raise SystemExit(f"--sweep expects FIELD=V1,V2,... with numbers, got {text!r}")
    return {"field": field.strip(), "values": numbers}


def per_value_reports(report, sweep):
    """{value: the evaluation report over that value's seeds, without its per_seed part (the
    whole report keeps every run's)}; runs are value-major (experiment.sweep_layout)."""
    from gacl_jax import evaluation as ev

    values = sweep["values"]
    seeds = len(next(iter(report["per_seed"].values()))) // len(values)
    out = {}
    for i, x in enumerate(values):
        r = ev.report({k: v[i * seeds:(i + 1) * seeds] for k, v in report["per_seed"].items()}, report["num_tasks"])
        out[repr(x)] = {k: r[k] for k in r if k != "per_seed"}
    return out


def _seconds(minutes):
    return None if minutes is None else 60.0 * minutes


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
