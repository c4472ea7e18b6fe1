"""What a researcher runs: experiment.run / resume, load_policy, experiments/evaluate.py,
experiments/reproduce.py and the navigation controllers, at the tiny preset on the CPU.

One tiny Base RL run folder is trained once per module and shared (Base RL compiles fastest);
GACL's pipeline is covered by test_train.py and by the slow full reproduce test."""
import csv
import json
import pathlib

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import browser
import gacl_jax as gj
import scripts
from gacl_jax import controllers, domains, experiment
from gacl_jax import evaluation as ev
from gacl_jax.tasks import barn

OUTER_STEPS = 4
ROOT = pathlib.Path(__file__).resolve().parents[1]



def _cfg():
    return gj.Config.preset("nav", "tiny", method="base", num_outer_steps=OUTER_STEPS)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "base"
    result = experiment.run(_cfg(), out, chunk=1, checkpoint_every=1, progress=False)
    return out, result


def test_run_folder_holds_what_a_rerun_needs(base_run):
    out, result = base_run
    record = json.loads((out / experiment.CONFIG_FILE).read_text())
    assert record["version"] == gj.__version__
    assert gj.Config.from_dict(record["config"]) == _cfg()
    metrics = experiment.read_metrics(out / experiment.METRICS_FILE)
    np.testing.assert_array_equal(metrics["step"], np.arange(1, OUTER_STEPS + 1))
    assert result["steps"] == OUTER_STEPS
    assert sorted(experiment.load_snapshots(out)) == list(range(1, OUTER_STEPS + 1))
    assert any((out / "tensorboard").iterdir())
    assert (out / experiment.POLICY_DIR).is_dir() and (out / experiment.CHECKPOINT_DIR).is_dir()


def test_run_refuses_a_folder_that_holds_a_run(base_run):
    out, _ = base_run
    before = (out / experiment.METRICS_FILE).read_text()
    with pytest.raises(FileExistsError, match="already holds a run"):
        experiment.run(_cfg(), out, chunk=1, progress=False)
    assert (out / experiment.METRICS_FILE).read_text() == before  # nothing overwritten


def test_resume_ends_where_an_unstopped_run_ends(base_run, tmp_path):
    out, result = base_run
    stopped = tmp_path / "stopped"
    experiment.run(_cfg(), stopped, chunk=1, checkpoint_every=1, progress=False, stop_after_chunks=2)
    assert len(experiment.read_metrics(stopped / experiment.METRICS_FILE)["step"]) == 2
    resumed = experiment.resume(stopped, progress=False)
    for a, b in zip(jax.tree.leaves(resumed["state"]), jax.tree.leaves(result["state"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    m_resumed = experiment.read_metrics(stopped / experiment.METRICS_FILE)
    m_whole = experiment.read_metrics(out / experiment.METRICS_FILE)
    for k in m_whole:
        np.testing.assert_array_equal(m_resumed[k], m_whole[k], err_msg=k)


def test_time_limit_checkpoints_and_stops(tmp_path):
    out = tmp_path / "limited"
    result = experiment.run(_cfg(), out, chunk=1, checkpoint_every=100, progress=False, time_limit=0.0)
    assert result["steps"] == 1
    assert experiment.checkpoint.steps(out / experiment.CHECKPOINT_DIR) == [1]


def test_cli_evaluates_only_a_finished_run(tmp_path, capsys):
    """run.py stopped by --time-limit writes no held-out evaluation (it would score a half-trained
    policy as the run's result); --resume finishes the run and then evaluates it."""
    out = tmp_path / "cli"
    run = scripts.load("run")
    argv = ["--env", "nav", "--preset", "tiny", "--method", "base", "--set", f"num_outer_steps={OUTER_STEPS}",
            "--chunk", "1", "--eval-tasks", "4", "--out", str(out)]
    assert run.main(argv + ["--time-limit", "0"]) == 0
    assert "no held-out evaluation" in capsys.readouterr().out
    assert not (out / "evaluation.json").exists()
    assert run.main(["--resume", str(out), "--eval-tasks", "4"]) == 0
    assert json.loads((out / "evaluation.json").read_text())["num_tasks"] == 4
    assert len(experiment.read_metrics(out / experiment.METRICS_FILE)["step"]) == OUTER_STEPS


def test_load_policy_is_the_trained_student(base_run):
    out, result = base_run
    policy = jax.jit(gj.load_policy(out))
    env = domains.make_env(_cfg())
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, env.observation_size))
    action = np.asarray(policy(obs))
    assert action.shape == (5, env.action_size) and np.all(np.abs(action) <= 1)
    cfg, agents = experiment.load_agents(out)
    for a, b in zip(jax.tree.leaves(agents), jax.tree.leaves(result["state"].student)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # both [seeds, ...]


@pytest.fixture(scope="module")
def kept_run(base_run, tmp_path_factory):
    out, result = base_run
    kept = tmp_path_factory.mktemp("kept") / "kept"
    scripts.load("export_policies").main([str(out), str(kept), "--seeds", "0"])
    return out, result, kept


def test_a_kept_policy_is_what_the_students_act_with(kept_run, tmp_path):
    """export_policy keeps the chosen seeds' actors and observation statistics, exactly, and
    leaves out the critic and the optimiser; load_policy and load_agents read the kept folder as
    they read the run, and the kept policy acts as the run's."""
    out, result, kept = kept_run
    assert sorted(p.name for p in kept.iterdir()) == [experiment.CONFIG_FILE, experiment.POLICY_FILE]
    cfg, agents = experiment.load_agents(kept)
    trained = result["state"].student
    kept_names, critic_names = set(), set()
    for part in ("params", "obs_stats"):
        pairs = zip(jax.tree_util.tree_flatten_with_path(getattr(agents, part))[0], jax.tree.leaves(getattr(trained, part)))
        for (path, a), b in pairs:
            name = jax.tree_util.keystr(path)
            if "critic_" in name:
                critic_names.add(name)
            else:
                kept_names.add(name)
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:1])
    assert critic_names and any("actor_" in n for n in kept_names)
    with np.load(kept / experiment.POLICY_FILE) as f:
        assert not any("critic_" in n for n in f.files)  # left out of the file
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, domains.make_env(cfg).observation_size))
    np.testing.assert_array_equal(gj.load_policy(kept)(obs), gj.load_policy(out)(obs))
    params = sum(np.asarray(x).nbytes for x in jax.tree.leaves(trained.params)) / len(jax.tree.leaves(trained.params)[0])
    assert (kept / experiment.POLICY_FILE).stat().st_size < 0.75 * params  # seed 0's actor, no critic
    with pytest.raises(SystemExit, match="seeds: must be distinct seed indices in"):
        scripts.load("export_policies").main([str(out), str(tmp_path / "bad"), "--seeds", "3"])


@pytest.mark.slow  # an evaluation compile; the CLI on run folders is tested by default above
def test_evaluate_cli_reads_a_kept_policy(kept_run, capsys):
    kept = kept_run[2]
    scripts.load("evaluate").main([str(kept), "--tasks", "2"])
    assert f"{kept}: success" in capsys.readouterr().out


def test_the_final_table_puts_the_paper_metrics_first_and_no_spread_for_one_seed():
    per_seed = {m: np.array([0.5]) for m in ("return", "overflow", "speed", "success", "timeout", "collision",
                                             "progress", "steps_success", "finished", "nan_actions", "length")}
    nav = domains.get("nav").metrics
    lines = ev.format_report(ev.report(per_seed, 10), nav, seeds=1).splitlines()
    assert [line.split()[0] for line in lines] == [*nav, "-" * len("steps_success"), "finished",
                                                   "length", "nan_actions", "overflow"]
    assert len({len(line) for line in lines if "--" not in line}) == 1 and "±" not in "".join(lines)  # aligned
    two = ev.format_report(ev.report({"success": np.array([0.4, 0.6]), "return": np.array([1.0, 3.0])}, 10),
                           domains.get("quadruped").metrics, seeds=2)
    assert two.splitlines() == ["  success      0.500 ± 0.100", "  return       2.000 ± 1.000"]


def test_the_readme_explains_every_field_of_the_results():
    """Each metric an evaluation reports, for both envs, has a row in README.md's "Reading the
    results"."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Reading the results", 1)[1].split("\n## ", 1)[0]
    reported = {"steps_success", "finished"}  # evaluate._summarise and run_episodes add these
    for env_name in ("nav", "quadruped"):
        cfg = gj.Config.preset(env_name, "tiny")
        env = domains.make_env(cfg)
        task = jax.tree.map(lambda x: x[0], env.sample_target_tasks(jax.random.PRNGKey(0), 1))
        reported |= set(jax.eval_shape(env.reset, jax.random.PRNGKey(0), task).metrics)
    missing = sorted(m for m in reported if f"| `{m}` |" not in section)
    assert not missing, f"README.md's 'Reading the results' does not explain {missing}"
    for word in ("difficulty", "regret", "D_nav", "D_loc"):
        assert word in section


def test_evaluate_is_a_plain_function():
    import types

    assert isinstance(gj.evaluate, types.FunctionType) and gj.evaluate is ev.evaluate


def test_evaluate_cli_on_a_folder_of_runs(base_run, tmp_path, capsys):
    """Every run of the folders given is evaluated; one without a policy (stopped before its first
    checkpoint) is skipped with a warning, the others go on."""
    out, _ = base_run
    unfinished = tmp_path / "runs" / "unfinished"
    unfinished.mkdir(parents=True)
    (unfinished / experiment.CONFIG_FILE).write_text((out / experiment.CONFIG_FILE).read_text())
    path = tmp_path / "eval.json"
    scripts.load("evaluate").main([str(unfinished.parent), str(out.parent), "--tasks", "4", "--json", str(path),
                                   "--csv", str(tmp_path / "eval.csv"), "--html", str(tmp_path / "eval.html"),
                                   "--by-difficulty", "2", "--plot", str(tmp_path / "by_difficulty.png")])
    record = json.loads(path.read_text())
    results = record["results"]
    assert set(results) == {str(out)}
    r = results[str(out)]
    assert 0.0 <= r["mean"]["success"] <= 1.0 and r["num_tasks"] == 4
    # two groups of two tasks, the easier first, whose successes make up the whole evaluation's
    [grouped] = record["by_difficulty"]
    easy, hard = grouped["groups"][str(out)]
    assert easy["num_tasks"] == hard["num_tasks"] == 2 and easy["low"] <= easy["high"] <= hard["low"] <= hard["high"]
    np.testing.assert_allclose(np.add(easy["report"]["per_seed"]["success"], hard["report"]["per_seed"]["success"]) / 2,
                               r["per_seed"]["success"], atol=1e-6)
    assert (tmp_path / "by_difficulty.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    shown = capsys.readouterr()
    assert "| policy |" in shown.out and "success, 4 tasks (held-out:4) by difficulty" in shown.out
    assert f"warning: skipping {unfinished}: checkpoint folder {unfinished / experiment.POLICY_DIR} does not exist" \
        in shown.err
    assert len((tmp_path / "eval.csv").read_text().splitlines()) == 1 + 1
    page = (tmp_path / "eval.html").read_text(encoding="utf-8")
    assert "<caption>4 tasks (held-out:4)</caption>" in page and f"<td>{out}</td><td>1</td>" in page
    assert "success per difficulty group" in page and "data:image/png;base64," in page


def test_evaluate_by_difficulty_needs_its_groups(tmp_path, capsys):
    evaluate = scripts.load("evaluate")
    with pytest.raises(SystemExit):
        evaluate.main(["--env", "nav", "--controllers", "--plot", str(tmp_path / "p.png")])
    assert "--plot draws the --by-difficulty groups: give --by-difficulty K too" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="--by-difficulty 5: more groups than the 4 tasks"):
        evaluate.main(["--env", "nav", "--controllers", "--tasks", "4", "--by-difficulty", "5"])


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 3), st.integers(1, 40), st.integers(1, 8), st.integers(0, 2**31 - 1), st.integers(1, 6))
def test_by_difficulty_groups_rank_the_tasks_and_make_up_the_whole(seeds, n, groups, seed, levels):
    """Groups as equal in size as n allows, in order of difficulty (ties, as at D_nav = 0, are
    common: few distinct levels here), each seed's size-weighted group means the whole mean, and
    a group's report its tasks' metrics by brute force."""
    groups = min(groups, n)
    rng = np.random.default_rng(seed)
    difficulty = rng.integers(0, levels, n) / levels
    per_task = {"success": rng.integers(0, 2, (seeds, n)).astype(np.float32),
                "length": rng.integers(1, 100, (seeds, n)).astype(np.float32)}
    out = ev.by_difficulty(per_task, difficulty, groups)
    sizes = [g["num_tasks"] for g in out]
    assert len(out) == groups and sum(sizes) == n and max(sizes) - min(sizes) <= 1
    assert all(a["high"] <= b["low"] for a, b in zip(out, out[1:])) and all(g["low"] <= g["high"] for g in out)
    whole = sum(np.asarray(g["report"]["per_seed"]["success"]) * g["num_tasks"] for g in out) / n
    np.testing.assert_allclose(whole, per_task["success"].mean(1), atol=1e-6)
    order = np.argsort(difficulty, kind="stable")
    start = 0
    for g in out:  # brute force: the group's tasks are the next ones in rank order
        members = order[start:start + g["num_tasks"]]
        start += g["num_tasks"]
        success, length = per_task["success"][:, members], per_task["length"][:, members]
        np.testing.assert_allclose(g["report"]["per_seed"]["success"], success.mean(1), atol=1e-6)
        steps = (success * length).sum(1) / np.maximum(success.sum(1), 1)
        np.testing.assert_allclose(g["report"]["per_seed"]["steps_success"], steps, rtol=1e-6)
        assert g["low"] == difficulty[members].min() and g["high"] == difficulty[members].max()


def test_by_difficulty_names_what_it_cannot_group():
    per_task = {"success": np.ones((2, 4), np.float32)}
    with pytest.raises(ValueError, match=r"difficulty: shape \(3,\), but the evaluation has 4 tasks"):
        ev.by_difficulty(per_task, np.zeros(3), 2)
    with pytest.raises(ValueError, match="1 of 4 tasks have none"):
        ev.by_difficulty(per_task, np.array([0.0, np.nan, 0.1, 0.2]), 2)
    with pytest.raises(ValueError, match=r"groups: 5, but it must lie in \[1, 4\]"):
        ev.by_difficulty(per_task, np.zeros(4), 5)


@pytest.mark.slow
def test_controllers_on_held_out_maps():
    """The planner drives the C-space shortest path: it reaches the goal on generated maps,
    where driving straight at the goal mostly collides."""
    cfg = _cfg()
    tasks = ev.held_out_tasks(cfg, 8)
    follower = ev.evaluate_controller(cfg, "path_follower", jax.random.PRNGKey(0), tasks=tasks)["mean"]
    straight = ev.evaluate_controller(cfg, "straight_line", jax.random.PRNGKey(0), tasks=tasks)["mean"]
    assert follower["success"] >= 0.75 and follower["collision"] <= 0.25
    assert follower["progress"] > straight["progress"]


def test_the_planned_path_has_no_long_leg():
    """Consecutive path points are at most a cell's diagonal apart, the legs from the start into
    the field and out of it to the goal included (undivided, they put the pursuit target metres
    ahead and the arc cut the field's entry corner), and the path runs from start to goal."""
    grids = np.zeros((3, barn.GRID_SIZE, barn.GRID_SIZE), np.uint8)
    grids[:, list(barn.WALL_ROWS)] = 1
    grids[1, 1:12, 10] = grids[2, 18:29, 20] = 1  # a wall to drive round
    tasks = barn.make_tasks(jax.numpy.asarray(grids))
    points = np.asarray(jax.vmap(controllers.path_points)(tasks))
    steps = np.linalg.norm(np.diff(points, axis=1), axis=-1)
    assert steps.max() <= barn.CELL_SIZE * np.sqrt(2) + 1e-6
    np.testing.assert_allclose(points[:, 0], np.asarray(tasks.start)[:, :2])
    np.testing.assert_allclose(points[:, -1], np.asarray(tasks.goal))


# the real maps on which the follower with undivided first and last legs hit an obstacle at the
# field's entry (success 0.972 on the 250 before the fix)
ENTRY_COLLISIONS = [114, 122, 134, 142, 194, 204, 213]


@pytest.mark.slow
def test_path_follower_crosses_the_real_maps_it_collided_on(barn_npz):
    from gacl_jax.tasks.reference import load_reference

    tasks = jax.tree.map(lambda x: x[np.array(ENTRY_COLLISIONS)], load_reference(barn_npz))
    result = ev.evaluate_controller(_cfg(), "path_follower", jax.random.PRNGKey(0), tasks=tasks)
    assert result["mean"]["success"] == 1.0, result["mean"]


@settings(max_examples=30, deadline=None)
@given(st.floats(-1.0, 2.0), st.floats(-3.14, 3.14))
def test_controller_commands_invert_the_env_mapping(v, omega):
    env = domains.make_env(_cfg())
    action = controllers._to_action(env, np.float32(v), np.float32(omega))
    v_back, omega_back = env._command(action)
    np.testing.assert_allclose([v_back, omega_back], [v, omega], atol=1e-5)


def test_report_statistics_match_numpy():
    x = np.array([0.1, 0.9, 0.4, 0.5, 0.3, 0.8, 0.2, 0.7])
    r = ev.report({"success": x}, num_tasks=10)
    assert r["mean"]["success"] == pytest.approx(x.mean())
    assert r["iqm"]["success"] == pytest.approx(np.sort(x)[2:6].mean())
    lo, hi = r["ci95"]["success"]
    assert lo < x.mean() < hi and x.min() <= lo and hi <= x.max()


@pytest.fixture(scope="module")
def tiny_reproduction(base_run, tmp_path_factory):
    """The folder experiments/reproduce.py wrote at the tiny preset for nav / Base RL (after
    base_run: its compilations are cached); skips where no offscreen OpenGL renders the video."""
    pytest.importorskip("PIL")
    out = tmp_path_factory.mktemp("repro")
    try:
        scripts.load("reproduce").main(["--preset", "tiny", "--envs", "nav", "--methods", "base", "--eval-tasks", "4",
                                        "--video-steps", "20", "--set", f"num_outer_steps={OUTER_STEPS}",
                                        "--out", str(out)])
    except Exception as e:  # rendering needs an offscreen GL (MUJOCO_GL=osmesa or egl)
        if "gl" in type(e).__name__.lower() or "GL" in str(e):
            pytest.skip(f"no offscreen OpenGL here: {e}")
        raise
    return out


def test_reproduce_tiny_writes_tables_figures_video(tiny_reproduction):
    out = tiny_reproduction
    for name in ("results.md", "results.csv", "difficulty.png", "learning.png", "snapshots_nav.png",
                 "rollout_nav.gif", "report.html"):
        assert (out / name).stat().st_size > 0, name
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 2 and "base" in rows[1]
    header, row = rows[0].split(","), rows[1].split(",")
    values = dict(zip(header, row))
    assert all(np.isfinite(float(values[k])) for k in header if k.endswith(("_mean", "_std", "_steps")))
    metrics = experiment.read_metrics(out / "nav" / "base" / experiment.METRICS_FILE)
    assert float(values["student_env_steps"]) == metrics["env_steps_student"][-1]
    assert "Base RL" in (out / "results.md").read_text()
    from PIL import Image

    with Image.open(out / "rollout_nav.gif") as gif:
        assert gif.n_frames > 1
    with Image.open(out / "difficulty.png") as png:
        assert png.size[0] > 100
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "<caption>Main results</caption>" in page and "<td>Base RL</td>" in page
    assert page.count('<img src="data:image/png;base64,') == 3 and page.count('<img src="data:image/gif;base64,') == 1

    # the same command again reuses the finished run (no training: metrics.csv untouched); another
    # config in the same folder is refused
    metrics_file = out / "nav" / "base" / experiment.METRICS_FILE
    before = metrics_file.stat().st_mtime_ns
    args = ["--preset", "tiny", "--envs", "nav", "--methods", "base", "--eval-tasks", "4", "--video-steps", "2",
            "--out", str(out)]
    scripts.load("reproduce").main(args + ["--set", f"num_outer_steps={OUTER_STEPS}"])
    assert metrics_file.stat().st_mtime_ns == before
    with pytest.raises(SystemExit, match="another or an unfinished run"):
        scripts.load("reproduce").main(args + ["--set", f"num_outer_steps={OUTER_STEPS + 1}"])


def test_reproduce_report_opens_offline_in_a_browser(tiny_reproduction, tmp_path):
    """report.html in headless Chromium: nothing on the console (the page's policy refuses any
    load but its data: images, and says so there), every image an inlined one the browser
    decoded, the table; the screenshot is saved in tmp_path."""
    exe = browser.chromium()
    if exe is None:
        pytest.skip(f"no Chromium binary on PATH (looked for {', '.join(browser.NAMES)}): apt-get install chromium")
    shown = browser.open_page(exe, tiny_reproduction / "report.html", tmp_path)
    print(f"screenshot of report.html: {shown['screenshot']}")
    assert shown["console"] == []
    assert shown["tables"] == ["Main results"]
    assert len(shown["images"]) == 4 and all(i["drawn"] and i["width"] > 0 and i["src"].startswith("data:image/")
                                             for i in shown["images"]), shown["images"]
    rollouts = [i for i in shown["images"] if "student on the first held-out task" in i["alt"]]
    assert [(i["src"], i["width"], i["height"]) for i in rollouts] == [("data:image/gif;base64,", 320, 240)]
    assert shown["screenshot"].stat().st_size > 0


def test_reproduce_tables_cover_both_envs(tmp_path):
    """results.csv holds every env's metric columns (blank where an env has none) and one row per
    (env, method); results.md one section per env."""
    reproduce = scripts.load("reproduce")

    def run(metrics, success):
        per_seed = {k: np.full(2, success if k == "success" else 0.5) for k in metrics}
        evaluation = {"mean": {k: float(v.mean()) for k, v in per_seed.items()},
                      "std": {k: 0.0 for k in per_seed}, "per_seed": per_seed, "num_tasks": 8}
        steps = {"step": np.array([1.0, 1.0]), "env_steps_student": np.array([64.0, 64.0]),
                 "env_steps_total": np.array([128.0, 128.0])}
        return {"evaluation": evaluation, "metrics": steps}

    runs = {env: {"base": run(domains.get(env).metrics, 0.25), "gacl": run(domains.get(env).metrics, 0.75)}
            for env in ("nav", "quadruped")}
    reproduce.write_tables(tmp_path, runs)
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["env"], r["method"]) for r in rows] == [("nav", "base"), ("nav", "gacl"), ("quadruped", "base"),
                                                         ("quadruped", "gacl")]
    assert rows[0]["speed_mean"] == "0.5" and rows[0]["distance_mean"] == ""
    assert rows[3]["distance_mean"] == "0.5" and rows[3]["speed_mean"] == "" and rows[3]["success_mean"] == "0.75"
    text = (tmp_path / "results.md").read_text()
    assert "## nav: 8 held-out tasks, 2 seed(s)" in text and "## quadruped: 8 held-out tasks" in text


def test_held_out_tasks_at_fixed_levels():
    """`level` fixes every held-out corridor's difficulty: flat and open at 0, D_loc rising with the
    level on the same features; levels are the quadruped's, and must lie in [0, 1]."""
    from gacl_jax.tasks import terrain

    cfg = gj.Config.preset("quadruped", "tiny")
    by_level = {level: ev.held_out_tasks(cfg, 6, level=level) for level in (0.0, 0.5, 1.0)}
    d = {level: np.asarray(terrain.difficulty(t, cfg.terrain)["D_loc"]) for level, t in by_level.items()}
    assert np.all(d[0.0] == 0) and np.all(d[0.5] > 0) and np.all(d[1.0] > d[0.5])
    np.testing.assert_array_equal(np.asarray(by_level[0.0].start), np.asarray(by_level[1.0].start))
    drawn = np.asarray(terrain.difficulty(ev.held_out_tasks(cfg, 6), cfg.terrain)["D_loc"])
    assert not np.all(np.isin(drawn, np.concatenate(list(d.values()))))  # U(0, 1) levels otherwise
    with pytest.raises(ValueError, match="level: must be in"):
        ev.held_out_tasks(cfg, 6, level=1.5)
    with pytest.raises(ValueError, match="level: difficulty levels belong to the quadruped"):
        ev.held_out_tasks(_cfg(), 6, level=0.5)


def test_evaluate_cli_levels_are_for_the_quadruped(base_run):
    out, _ = base_run
    with pytest.raises(SystemExit, match="--level: quadruped"):
        scripts.load("evaluate").main([str(out), "--tasks", "4", "--level", "0.5"])


def test_reproduce_learning_curve_has_points_only_where_episodes_ended(monkeypatch, tmp_path):
    """An outer step whose rollouts ended no episode reports return 0 over no episodes: not a point
    of the learning curve; difficulty has a point at every step."""
    from gacl_jax import viz

    reproduce = scripts.load("reproduce")
    drawn = {}
    monkeypatch.setattr(viz, "curves_figure", lambda panels, ylabel, path: drawn.setdefault(path.name, panels))
    metrics = {"step": np.array([1.0, 1.0, 2.0, 2.0, 3.0, 3.0]), "seed": np.array([0.0, 1.0] * 3),
               "env_steps_student": np.array([64.0, 64.0, 128.0, 128.0, 192.0, 192.0]),
               "difficulty": np.array([0.1, 0.3, 0.2, 0.2, 0.4, np.nan]),
               "student/return": np.array([0.0, 0.0, 2.0, 0.0, 1.0, 3.0]),
               "student/episodes": np.array([0.0, 0.0, 1.0, 0.0, 2.0, 1.0])}
    reproduce.curve_figures(tmp_path, {"nav": {"base": {"metrics": metrics}}})
    x, y = drawn["learning.png"]["nav"]["Base RL"]
    np.testing.assert_array_equal(x, [128.0, 192.0])
    np.testing.assert_allclose(y, [2.0, 2.0])
    x, y = drawn["difficulty.png"]["nav"]["Base RL"]
    np.testing.assert_array_equal(x, [64.0, 128.0, 192.0])
    np.testing.assert_allclose(y, [0.2, 0.2, 0.4])


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=1, max_size=40))
def test_metrics_csv_keeps_every_float32_bit_in_its_shortest_text(values):
    """Each float32 metric is written as the shortest text that reads back as the same float32
    (at most 9 significant digits, not the 17 of its float64 repr); an integer metric reads back
    as itself. Arbitrary float32 values: subnormals, -0.0 and non-finite ones too."""
    import tempfile

    x = np.asarray(values, np.float32)
    with tempfile.TemporaryDirectory() as d:
        path = pathlib.Path(d) / experiment.METRICS_FILE
        experiment._append_metrics(path, {"a/x": x[None], "count": np.arange(x.size, dtype=np.int32)[None]}, start=0)
        back = experiment.read_metrics(path)
        written = [line.split(",")[2] for line in path.read_text().splitlines()[1:]]
    number = ~np.isnan(x)
    np.testing.assert_array_equal(back["a/x"].astype(np.float32)[number].view(np.int32), x[number].view(np.int32))
    assert np.all(np.isnan(back["a/x"][~number]))
    np.testing.assert_array_equal(back["count"], np.arange(x.size))
    digits = [t.lstrip("-").split("e")[0].replace(".", "").strip("0") for t in written]
    assert max(len(t) for t in digits) <= 9, written


def test_metrics_read_the_same_from_csv_and_gzip_and_find_metrics_prefers_the_live_file(tmp_path):
    import gzip

    text = "step,seed,student/return\n1,0,0.5\n1,1,-2\n2,0,1.25\n2,1,3\n"
    (tmp_path / "gz").mkdir()
    with gzip.open(tmp_path / "gz" / experiment.METRICS_ARCHIVE, "wt") as f:
        f.write(text)
    archived = experiment.read_metrics(experiment.find_metrics(tmp_path / "gz"))
    assert archived["student/return"].tolist() == [0.5, -2.0, 1.25, 3.0]
    (tmp_path / "gz" / experiment.METRICS_FILE).write_text(text.replace("3\n", "4\n"))  # a live run's file wins
    assert experiment.read_metrics(experiment.find_metrics(tmp_path / "gz"))["student/return"][-1] == 4.0
    with pytest.raises(FileNotFoundError, match="neither metrics.csv nor metrics.csv.gz"):
        experiment.find_metrics(tmp_path)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(-2 ** 40, 2 ** 40),
                          st.one_of(st.floats(-1e9, 1e9), st.sampled_from([float("nan"), float("inf")])),
                          st.floats(-1e-3, 1e-3)), min_size=1, max_size=20))
def test_archived_metrics_keep_integers_whole_and_five_significant_digits(tmp_path_factory, rows):
    """experiment.archive_metrics: integral values (steps, env step counts) come back exactly,
    NaN and inf as they were, every other value within half a unit of its fifth significant
    digit (relative 5e-5); the header is kept, and the same metrics give the same bytes."""
    folder = tmp_path_factory.mktemp("archive")
    source = folder / experiment.METRICS_FILE
    with open(source, "w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(["step", "student/return", "student/approx_kl"])
        writer.writerows([[f"{float(a)!r}", repr(float(np.float32(b))), repr(float(np.float32(c)))]
                          for a, b, c in rows])
    want = experiment.read_metrics(source)
    dest = experiment.archive_metrics(source, folder / experiment.METRICS_ARCHIVE)
    got = experiment.read_metrics(dest)
    assert list(got) == list(want)
    np.testing.assert_array_equal(got["step"], want["step"])
    for name in ("student/return", "student/approx_kl"):
        a, b = got[name], want[name]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        finite = np.isfinite(b)
        np.testing.assert_array_equal(a[~finite & ~np.isnan(b)], b[~finite & ~np.isnan(b)])
        assert np.all(np.abs(a[finite] - b[finite]) <= 5e-5 * np.abs(b[finite]) + 1e-300)
    again = experiment.archive_metrics(dest, folder / "again.csv.gz")  # from its own gzip: the same bytes
    assert again.read_bytes() == dest.read_bytes()


def test_archive_metrics_names_a_line_that_is_not_metrics(tmp_path, capsys):
    source = tmp_path / experiment.METRICS_FILE
    source.write_text("step,student/return\n1,0.5\n2,oops\n")
    protocol = scripts.load("protocol")
    with pytest.raises(SystemExit, match="line 3 holds a cell that is not a number"):
        protocol.main(["archive-metrics", str(source), str(tmp_path / "m.csv.gz")])
    with pytest.raises(SystemExit, match="is not a file"):
        protocol.main(["archive-metrics", str(tmp_path / "none.csv"), str(tmp_path / "m.csv.gz")])
    assert not (tmp_path / "m.csv.gz").exists()


def test_teacher_curves_reads_a_committed_protocol_run(tmp_path, capsys):
    """The committed barn250 GACL run (metrics.csv.gz): the summary says what RESULTS.md reports of
    its teacher (entropy falls, the mean latent grows, its tasks get harder), and the figure is drawn."""
    run = scripts.ROOT / "benchmarks" / "data" / "protocol" / "nav" / "barn250" / "student" / "gacl"
    out = tmp_path / "teacher.png"
    assert scripts.load("teacher_curves").main([str(run), "--out", str(out), "--json", str(tmp_path / "t.json")]) == 0
    s = json.loads((tmp_path / "t.json").read_text())
    assert s["teacher/policy_entropy@last"] < s["teacher/policy_entropy@first"] - 1
    assert s["teacher/policy_mean_norm@last"] > s["teacher/policy_mean_norm@first"] + 0.5
    assert s["difficulty_teacher@last"] > s["difficulty_teacher@first"]
    assert out.stat().st_size > 10_000
    with pytest.raises(SystemExit, match="neither metrics.csv nor metrics.csv.gz"):
        scripts.load("teacher_curves").main([str(tmp_path)])


def test_teacher_curves_compares_the_committed_barn50_teacher_runs(tmp_path, capsys):
    """Several runs: one summary column and one line per run. What RESULTS.md says of barn50's
    teachers: CLUTR's (a VAE of random levels) writes harder tasks than GACL's from the start, and
    GACL without grounding ends with harder tasks than GACL."""
    folder = scripts.ROOT / "benchmarks" / "data" / "protocol" / "nav" / "barn50" / "student"
    runs = [str(folder / m) for m in ("gacl", "clutr", "gacl_no_grounding")]
    teacher_curves = scripts.load("teacher_curves")
    with pytest.raises(SystemExit, match="--out: several runs"):
        teacher_curves.main(runs)
    out = tmp_path / "compare.png"
    assert teacher_curves.main(runs + ["--out", str(out), "--json", str(tmp_path / "t.json")]) == 0
    s = json.loads((tmp_path / "t.json").read_text())
    assert set(s) == {"gacl", "clutr", "gacl_no_grounding"}
    assert s["clutr"]["difficulty_teacher@first"] > 2 * s["gacl"]["difficulty_teacher@first"]
    assert s["gacl_no_grounding"]["difficulty_teacher@last"] > s["gacl"]["difficulty_teacher@last"]
    assert np.isnan(s["clutr"]["difficulty_grounded@first"]) and s["gacl"]["difficulty_grounded@first"] > 0  # none grounded
    printed = capsys.readouterr().out
    assert " ".join(printed.split()).startswith("gacl clutr gacl_no_grounding teacher/policy_entropy@first") \
        and out.stat().st_size > 10_000


def test_a_config_saved_before_a_field_was_added_loads_with_the_value_it_ran_with(base_run, tmp_path):
    """nav.lidar_scan and the agents' target_kl came after the first runs were saved: an older
    config.json (without them) loads with what those runs used; any other missing field is
    still named."""
    saved = base_run[0] / experiment.CONFIG_FILE
    record = json.loads(saved.read_text())
    del record["config"]["nav"]["lidar_scan"]
    for agent in ("student", "teacher"):  # target_kl came later still (the antagonist shares student)
        del record["config"][agent]["target_kl"]
    old = tmp_path / "old"
    old.mkdir()
    (old / experiment.CONFIG_FILE).write_text(json.dumps(record))
    loaded = gj.Config.from_dict(experiment.load_run_config(old)["config"])
    assert loaded.nav.lidar_scan == "reference" and loaded.student.target_kl is None
    assert gj.Config.from_dict(json.loads(saved.read_text())["config"]).nav.lidar_scan == "spans"
    del record["config"]["nav"]["v_max"]
    (old / experiment.CONFIG_FILE).write_text(json.dumps(record))
    with pytest.raises(experiment.RunFolderError, match=r"config\.nav\.v_max missing"):
        experiment.load_run_config(old)


def test_evaluate_maps_refuses_an_unsolvable_map_unless_told_to_drop_it(tmp_path, capsys):
    """Maps a user brings may hold one that the robot cannot cross: evaluate.py names it and the
    flag that leaves it out; with the flag it evaluates the rest."""
    tasks = barn.generate(jax.random.PRNGKey(0), 2)
    grids = np.asarray(tasks.grid).copy()
    grids[1, :, 15] = 1  # a wall across the field: no path
    maps = tmp_path / "maps.npz"
    np.savez(maps, grids=grids)
    evaluate = scripts.load("evaluate")
    with pytest.raises(SystemExit, match=r"1 of 2 maps .* indices \[1\] \(--drop-unsolvable drops them\)"):
        evaluate.main(["--env", "nav", "--controllers", "--maps", str(maps)])
    with pytest.warns(UserWarning, match=r"indices \[1\]; dropped"):
        assert evaluate.main(["--env", "nav", "--controllers", "--maps", str(maps), "--drop-unsolvable",
                              "--json", str(tmp_path / "e.json")]) == 0
    assert json.loads((tmp_path / "e.json").read_text())["num_tasks"] == [1]


def test_kl_spikes_counts_the_updates_past_the_threshold_and_the_falls_after_them(tmp_path, capsys):
    """Two seeds written step-major, as a run writes them: seed 0 spikes at step 2 and falls 0.5,
    then recovers; seed 1 spikes at step 4, falls 0.3 for good, and spikes again at its last step
    (no step after it to fall in). A run without the student's approx_kl is named."""
    kl = [[0.01, 0.2, 0.01, 0.01, 0.01], [0.01, 0.01, 0.01, 0.1, 0.3]]
    success = [[0.8, 0.8, 0.3, 0.5, 0.9], [0.5, 0.6, 0.7, 0.7, 0.4]]
    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.csv").write_text("step,seed,student/approx_kl,student/success\n" + "".join(
        f"{t + 1},{s},{kl[s][t]},{success[s][t]}\n" for t in range(5) for s in range(2)))
    kl_spikes = scripts.load("kl_spikes")
    assert kl_spikes.main([str(run), "--json", str(tmp_path / "s.json")]) == 0
    counts = json.loads((tmp_path / "s.json").read_text())[str(run)]
    assert counts == {"updates": 10, "spikes": 3, "drops": 2, "unrecovered": 1, "largest_fall": pytest.approx(0.5)}
    assert str(run) in capsys.readouterr().out
    assert kl_spikes.spikes(experiment.read_metrics(run / "metrics.csv"), 0.25, 3, 0.2)["spikes"] == 1
    (run / "metrics.csv").write_text("step,seed,student/success\n1,0,0.5\n")
    with pytest.raises(SystemExit, match="no student/approx_kl"):
        kl_spikes.main([str(run)])
