"""Train GACL or a baseline from the command line.

    python experiments/run.py --env nav --preset quick
    python experiments/run.py --env quadruped --method base --seeds 3 --out runs/quad
    python experiments/run.py --env nav --set curriculum.epsilon=0.5 --set student.learning_rate=1e-3
    python experiments/run.py --resume runs/quad
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax


def parse_args(argv=None):
    from gacl_jax.config import ENVS, METHODS, PRESETS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=ENVS, default="nav")
    p.add_argument("--method", choices=METHODS, default=None, help="default: the preset's (gacl)")
    p.add_argument("--preset", choices=PRESETS, default="quick")
    p.add_argument("--seeds", type=int, default=1, help="seeds trained together through vmap")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field, dotted (repeatable): --set vae.latent_dim=16")
    p.add_argument("--reference", default=None, help=".npz of the user's reference tasks (BARN format)")
    p.add_argument("--out", default=None, help="run folder (default runs/<env>-<method>-<time>)")
    p.add_argument("--chunk", type=int, default=None, help="outer steps per compiled call (default: ~20 per run)")
    p.add_argument("--checkpoint-every", type=int, default=5, help="chunks between checkpoints")
    p.add_argument("--resume", default=None, metavar="DIR", help="continue the run in DIR")
    p.add_argument("--time-limit", type=float, default=None, metavar="MINUTES",
                   help="checkpoint and stop after the chunk that ends past this wall time (--resume continues)")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation at the end")
    p.add_argument("--eval-tasks", type=int, default=200)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    import gacl_jax as gj
    from gacl_jax import experiment

    if args.resume:
        result = experiment.resume(args.resume, time_limit=_seconds(args.time_limit))
        out = pathlib.Path(args.resume)
        cfg = gj.Config.from_dict(experiment.load_run_config(out)["config"])
    else:
        overrides = {}
        for item in args.set:
            if "=" not in item:
                raise SystemExit(f"--set expects FIELD=VALUE, got {item!r}")
            k, v = item.split("=", 1)
            overrides[k.strip()] = v.strip()
        if args.method:
            overrides["method"] = args.method
        try:
            cfg = gj.Config.preset(args.env, args.preset, **overrides)
        except gj.ConfigError as e:
            raise SystemExit(f"config error: {e}")
        reference = None
        if args.reference:
            from gacl_jax.tasks.reference import load_reference

            reference = load_reference(args.reference)
        out = pathlib.Path(args.out or f"runs/{cfg.env}-{cfg.method}-{time.strftime('%Y%m%d-%H%M%S')}")
        chunk = args.chunk or max(1, cfg.num_outer_steps // 20)
        print(f"gacl-jax {gj.__version__} on {jax.default_backend()}: env={cfg.env} method={cfg.method} "
              f"preset={args.preset} envs={cfg.num_envs} T={cfg.rollout_steps} outer steps={cfg.num_outer_steps} "
              f"seeds={args.seeds} -> {out}", flush=True)
        result = experiment.run(cfg, out, seeds=args.seeds, seed=args.seed, chunk=chunk,
                                checkpoint_every=args.checkpoint_every, reference=reference,
                                reference_path=args.reference, time_limit=_seconds(args.time_limit))
    if not args.no_eval:
        report = gj.evaluate(cfg, result["state"], jax.random.PRNGKey(args.seed + 1), num_tasks=args.eval_tasks)
        (out / "evaluation.json").write_text(json.dumps({k: v for k, v in report.items() if k != "per_seed"}
                                                        | {"per_seed": {k: v.tolist() for k, v in report["per_seed"].items()}},
                                                        indent=2))
        print("held-out evaluation (%d tasks): " % report["num_tasks"]
              + ", ".join(f"{k} {report['mean'][k]:.3f}±{report['std'][k]:.3f}" for k in sorted(report["mean"])))
    print(f"results in {out}")
    return 0


def _seconds(minutes):
    return None if minutes is None else 60.0 * minutes


if __name__ == "__main__":
    sys.exit(main())
