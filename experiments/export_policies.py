"""Keep a run's trained students as a small folder to share or commit (no optimiser state).

    python experiments/export_policies.py runs/nav-gacl-1 benchmarks/data/policies/nav-gacl --seeds 0 1 2

Writes DEST/config.json and DEST/policy.npz (`gacl_jax.experiment.export_policy`); then
`gj.load_policy(DEST, seed=i)` is the i-th kept student, and `experiments/evaluate.py DEST --maps
FILE` evaluates them on any maps.
"""
from __future__ import annotations

import argparse
import sys

from gacl_jax import cli


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a finished run folder")
    p.add_argument("dest", help="the folder to write")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seed indices to keep")
    args = p.parse_args(argv)
    from gacl_jax import experiment

    dest = experiment.export_policy(args.run, args.dest, args.seeds)
    print(f"kept seeds {args.seeds} of {args.run} in {dest}")
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
