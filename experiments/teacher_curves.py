"""What the teacher of a run learned: its policy, its critic and the tasks it wrote, over training.

    python experiments/teacher_curves.py runs/nav-gacl-1 [--out teacher.png] [--json teacher.json]
    python experiments/teacher_curves.py RUN RUN ... --out compare.png   # several runs side by side

Reads the run folder's metrics.csv or metrics.csv.gz (one row per outer step and seed) and draws four panels
against outer steps, one line per seed: the teacher policy's entropy and the norm of its mean
latent (`teacher/policy_entropy`, `teacher/policy_mean_norm`), its critic's explained variance at
each of its PPO updates, the difficulty of the tasks the teacher wrote beside that of the
grounded reference tasks (`difficulty_teacher`, `difficulty_grounded`), and the student's
normalised return. Prints each quantity's mean over the first and the last quarter of the run,
and the correlation over outer steps between the teacher tasks' difficulty and the student's
return (does the teacher write harder tasks as the student improves?).

With several runs (e.g. a method and its ablations on one T_real) it prints the summary as one
column per run and draws, instead, one line per run (its seeds' mean and +-1 std): the teacher's
task difficulty, the student's normalised return, the regret, and the teacher's entropy.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from gacl_jax import cli

QUANTITIES = ("teacher/policy_entropy", "teacher/policy_mean_norm", "teacher/explained_variance",
              "difficulty_teacher", "difficulty_grounded", "student_return_norm", "regret")


def per_seed(metrics: dict) -> dict:
    """{column: float [seeds, steps]} from read_metrics' columns (rows ordered by step, then seed)."""
    seeds = np.asarray(metrics["seed"]).astype(int)
    count = int(seeds.max()) + 1
    return {k: np.asarray(v, float).reshape(-1, count).T for k, v in metrics.items()}


def summarise(m: dict) -> dict:
    """First- and last-quarter means (explained variance over update steps only) and the
    correlation of the teacher tasks' difficulty with the student's return, per seed averaged."""
    steps = m["step"].shape[1]
    quarter = max(1, steps // 4)
    updated = m["teacher/updated"] > 0
    out = {}
    for name in QUANTITIES:
        x = m[name]
        for part, cols in (("first", slice(0, quarter)), ("last", slice(steps - quarter, steps))):
            keep = updated[:, cols] if name == "teacher/explained_variance" else np.isfinite(x[:, cols])
            out[f"{name}@{part}"] = float(np.mean(x[:, cols][keep])) if keep.any() else float("nan")
    corr = [np.corrcoef(d, r)[0, 1] for d, r in zip(m["difficulty_teacher"], m["student_return_norm"])
            if np.std(d) > 0 and np.std(r) > 0]
    out["corr(difficulty_teacher, student_return_norm)"] = float(np.mean(corr)) if corr else float("nan")
    out["teacher_updates"] = int(updated[0].sum())
    return out


def figure(m: dict, path: pathlib.Path, title: str) -> None:
    from gacl_jax import viz

    plt = viz.plt
    steps = m["step"][0]
    updated = m["teacher/updated"][0] > 0
    fig, axes = plt.subplots(1, 4, figsize=(19, 4))
    window = max(1, len(steps) // 20)
    viz.curve_panel(axes[0], {"entropy (nats)": (steps, m["teacher/policy_entropy"])}, "policy entropy")
    twin = axes[0].twinx()
    twin.plot(steps, m["teacher/policy_mean_norm"].mean(0), color="tab:red", label="|mean latent|")
    twin.set_ylabel("|mean latent|", color="tab:red")
    viz.curve_panel(axes[1], {"critic": (steps[updated], m["teacher/explained_variance"][:, updated])},
                    "explained variance (at updates)")
    difficulty = {"teacher tasks": (steps, m["difficulty_teacher"])}
    if np.isfinite(m["difficulty_grounded"]).any():  # NaN throughout where nothing is grounded (CLUTR)
        difficulty["reference tasks (grounded)"] = (steps, m["difficulty_grounded"])
    viz.curve_panel(axes[2], difficulty, "difficulty", window)
    viz.curve_panel(axes[3], {"student": (steps, m["student_return_norm"])}, "normalised return", window)
    for ax in axes:
        ax.set_xlabel("outer step")
    axes[2].legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    viz.save_figure(fig, path, dpi=110)


COMPARED = (("difficulty_teacher", "difficulty of the teacher's tasks"),
            ("student_return_norm", "student's normalised return"), ("regret", "regret"),
            ("teacher/policy_entropy", "teacher policy entropy (nats)"))


def compare_figure(runs: dict, path: pathlib.Path) -> None:
    """One panel per COMPARED quantity, one line per run ({label: per_seed metrics})."""
    from gacl_jax import viz

    plt = viz.plt
    fig, axes = plt.subplots(1, len(COMPARED), figsize=(4.8 * len(COMPARED), 4))
    window = max(1, max(m["step"].shape[1] for m in runs.values()) // 20)
    for ax, (name, label) in zip(axes, COMPARED):
        viz.curve_panel(ax, {run: (m["step"][0], m[name]) for run, m in runs.items()}, label, window)
        ax.set_xlabel("outer step")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    viz.save_figure(fig, path, dpi=110)


def _load(run: pathlib.Path) -> dict:
    from gacl_jax.experiment import find_metrics, read_metrics

    try:
        m = per_seed(read_metrics(find_metrics(run)))
    except FileNotFoundError as e:
        raise SystemExit(f"error: {e}") from None
    missing = [q for q in QUANTITIES + ("teacher/updated",) if q not in m]
    if missing:
        raise SystemExit(f"error: {run} has no {', '.join(missing)} in its metrics: not a run of a method with a "
                         "teacher (or one from before these metrics existed)")
    if "grounded_share" in m:  # runs from before the split's NaN for "no such task" logged 0 there
        share = m["grounded_share"]
        m["difficulty_grounded"] = np.where(share > 0, m["difficulty_grounded"], np.nan)
        m["difficulty_teacher"] = np.where(share < 1, m["difficulty_teacher"], np.nan)
    return m


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="run",
                   help="run folders of methods with a teacher (gacl and its ablations, clutr); several: compared")
    p.add_argument("--out", default=None, help="figure path (default for one run: RUN/teacher.png)")
    p.add_argument("--json", default=None, help="also write the summary here")
    args = p.parse_args(argv)
    runs = [pathlib.Path(r) for r in args.runs]
    if len(runs) > 1 and args.out is None:
        raise SystemExit("error: --out: several runs are compared in one figure; say where it goes")
    labels = [r.name for r in runs]
    if len(set(labels)) < len(labels):
        labels = [str(r) for r in runs]  # runs of one method in other folders: their paths tell them apart
    metrics = {label: _load(run) for label, run in zip(labels, runs)}
    summaries = {label: summarise(m) for label, m in metrics.items()}
    if len(runs) == 1:
        (summary,) = summaries.values()
        for k, v in summary.items():
            print(f"{k:>52}  {v:.4g}" if isinstance(v, float) else f"{k:>52}  {v}")
        out = pathlib.Path(args.out) if args.out else runs[0] / "teacher.png"
        figure(metrics[labels[0]], out, str(runs[0]))
    else:
        width = max(10, *map(len, labels))
        print(" " * 52 + "".join(f"  {label:>{width}}" for label in labels))
        for k in summaries[labels[0]]:
            print(f"{k:>52}" + "".join(f"  {summaries[label][k]:>{width}.4g}" for label in labels))
        out = pathlib.Path(args.out)
        compare_figure(metrics, out)
        summary = summaries
    print(f"wrote {out}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
