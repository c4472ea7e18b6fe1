"""How often a run's student PPO updates move the policy far, and what its training success did next.

    python experiments/kl_spikes.py benchmarks/data/protocol/nav/*/*/*    # every protocol run, a line each
    python experiments/kl_spikes.py runs/nav-gacl-1 --threshold 0.075 --after 3 --drop 0.2 [--json spikes.json]

Reads each run folder's metrics.csv(.gz) (one row per outer step and seed). A spike is an update
whose `student/approx_kl` (the mean over its minibatch steps) is above --threshold. The default
0.075 is 1.5 x 0.05: the point past which `student.target_kl=0.05` (the kl005 investigation)
would have stopped the update. After each spike, the script takes the largest fall in the
student's training success (`student/success`) over the next --after outer steps. A fall of more
than --drop counts as a drop, and it counts as recovered if the seed's success got back to
within --drop of its level before the spike by the end of the run. This separates a
PPO instability that every method shows from a collapse that is one method's.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from gacl_jax import cli


def spikes(metrics: dict, threshold: float, after: int, drop: float) -> dict:
    """From read_metrics' columns: updates (int, seeds x outer steps), spikes (updates with
    approx_kl > threshold), drops (spikes followed within `after` steps by a fall in training
    success larger than `drop`), unrecovered (drops whose seed ended more than `drop` below its
    success at the spike) and largest_fall (over all spikes; 0 without any)."""
    seeds = np.asarray(metrics["seed"]).astype(int)
    out = {"updates": 0, "spikes": 0, "drops": 0, "unrecovered": 0, "largest_fall": 0.0}
    for seed in np.unique(seeds):
        rows = seeds == seed  # a run's metrics are written in step order
        kl = np.asarray(metrics["student/approx_kl"], float)[rows]
        success = np.asarray(metrics["student/success"], float)[rows]
        out["updates"] += kl.size
        for i in np.flatnonzero(kl > threshold):
            out["spikes"] += 1
            following = success[i + 1:i + 1 + after]
            if following.size == 0:
                continue
            fall = float(success[i] - following.min())
            out["largest_fall"] = max(out["largest_fall"], fall)
            if fall > drop:
                out["drops"] += 1
                out["unrecovered"] += int(success[-1] < success[i] - drop)
    return out


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="run", help="run folders (metrics.csv or metrics.csv.gz)")
    p.add_argument("--threshold", type=cli.positive_float, default=0.075, help="approx_kl above which an update is a spike")
    p.add_argument("--after", type=cli.positive_int, default=3, help="outer steps after a spike to look for a fall")
    p.add_argument("--drop", type=cli.positive_float, default=0.2, help="a fall in training success larger than this is a drop")
    p.add_argument("--json", default=None, help="also write {run: counts} here")
    args = p.parse_args(argv)
    from gacl_jax.experiment import find_metrics, read_metrics

    table = {}
    for run in map(pathlib.Path, args.runs):
        try:
            metrics = read_metrics(find_metrics(run))
        except FileNotFoundError as e:
            raise SystemExit(f"error: {e}") from None
        missing = [k for k in ("seed", "step", "student/approx_kl", "student/success") if k not in metrics]
        if missing:
            raise SystemExit(f"error: {run}'s metrics have no {', '.join(missing)}")
        table[str(run)] = spikes(metrics, args.threshold, args.after, args.drop)
    width = max(map(len, table))
    print(f"{'run':<{width}}  updates  spikes (> {args.threshold:g})  drops (> {args.drop:g} in {args.after})"
          "  unrecovered  largest fall")
    for run, c in table.items():
        share = c["spikes"] / max(c["updates"], 1)
        print(f"{run:<{width}}  {c['updates']:7d}  {c['spikes']:5d} ({share:5.1%})  {c['drops']:14d}"
              f"  {c['unrecovered']:11d}  {c['largest_fall']:12.2f}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
