"""Evaluate trained runs (and, for navigation, the controllers that need no learning) on the
same held-out tasks, with the paper's metrics per seed and over seeds.

    python experiments/evaluate.py runs/nav-gacl-1 runs/nav-base-1 --tasks 1000 --controllers
    python experiments/evaluate.py runs/ --maps ../shared/data/barn/barn_train.npz --json eval.json
    python experiments/evaluate.py runs/quad-base-1 --tasks 200 --level 0 --level 0.5 --level 1
    python experiments/evaluate.py runs/ --tasks 1000 --html eval.html
    python experiments/evaluate.py runs/nav-gacl-1 runs/nav-base-1 --by-difficulty 5 --plot by_difficulty.png
    python experiments/evaluate.py benchmarks/data/policies/nav-barn250-student-gacl --sampled   # mean vs sampled actions

Each positional argument is a run folder (it holds config.json) or a folder of run folders. The
tasks: `--tasks N` held-out tasks of the deployment generator (reserved seed, disjoint from
each run's reference set), or the maps of `--maps FILE.npz` (BARN format; navigation); for the
quadruped, `--level L` (repeatable) evaluates on N generated corridors all at terrain difficulty
level L in [0, 1] (0 = flat and open, 0.5 = the middle, 1 = the hardest), one table per level,
instead of levels drawn from U(0, 1). Prints a markdown table per metric set: mean +- std over
seeds, the 95 % bootstrap interval of the mean and the interquartile mean; `--json` writes every
number, `--csv` one row per run and seed, `--html` the tables as one page (gacl_jax.report).
`--sampled` adds a row per run whose students sample their Gaussian policies, as in training, beside
the default rows, which act with the policy's mean: a large gap shows a policy whose mean has
drifted from what its noisy actions do. `--by-difficulty K` also ranks the tasks by the domain's difficulty (D_nav for navigation) and
reports success in K groups of equal size, easiest first (`evaluation.by_difficulty`): where
along the difficulty axis one policy gains on another; `--plot FILE.png` draws it.
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys

import jax
import numpy as np

from gacl_jax import cli
from gacl_jax.report import Image, Table, write_html



def run_folders(paths: list[str]) -> list[pathlib.Path]:
    """The run folders named by `paths` (a run folder, or a folder whose children are runs)."""
    from gacl_jax.experiment import CONFIG_FILE

    found = []
    for path in map(pathlib.Path, paths):
        if (path / CONFIG_FILE).exists():
            found.append(path)
        elif path.is_dir():
            children = sorted(p for p in path.iterdir() if (p / CONFIG_FILE).exists())
            if not children:
                raise SystemExit(f"{path}: neither a run folder nor a folder of runs (no {CONFIG_FILE})")
            found.extend(children)
        else:
            raise SystemExit(f"{path}: no such folder")
    return found


def table(caption: str, rows: dict[str, dict], metrics: tuple[str, ...]) -> Table:
    """One row per evaluated policy, `mean ± std [ci95] iqm` per metric ("-" where it has none)."""
    body = []
    for name, r in rows.items():
        seeds = len(next(iter(r["per_seed"].values())))
        cells = []
        for m in metrics:
            if m not in r["mean"]:
                cells.append("-")
                continue
            lo, hi = r["ci95"][m]
            cells.append(f"{r['mean'][m]:.3f} ± {r['std'][m]:.3f} [{lo:.3f}, {hi:.3f}] iqm {r['iqm'][m]:.3f}")
        body.append([name, str(seeds), *cells])
    return Table(caption, ["policy", "seeds", *metrics], body)


def difficulty_table(caption: str, groups: dict[str, list[dict]]) -> Table:
    """One row per policy, one column per difficulty group (`evaluation.by_difficulty`, the same
    groups for every policy): success `mean ± std` over seeds."""
    first = next(iter(groups.values()))
    header = ["policy", *(f"D {g['low']:.3f}-{g['high']:.3f} ({g['num_tasks']})" for g in first)]
    body = [[name, *(f"{g['report']['mean']['success']:.3f} ± {g['report']['std']['success']:.3f}" for g in gs)]
            for name, gs in groups.items()]
    return Table(caption, header, body)


def difficulty_figure(blocks: list[tuple[str, dict[str, list[dict]]]], path: str) -> None:
    """Success against the difficulty group, one panel per task set, one line per policy: the
    mean over seeds with its 95 % bootstrap interval; x is each group's median rank (0 = easiest
    task, 1 = hardest), labelled with its difficulty range."""
    from gacl_jax import viz

    plt = viz.plt
    fig, axes = plt.subplots(1, len(blocks), figsize=(8.5 * len(blocks), 4.2), squeeze=False)
    for ax, (caption, groups) in zip(axes[0], blocks):
        first = next(iter(groups.values()))
        sizes = np.array([g["num_tasks"] for g in first])
        x = (np.cumsum(sizes) - sizes / 2) / sizes.sum()
        for name, gs in groups.items():
            mean = np.array([g["report"]["mean"]["success"] for g in gs])
            lo, hi = np.array([g["report"]["ci95"]["success"] for g in gs]).T
            ax.errorbar(x, mean, yerr=[mean - lo, hi - mean], marker="o", capsize=3, label=pathlib.Path(name).name)
        ax.set_xticks(x, [f"{g['low']:.2f}-\n{g['high']:.2f}" for g in first], fontsize=8)
        ax.set_xlabel("task difficulty (group's range)")
        ax.set_ylabel("success")
        ax.set_title(caption, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))  # beside the lines, not on them
    fig.tight_layout()
    viz.save_figure(fig, path)


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="*", help="run folders, or folders of runs")
    p.add_argument("--env", choices=("nav", "quadruped"), default=None,
                   help="env when no run is given (controllers only); else taken from the runs")
    p.add_argument("--tasks", type=cli.positive_int, default=1000, help="held-out generated tasks")
    p.add_argument("--maps", default=None, help=".npz of maps to evaluate on instead (BARN format)")
    p.add_argument("--drop-unsolvable", action="store_true",
                   help="--maps: leave out (with a warning naming them) the maps that no path crosses for the "
                        "robot's radius, instead of refusing the file")
    p.add_argument("--controllers", action="store_true", help="navigation: also straight_line and path_follower")
    p.add_argument("--level", type=float, action="append", default=None,
                   help="quadruped: evaluate at this terrain difficulty level in [0, 1] (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampled", action="store_true",
                   help="also evaluate each run with its students sampling their policies, as in training "
                        "(the default acts with the policy's mean)")
    p.add_argument("--json", default=None)
    p.add_argument("--csv", default=None)
    p.add_argument("--html", default=None, help="write the tables as one self-contained HTML page")
    p.add_argument("--by-difficulty", type=cli.positive_int, default=None, metavar="K",
                   help="also report success in K equal-size groups of the tasks ranked by their difficulty")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="--by-difficulty: draw success per group")
    args = p.parse_args(argv)
    if args.plot is not None and args.by_difficulty is None:
        p.error("--plot draws the --by-difficulty groups: give --by-difficulty K too")
    for flag, path in (("--json", args.json), ("--csv", args.csv), ("--html", args.html), ("--plot", args.plot)):
        if path is not None and not pathlib.Path(path).absolute().parent.is_dir():
            p.error(f"{flag} {path}: the folder {pathlib.Path(path).absolute().parent} does not exist")

    import gacl_jax as gj
    from gacl_jax import checkpoint, domains, experiment
    from gacl_jax import evaluation as ev

    loaded = {}
    for folder in run_folders(args.runs):
        try:
            loaded[str(folder)] = experiment.load_agents(folder)
        except (experiment.RunFolderError, checkpoint.CheckpointError) as e:
            # a run stopped before its first policy checkpoint, a damaged one, or policy/ behind checkpoints/
            print(f"warning: skipping {folder}: {e}", file=sys.stderr, flush=True)
    if args.runs and not loaded and not args.controllers:
        raise SystemExit("no run to evaluate: every run folder given was skipped (see the warnings above)")
    envs = {cfg.env for cfg, _ in loaded.values()} | ({args.env} if args.env else set())
    if len(envs) != 1:
        raise SystemExit(f"evaluate one env at a time, got {sorted(envs) or 'none (pass --env or runs)'}")
    env_name = envs.pop()
    base_cfg = next(iter(loaded.values()))[0] if loaded else gj.Config.preset(env_name, "tiny")
    if args.level is not None and (args.maps or not domains.get(env_name).has_levels):
        raise SystemExit("--level: quadruped generated tasks only (not with --maps, not for navigation)")
    key = jax.random.PRNGKey(args.seed)
    metrics = domains.get(env_name).metrics
    results, blocks, grouped = {}, [], []
    for level in args.level or [None]:
        if args.maps:
            from gacl_jax.tasks.reference import load_reference

            from gacl_jax.validation import TaskError

            try:
                tasks, source = load_reference(args.maps, drop_unsolvable=args.drop_unsolvable), args.maps
            except TaskError as e:  # the library's advice in the script's words
                raise TaskError(str(e).replace("drop_unsolvable=True", "--drop-unsolvable")) from None
        else:
            try:
                tasks = ev.held_out_tasks(base_cfg, args.tasks, level=level)
            except ValueError as e:  # a level outside [0, 1]
                raise SystemExit(f"--{e}")
            source = f"held-out:{args.tasks}" + ("" if level is None else f"@level={level:g}")
        num_tasks = jax.tree.leaves(tasks)[0].shape[0]
        if args.by_difficulty is not None and args.by_difficulty > num_tasks:
            raise SystemExit(f"--by-difficulty {args.by_difficulty}: more groups than the {num_tasks} tasks")
        print(f"{env_name}: {num_tasks} tasks ({source})", flush=True)
        suffix = "" if level is None else f" @ level {level:g}"
        per_task = args.by_difficulty is not None
        block = {}
        for name, (cfg, agents) in loaded.items():
            for deterministic in (True, False) if args.sampled else (True,):
                row = name + ("" if deterministic else " (sampled)") + suffix
                block[row] = ev.evaluate_student(cfg, agents, key, seed_axis=True, tasks=tasks, per_task=per_task,
                                                 deterministic=deterministic)
                print(f"  {row}: success {block[row]['mean']['success']:.3f}", flush=True)
        if args.controllers:
            if not domains.get(env_name).controllers:
                raise SystemExit("--controllers: navigation only")
            for name in domains.get(env_name).controllers:
                block[name] = ev.evaluate_controller(base_cfg, name, key, tasks=tasks, per_task=per_task)
                print(f"  {name}: success {block[name]['mean']['success']:.3f}", flush=True)
        if per_task:
            difficulty = np.asarray(domains.make(base_cfg, tasks).difficulty(tasks))
            grouped.append((f"{num_tasks} tasks ({source}) by difficulty",
                            {name: ev.by_difficulty(r.pop("per_task"), difficulty, args.by_difficulty)
                             for name, r in block.items()}))
        blocks.append((source, num_tasks, block))
        results.update(block)

    tables = [table(f"{num_tasks} tasks ({source})", block, metrics) for source, num_tasks, block in blocks]
    tables += [difficulty_table(f"success, {caption}", groups) for caption, groups in grouped]
    for t in tables:
        print(f"\n{t.caption}\n" + t.markdown())
    if args.plot:
        difficulty_figure(grouped, args.plot)
        print(f"wrote {args.plot}")
    if args.html:
        images = [Image("success per difficulty group", pathlib.Path(args.plot))] if args.plot else []
        write_html(args.html, f"Evaluation: {env_name}", [("Results", tables + images)])
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(
            {"env": env_name, "tasks": [source for source, _, _ in blocks], "num_tasks": [n for _, n, _ in blocks],
             "results": {k: ev.json_report(r) for k, r in results.items()},
             **({"by_difficulty": [{"tasks": caption, "groups": {name: [{**g, "report": ev.json_report(g["report"])} for g in gs]
                                                                for name, gs in groups.items()}}
                                   for caption, groups in grouped]} if grouped else {})}, indent=2))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.writer(f)
            metrics = sorted(next(iter(results.values()))["per_seed"]) if results else []
            writer.writerow(["policy", "seed", *metrics])
            for name, r in results.items():
                for i in range(len(r["per_seed"][metrics[0]])):
                    writer.writerow([name, i, *(float(r["per_seed"][m][i]) for m in metrics)])
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
