"""The paper's experiments end to end: train every method and ablation for both envs, evaluate
them on the same held-out tasks, and write the tables, figures and videos under one folder.

    python experiments/reproduce.py --preset tiny --out results/tiny
    python experiments/reproduce.py --preset session --envs nav --seeds 5 --out results/nav

Writes into --out:
  <env>/<method>/        each run's folder (config, metrics.csv, checkpoints, evaluation.json)
  results.md             the main table and the ablation table per env, in the paper's layout
                         (mean ± std over seeds, student and total env steps per row; dr is an
                         oracle: it trains on the deployment generator itself), and the other
                         curricula (PAIRED, PLR, ACCEL, gacl_plr) in a third table
  results.csv            every number of the tables, one row per (env, method)
  difficulty.png         task difficulty over training, one panel per env, one curve per method
  learning.png           the student's return on its training tasks over training (episodes that
                         ended), the same way
  snapshots_<env>.png    tasks GACL wrote at 25, 50, 75 and 100 % of training (the first method
                         given where gacl is not among --methods)
  rollout_<env>.gif      that method's student on the first held-out task, rendered with MuJoCo
                         (offscreen: MUJOCO_GL=egl on a GPU, osmesa with libosmesa6 on a CPU)
  report.html            all of the above in one page that opens offline (gacl_jax.report)
The same command again after a stop reuses each finished run (same config, seeds and number of
evaluation tasks) and trains the rest.
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
import shutil
import sys

import jax
import numpy as np

from gacl_jax import cli
from gacl_jax.report import Image, Table, write_html

MAIN = ("base", "manual", "clutr", "dr", "gacl")
ABLATIONS = ("gacl", "gacl_no_grounding", "gacl_no_task", "gacl_no_performance")
OTHERS = ("paired", "plr", "accel", "gacl_plr")
TABLES = (("Main results", MAIN), ("Ablations", ABLATIONS), ("Other curricula", OTHERS))
LABELS = {"gacl": "GACL", "base": "Base RL", "manual": "Manual curriculum", "clutr": "CLUTR",
          "dr": "DR (oracle: the deployment generator)", "gacl_no_grounding": "GACL w/o grounding",
          "gacl_no_task": "GACL w/o task tracking", "gacl_no_performance": "GACL w/o performance monitoring",
          "paired": "PAIRED (writes tasks directly)", "plr": "Robust PLR", "accel": "ACCEL", "gacl_plr": "GACL + PLR"}
SNAPSHOT_FRACTIONS = (0.25, 0.5, 0.75, 1.0)
# figure: (metrics.csv column, the column counting the rows' episodes or None, y label)
CURVES = {"difficulty.png": ("difficulty", None, "task difficulty (D_nav / D_loc)"),
          "learning.png": ("student/return", "student/episodes", "student return (training tasks)")}
EVALUATION_FILE = "evaluation.json"


def parse_args(argv=None):
    from gacl_jax.config import METHODS, PRESETS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=PRESETS, default="tiny")
    p.add_argument("--envs", nargs="+", choices=("nav", "quadruped"), default=["nav", "quadruped"])
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--seeds", type=cli.positive_int, default=1, help="seeds per method, trained together through vmap")
    p.add_argument("--eval-tasks", type=cli.positive_int, default=None, help="held-out tasks (default: 32 at tiny, else 1000)")
    p.add_argument("--video-steps", type=cli.positive_int, default=120, help="most frames of each rollout video")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override for every run")
    p.add_argument("--out", default="results")
    p.add_argument("--overwrite", action="store_true",
                   help="retrain every method; without it a run folder already under --out that holds the "
                        "same finished run is reused and any other is an error")
    return p.parse_args(argv)


def configs(args) -> dict[str, dict[str, object]]:
    """{env: {method: Config}} of every run, all built (and so checked) before any trains."""
    import gacl_jax as gj
    from gacl_jax.config import parse_overrides

    overrides = parse_overrides(args.set)
    return {env: {m: gj.Config.preset(env, args.preset, method=m, **overrides) for m in args.methods}
            for env in args.envs}


def train_and_evaluate(cfg, args, out: pathlib.Path) -> dict:
    """Train one config into out/<env>/<method> and evaluate it; returns {'cfg', 'evaluation',
    'metrics', 'folder'}. A folder that already holds this exact run, finished and evaluated on
    the same number of tasks, is reused (so a reproduce that stopped goes on where it was); any
    other existing folder is an error unless --overwrite replaces it."""
    import gacl_jax as gj
    from gacl_jax import evaluation, experiment

    env, method = cfg.env, cfg.method
    folder = out / env / method
    num_tasks = args.eval_tasks or (32 if args.preset == "tiny" else 1000)
    if folder.exists():
        if not args.overwrite:
            done = finished_run(folder, cfg, args.seeds, num_tasks)
            if done is None:
                raise SystemExit(f"{folder} holds another or an unfinished run: pass --overwrite to replace it, "
                                 "or another --out")
            print(f"== {env} / {method}: reusing the finished run in {folder}", flush=True)
            return done
        shutil.rmtree(folder)
    print(f"== {env} / {method}: {cfg.num_envs} envs x {cfg.rollout_steps} steps x {cfg.num_outer_steps} "
          f"outer steps, {args.seeds} seed(s)", flush=True)
    result = experiment.run(cfg, folder, seeds=args.seeds, chunk=max(1, cfg.num_outer_steps // 4),
                            checkpoint_every=4)
    report = gj.evaluate(cfg, result["state"], jax.random.PRNGKey(1), num_tasks=num_tasks)
    (folder / EVALUATION_FILE).write_text(json.dumps(evaluation.json_report(report), indent=2))
    return {"cfg": cfg, "evaluation": report, "metrics": experiment.read_metrics(folder / experiment.METRICS_FILE),
            "folder": folder}


def finished_run(folder: pathlib.Path, cfg, seeds: int, num_tasks: int) -> dict | None:
    """The result of `train_and_evaluate` read back from `folder` if it holds a finished run of
    `cfg` with `seeds` seeds evaluated on `num_tasks` tasks; else None."""
    import gacl_jax as gj
    from gacl_jax import experiment

    try:
        record = experiment.load_run_config(folder)
        report = json.loads((folder / EVALUATION_FILE).read_text())
        metrics = experiment.read_metrics(folder / experiment.METRICS_FILE)
    except (OSError, ValueError):  # missing or unreadable: not a finished run
        return None
    try:  # fields added since the run was made take their defaults
        same_config = gj.Config.from_dict(record["config"]) == cfg
    except (KeyError, TypeError, ValueError):
        return None
    same = (same_config and record.get("seeds") == seeds
            and report.get("num_tasks") == num_tasks and metrics["step"].size > 0
            and metrics["step"].max() == cfg.num_outer_steps)
    if not same:
        return None
    report["per_seed"] = {k: np.asarray(v) for k, v in report["per_seed"].items()}
    return {"cfg": cfg, "evaluation": report, "metrics": metrics, "folder": folder}


def final_steps(metrics: dict) -> tuple[float, float]:
    """(student, total) env steps per seed at the end of training, from metrics.csv."""
    last = metrics["step"] == metrics["step"].max()
    return float(metrics["env_steps_student"][last].mean()), float(metrics["env_steps_total"][last].mean())


def table(env: str, caption: str, methods: tuple[str, ...], runs: dict) -> Table:
    """One table: method, student steps, total steps, mean ± std per metric, for the methods of
    `methods` that are in `runs`."""
    from gacl_jax import domains

    metrics = domains.get(env).metrics
    rows = []
    for m in methods:
        if m not in runs:
            continue
        r = runs[m]["evaluation"]
        student, total = final_steps(runs[m]["metrics"])
        rows.append([LABELS[m], f"{student:.3g}", f"{total:.3g}",
                     *(f"{r['mean'][k]:.3f} ± {r['std'][k]:.3f}" for k in metrics)])
    return Table(caption, ["method", "student env steps", "total env steps", *metrics], rows)


def tables(runs: dict[str, dict]) -> list[tuple[str, list[Table]]]:
    """Per env, (heading, [main, ablations, other curricula]): each table that has a method in
    the env's runs."""
    sections = []
    for env, env_runs in runs.items():
        evaluation = next(iter(env_runs.values()))["evaluation"]
        seeds, tasks = evaluation["per_seed"]["success"].shape[0], evaluation["num_tasks"]
        sections.append((f"{env}: {tasks} held-out tasks, {seeds} seed(s), mean ± std over seeds",
                         [table(env, title, methods, env_runs) for title, methods in TABLES
                          if any(m in env_runs for m in methods)]))
    return sections


def write_tables(out: pathlib.Path, runs: dict[str, dict]) -> None:
    from gacl_jax import domains

    md, rows = ["# Results", ""], []
    for heading, env_tables in tables(runs):
        md += [f"## {heading}", ""]
        for t in env_tables:
            md += [f"### {t.caption}", "", t.markdown(), ""]
    for env, env_runs in runs.items():
        for m, run in env_runs.items():
            student, total = final_steps(run["metrics"])
            r = run["evaluation"]
            rows.append({"env": env, "method": m, "label": LABELS[m], "oracle": m == "dr",
                         "seeds": r["per_seed"]["success"].shape[0],
                         "student_env_steps": student, "total_env_steps": total,
                         **{f"{k}_mean": r["mean"][k] for k in domains.get(env).metrics},
                         **{f"{k}_std": r["std"][k] for k in domains.get(env).metrics}})
    (out / "results.md").write_text("\n".join(md))
    with open(out / "results.csv", "w", newline="") as f:
        # the envs have different metrics: every column of any row, blank where a row has none
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)), restval="")
        writer.writeheader()
        writer.writerows(rows)


def curve_figures(out: pathlib.Path, runs: dict[str, dict]) -> None:
    """Each figure of CURVES: one panel per env, one curve per method, its metrics.csv column
    against student env steps: per outer step the mean over the seeds whose value is finite and,
    for a column of episode means, whose rollout ended an episode (no point where no seed has one)."""
    from gacl_jax import viz

    for name, (column, count, ylabel) in CURVES.items():
        panels = {}
        for env, env_runs in runs.items():
            curves = {}
            for m, run in env_runs.items():
                metrics = run["metrics"]
                steps = np.unique(metrics["step"])
                x = np.array([metrics["env_steps_student"][metrics["step"] == s].mean() for s in steps])
                valid = np.isfinite(metrics[column]) & (metrics[count] > 0 if count else True)
                y = np.array([metrics[column][rows].mean() if rows.any() else np.nan
                              for rows in (valid & (metrics["step"] == s) for s in steps)])
                curves[LABELS[m]] = (x[np.isfinite(y)], y[np.isfinite(y)])
            panels[env] = curves
        viz.curves_figure(panels, ylabel, out / name)


def snapshot_figure(out: pathlib.Path, env: str, run: dict) -> None:
    from gacl_jax import domains, experiment, viz

    snapshots = experiment.load_snapshots(run["folder"])
    steps = np.array(sorted(snapshots))
    total = run["cfg"].num_outer_steps
    chosen = [int(steps[np.argmin(np.abs(steps - f * total))]) for f in SNAPSHOT_FRACTIONS]
    method = LABELS[run["cfg"].method]
    viz.snapshot_figure([(f"{method}: {int(100 * f)} % (outer step {s})", snapshots[s]) for f, s in zip(SNAPSHOT_FRACTIONS, chosen)],
                        out / f"snapshots_{env}.png", domains.get(env).draw_task)


def rollout_video(out: pathlib.Path, env_name: str, run: dict, max_steps: int) -> None:
    """The trained student (first seed, mean action: `gj.load_policy`) on the first held-out task."""
    import gacl_jax as gj
    from gacl_jax import domains, evaluation, viz

    cfg = run["cfg"]
    env = domains.make_env(cfg)
    task = jax.tree.map(lambda x: x[0], evaluation.held_out_tasks(cfg, 1))
    act = gj.load_policy(run["folder"])
    qpos = evaluation.rollout(env, act, task, jax.random.PRNGKey(2), min(max_steps, env.config.episode_length))
    frames = env.render(qpos, task, width=320, height=240)
    viz.save_video(frames, out / f"rollout_{env_name}.gif", fps=max(1, round(1.0 / env.config.control_dt)))  # real time


def write_report(out: pathlib.Path, runs: dict[str, dict], shown: dict[str, str], title: str) -> None:
    """out/report.html: the tables, then the curves, the snapshots and the rollout videos that
    `main` wrote into `out` (shown: {env: the method they show})."""
    at = ", ".join(f"{int(100 * f)}" for f in SNAPSHOT_FRACTIONS)
    snapshots = [Image(f"{env}: the tasks {LABELS[m]} trained on at {at} % of training", out / f"snapshots_{env}.png")
                 for env, m in shown.items()]
    videos = [Image(f"{env}: {LABELS[m]}'s student on the first held-out task", out / f"rollout_{env}.gif")
              for env, m in shown.items()]
    curves = [Image(f"{ylabel} over training", out / name) for name, (*_, ylabel) in CURVES.items()]
    write_html(out / "report.html", title,
               [*tables(runs), ("Training curves", curves), ("Tasks over training", snapshots),
                ("Rollouts", videos)])


@cli.entry_point
def main(argv=None) -> int:
    args = parse_args(argv)
    cfgs = configs(args)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {env: {m: train_and_evaluate(cfg, args, out) for m, cfg in env_cfgs.items()}
            for env, env_cfgs in cfgs.items()}
    write_tables(out, runs)
    curve_figures(out, runs)
    shown = {env: "gacl" if "gacl" in env_runs else next(iter(env_runs)) for env, env_runs in runs.items()}
    for env, m in shown.items():
        snapshot_figure(out, env, runs[env][m])
        rollout_video(out, env, runs[env][m], args.video_steps)
    write_report(out, runs, shown, f"GACL reproduction: preset {args.preset}, {args.seeds} seed(s)")
    print((out / "results.md").read_text())
    print(f"tables, figures and videos in {out}, all in one page: {out / 'report.html'}")
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
