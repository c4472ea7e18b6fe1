"""The experimental protocol's fidelity: what each method's task VAE sees, and that the target
task generators (dr, the held-out tasks) follow the config."""
import json

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import gacl_jax as gj
import scripts
from gacl_jax import domains
from gacl_jax.evaluation import held_out_tasks
from gacl_jax.tasks import barn, terrain, vae


@pytest.mark.parametrize("method, data", [("gacl", "reference"), ("gacl_no_grounding", "reference"),
                                          ("gacl_no_task", "reference"), ("gacl_no_performance", "reference"),
                                          ("plr", "reference"), ("accel", "reference"), ("gacl_plr", "reference"),
                                          ("clutr", "random")])
def test_auto_vae_data_never_knows_the_generator(method, data):
    assert vae.training_config(gj.Config(method=method)).data == data
    assert vae.training_config(gj.Config(method=method).override({"vae.data": "reference+generator"})).data \
        == "reference+generator"


def test_reference_only_needs_no_extra_tasks_but_the_others_do():
    gj.Config().override({"vae.data": "reference", "vae.extra_tasks": 0})
    for data in ("random", "reference+generator"):
        with pytest.raises(gj.ConfigError, match=r"^vae\.extra_tasks:.*must be > 0"):
            gj.Config().override({"vae.data": data, "vae.extra_tasks": 0})


def small_reference(cfg):
    """Two valid tasks of cfg.env made without the generator's rejection sampling (cheap to compile)."""
    if cfg.env == "quadruped":
        return terrain.generate(jax.random.key(1), 2, cfg.terrain)
    grids = np.zeros((2, barn.GRID_SIZE, barn.GRID_SIZE), np.uint8)
    grids[:, [0, -1]] = 1
    grids[1, 3:9, 10:14] = 1
    return barn.make_tasks(grids)


@pytest.mark.parametrize("env", ["nav", "quadruped"])
def test_training_images_follow_vae_data(env):
    cfg = gj.Config.preset(env, "tiny").override({"vae.extra_tasks": 6})
    reference = small_reference(cfg)
    codec = domains.make_codec(cfg)
    images = {data: np.asarray(vae._training_images(cfg.override({"vae.data": data}).vae, codec, reference,
                                                    jax.random.key(0)))
              for data in ("reference", "random", "reference+generator")}
    ref = np.asarray(codec.to_image(reference))
    np.testing.assert_array_equal(images["reference"], ref)
    assert images["random"].shape == (6,) + ref.shape[1:]
    # no random level is a reference task, and the generator's tasks come after the reference set
    assert not any(np.array_equal(r, x) for r in images["random"] for x in ref)
    np.testing.assert_array_equal(images["reference+generator"][:len(ref)], ref)
    assert images["reference+generator"].shape == (len(ref) + 6,) + ref.shape[1:]


def test_vae_cache_tells_clutr_and_gacl_apart():
    gacl = gj.Config.preset("nav", "tiny")
    clutr = gacl.replace(method="clutr")
    reference = small_reference(gacl)
    key = jax.random.key(0)
    codec = domains.make_codec(gacl)

    def name(cfg):
        return vae._cache_name(vae.training_config(cfg), codec, reference, key)

    assert name(gacl) != name(clutr)
    assert name(gacl) == name(gacl.replace(method="gacl_no_task"))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), max_density=st.floats(0.0, 1.0))
def test_random_grids_have_walls_and_bounded_density(seed, max_density):
    grids = np.asarray(barn.random_grids(jax.random.key(seed), 8, max_density))
    assert grids.shape == (8, barn.GRID_SIZE, barn.GRID_SIZE) and grids.dtype == np.uint8
    assert set(np.unique(grids)) <= {0, 1}
    assert np.all(grids[:, [0, -1]] == 1)
    interior = grids[:, 1:-1]
    # each map's density is drawn below max_density; allow binomial noise over 840 cells
    assert np.all(interior.mean((1, 2)) <= max_density + 4 * np.sqrt(0.25 / interior[0].size))


def test_random_terrain_is_valid_and_unlike_the_generator():
    cfg = terrain.TerrainConfig()
    tasks = terrain.random_terrain(jax.random.key(0), 16, cfg)
    terrain.check_heightmaps(np.asarray(tasks.floor), np.asarray(tasks.ceiling), cfg)
    gap = np.asarray(tasks.ceiling - tasks.floor)
    x, _ = terrain.grid_xy(cfg)
    field = np.asarray(x) >= cfg.start_area
    # random relief everywhere past the start area, where the generator's level-0 corridors are flat
    assert np.asarray(tasks.floor)[:, field].std() > 0.05 and gap[:, field].std() > 0.05


def test_nav_target_tasks_follow_cfg_barn():
    """dr and the held-out maps draw from cfg.barn's generator, not the default one (whose maps
    are about 0.19 dense)."""
    sparser = gj.Config.preset("nav", "tiny").override({"barn.fill_probabilities": (0.1,)})
    reference = small_reference(sparser)
    key = jax.random.PRNGKey(domains.HELD_OUT_SEED)
    maps = np.asarray(domains.make(sparser, reference).env.sample_target_tasks(key, 4).grid)
    np.testing.assert_array_equal(maps, np.asarray(barn.generate(key, 4, sparser.barn, return_grids=True)))
    assert maps[:, 1:-1].mean() < 0.1
    held = np.asarray(held_out_tasks(sparser, 4, reference=reference).grid)
    np.testing.assert_array_equal(held, maps)


def test_quadruped_target_tasks_follow_cfg_terrain():
    default = gj.Config.preset("quadruped", "tiny")
    changed = default.override({"terrain.bump_height": 0.05, "terrain.num_beams": 0})
    a = held_out_tasks(default, 4, reference=small_reference(default), level=1.0)
    b = held_out_tasks(changed, 4, reference=small_reference(changed), level=1.0)
    assert not np.array_equal(np.asarray(a.floor), np.asarray(b.floor))
    assert float(np.max(np.asarray(b.ceiling - b.floor))) <= changed.terrain.free_gap + 1e-6


def test_protocol_budgets_are_equal_student_or_equal_total_steps():
    protocol = scripts.load("protocol")
    for env in ("nav", "quadruped"):
        n = protocol.SIZES[env]["num_outer_steps"]
        for method in ("gacl", "clutr", "gacl_no_task", "gacl_plr"):
            assert protocol.outer_steps(env, method, "student") == protocol.outer_steps(env, method, "total") == n
        for method in ("base", "manual", "plr", "accel"):  # no antagonist: twice the steps for equal total
            assert protocol.outer_steps(env, method, "student") == n
            assert protocol.outer_steps(env, method, "total") == 2 * n
        cfg = protocol.config(env, "gacl", "student")
        size = protocol.SIZES[env]
        assert (cfg.num_envs, cfg.rollout_steps, cfg.num_outer_steps) == (size["num_envs"], size["rollout_steps"], n)
        assert cfg.num_envs * cfg.rollout_steps * n >= (25e6 if env == "nav" else 50e6)
        assert vae.training_config(cfg).data == "reference"  # the VAE knows T_real only
    quadruped = protocol.config("quadruped", "base", "total").quadruped  # the fast variant, every method
    assert (quadruped.control, quadruped.contacts, quadruped.solver_iterations, quadruped.ls_iterations) == ("pd", "feet", 1, 5)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=2, max_size=8), st.lists(st.floats(0, 1), min_size=2, max_size=8),
       st.floats(-0.5, 0.5))
def test_difference_interval_holds_the_difference_and_moves_with_a_shift(x, y, shift):
    """The point estimate is the difference of means; the bootstrap interval lies within the
    extremes any resample can reach, collapses for constant samples, and shifting x shifts all
    three by the same amount."""
    protocol = scripts.load("protocol")
    d, lo, hi = protocol.difference_interval(x, y)
    assert d == pytest.approx(np.mean(x) - np.mean(y), abs=1e-12)
    assert min(x) - max(y) - 1e-12 <= lo <= hi <= max(x) - min(y) + 1e-12
    if np.ptp(x) == 0 and np.ptp(y) == 0:
        assert lo == pytest.approx(d) and hi == pytest.approx(d)
    d2, lo2, hi2 = protocol.difference_interval(np.asarray(x) + shift, y)
    assert (d2, lo2, hi2) == pytest.approx((d + shift, lo + shift, hi + shift), abs=1e-9)


def test_difference_interval_excludes_zero_only_for_a_clear_gap():
    protocol = scripts.load("protocol")
    _, lo, hi = protocol.difference_interval([0.93, 0.95, 0.92, 0.94, 0.93], [0.86, 0.87, 0.85, 0.88, 0.87])
    assert lo > 0.04 and hi < 0.09
    _, lo, hi = protocol.difference_interval([0.80, 0.95, 0.70, 0.90, 0.85], [0.86, 0.87, 0.85, 0.88, 0.82])
    assert lo < 0 < hi


@pytest.mark.slow
def test_protocol_smoke_run_evaluates_keeps_and_tabulates(tmp_path, barn_npz):
    """The whole protocol at the tiny preset: a limited T_real of 50 real maps, the three nav test
    sets, the kept students and the tables (about 5 minutes on two cores)."""
    protocol = scripts.load("protocol")
    common = ["--results", str(tmp_path), "run", "--env", "nav", "--reference", "barn50", "--smoke",
              "--maps", str(barn_npz), "--test-tasks", "4"]
    protocol.main(common + ["--method", "base"])
    folder = protocol.run_folder(tmp_path, "nav", "barn50", "student", "base")
    record = json.loads((folder / "evaluation.json").read_text())
    assert set(record["tasks"]) == {"generated", "hard", "real_rest"} and record["tasks"]["real_rest"] == 200
    assert gj.load_policy(folder / protocol.KEPT_DIR, seed=1) is not None
    protocol.main(["--results", str(tmp_path), "tables"])
    assert "| base | " in (tmp_path / "tables.md").read_text()


def _fake_run(protocol, results, method, successes, base_seed=0, kl=None, tag=None, reference="barn250"):
    """An evaluated run of `method` (nav, equal student steps) with these per-seed successes, over
    two outer steps; `kl` [seed][step]: the student's approx_kl in its metrics."""
    from gacl_jax.evaluation import report

    folder = protocol.run_folder(results, "nav", reference, "student", method, base_seed, tag)
    folder.mkdir(parents=True)
    record = {"tasks": {"generated": 10}, "reports": {"generated": report({"success": list(successes)}, 10)}}
    (folder / "evaluation.json").write_text(json.dumps(record))
    if kl is None:
        (folder / "metrics.csv").write_text("step,seed,env_steps_student,env_steps_total\n"
                                            + "".join(f"1,{s},100,200\n" for s in range(len(successes))))
    else:
        (folder / "metrics.csv").write_text("step,seed,env_steps_student,env_steps_total,student/approx_kl\n" + "".join(
            f"{t + 1},{s},{100 * (t + 1)},{200 * (t + 1)},{kl[s][t]}\n" for t in range(2) for s in range(len(successes))))


def test_protocol_pools_a_runs_further_seeds_and_plans_the_missing_ones(tmp_path, capsys):
    protocol = scripts.load("protocol")
    _fake_run(protocol, tmp_path, "base", [0.5] * 5)
    _fake_run(protocol, tmp_path, "gacl", [0.6, 0.7, 0.8])
    protocol.main(["--results", str(tmp_path), "plan"])
    plan = capsys.readouterr().out
    assert "short  python experiments/protocol.py run --env nav --reference barn250 --budget student " \
           "--method gacl --time-limit 7 --seeds 2 --base-seed 1   (3 of 5 seeds)" \
           "   # device: PROTOCOL_SEEDS=2 bash benchmarks/protocol_call.sh nav/barn250/student/gacl/1" in plan
    assert "--method clutr --time-limit 7   # device: bash benchmarks/protocol_call.sh nav/barn250/student/clutr" in plan
    # a quadruped run with an antagonist: two long calls on one warm machine; one without: the default
    assert "--method gacl --time-limit 7   # device: PROTOCOL_MINUTES=8.3 bash benchmarks/protocol_call.sh " \
           "quadruped/generated250/student/gacl   (twice in a row on one warm machine" in plan
    assert "--method base --time-limit 7   # device: bash benchmarks/protocol_call.sh quadruped/" in plan
    assert "done   python experiments/protocol.py run --env nav --reference barn250 --budget student --method base " in plan
    _fake_run(protocol, tmp_path, "gacl", [0.9, 1.0], base_seed=1, kl=[[0.01, 6.5], [0.3, 0.02]])
    _fake_run(protocol, tmp_path, "gacl", [0.0] * 5, tag="kl005")  # investigation runs stay out of plan and tables
    _fake_run(protocol, tmp_path, "gacl", [0.0] * 2, base_seed=1, tag="kl005")
    assert protocol.run_folder(tmp_path, "nav", "barn250", "student", "gacl", 1).name == "gacl-base-seed-1"
    protocol.main(["--results", str(tmp_path), "plan"])
    assert "done   python experiments/protocol.py run --env nav --reference barn250 --budget student --method gacl " \
        in capsys.readouterr().out
    protocol.main(["--results", str(tmp_path), "tables"])
    table = (tmp_path / "tables.md").read_text()
    # the five seeds pooled: mean 0.8, std sqrt(0.02), 30 points above base
    assert "| gacl | 5 | 0.0 M / 0.0 M | 0.800 ± 0.141 " in table and "| +30.0 [" in table
    # per seed, base seed 0's run first; the further run's metrics name each seed's largest KL and its step
    assert "- gacl: 0.600, 0.700, 0.800, 0.900 (KL 6.5 @ 2), 1.000 (KL 0.3 @ 1)" in table


def test_ablations_read_against_the_full_method_and_the_main_rows_against_base_rl(tmp_path):
    protocol = scripts.load("protocol")
    for method, success in (("base", 0.5), ("gacl", 0.8), ("clutr", 0.75), ("gacl_no_grounding", 0.7), ("gacl_no_task", 0.9)):
        _fake_run(protocol, tmp_path, method, [success - 0.01, success, success + 0.01], reference="barn50")
    protocol.main(["--results", str(tmp_path), "tables"])
    table = (tmp_path / "tables.md").read_text()
    main, ablations = table.split("## nav, T_real = barn50: Table II: ablations")
    assert "| vs base, generated |" in main and "| vs gacl, generated |" in ablations
    def difference(text, method):  # the row's last cell
        return next(line for line in text.splitlines() if line.startswith(f"| {method} |")).split("|")[-2].strip()

    assert difference(main, "gacl").startswith("+30.0 [")
    assert "gacl vs clutr, in points [95 % interval]: generated +5.0 [" in main
    assert difference(ablations, "gacl") == ""  # the reference row has no difference with itself
    assert difference(ablations, "gacl_no_grounding").startswith("-10.0 [")
    assert difference(ablations, "gacl_no_task").startswith("+10.0 [")


def test_investigation_runs_change_the_setting_in_a_folder_of_their_own(tmp_path):
    protocol = scripts.load("protocol")
    assert protocol.config("nav", "gacl", "student", overrides={"student.target_kl": "0.05"}).student.target_kl == 0.05
    assert protocol.config("nav", "gacl", "student").student.target_kl is None
    assert protocol.run_folder(tmp_path, "nav", "barn250", "student", "gacl", 1, "kl005").name == "gacl-base-seed-1-kl005"
    run = ["--results", str(tmp_path), "run", "--env", "nav", "--method", "base"]
    with pytest.raises(SystemExit, match="--set and --tag go together"):
        protocol.main(run + ["--set", "student.target_kl=0.05"])
    with pytest.raises(SystemExit, match="--tag: letters, digits"):
        protocol.main(run + ["--set", "student.target_kl=0.05", "--tag", "a/b"])
    with pytest.raises(SystemExit, match="--set: .*no_such_field"):
        protocol.main(run + ["--set", "student.no_such_field=1", "--tag", "x"])
    # resuming a tagged run under another value of its --set field is refused, naming both values
    folder = protocol.run_folder(tmp_path, "nav", "barn250", "student", "base", tag="kl005")
    folder.mkdir(parents=True)
    saved = scripts.ROOT / "benchmarks" / "data" / "protocol" / "nav" / "barn250" / "total" / "base" / "config.json"
    (folder / "config.json").write_text(saved.read_text())
    with pytest.raises(SystemExit, match="holds a run with None, not 0.05"):
        protocol.main(run + ["--set", "student.target_kl=0.05", "--tag", "kl005"])


def test_limited_maps_writes_the_reference_set_the_barn50_runs_trained_on(tmp_path, barn_npz, capsys):
    """The file evaluates barn50's students on their own training maps: its tasks hash to the
    reference_sha256 that the committed barn50 runs recorded."""
    from gacl_jax.experiment import tasks_sha256
    from gacl_jax.tasks.reference import load_reference

    protocol = scripts.load("protocol")
    out = tmp_path / "barn50.npz"
    protocol.main(["limited-maps", str(out), "--maps", str(barn_npz)])
    assert "wrote barn50's 50 maps" in capsys.readouterr().out
    with np.load(out) as f, np.load(barn_npz) as real:
        assert len(f["grids"]) == 50 and set(f["world_ids"]) <= set(real["world_ids"])
    committed = scripts.ROOT / "benchmarks" / "data" / "protocol" / "nav" / "barn50" / "student" / "base" / "config.json"
    assert tasks_sha256(load_reference(out)) == json.loads(committed.read_text())["reference_sha256"]
    with pytest.raises(SystemExit, match="real BARN maps are not at"):
        protocol.main(["limited-maps", str(out), "--maps", str(tmp_path / "missing.npz")])


def test_each_investigation_changes_the_protocols_setting_of_a_run_it_has():
    from gacl_jax.config import parse_overrides

    protocol = scripts.load("protocol")
    folders = {(job.tag, job.env, job.reference, job.method, job.base_seed) for job in protocol.INVESTIGATIONS}
    assert len(folders) == len(protocol.INVESTIGATIONS)
    for job in protocol.INVESTIGATIONS:
        assert job.reference in protocol.REFERENCES[job.env] and job.method in protocol.MAIN + protocol.ABLATIONS
        overrides = parse_overrides(list(job.sets))
        changed = protocol.config(job.env, job.method, "student", overrides=overrides).to_dict()
        plain = protocol.config(job.env, job.method, "student").to_dict()
        for dotted, value in overrides.items():
            *sections, field = dotted.split(".")
            now, before = changed, plain
            for section in sections:
                now, before = now[section], before[section]
            assert str(now[field]) == value and now[field] != before[field], dotted


def test_investigations_are_planned_and_tabulated_beside_the_run_they_rerun(tmp_path, capsys):
    protocol = scripts.load("protocol")
    job = next(j for j in protocol.INVESTIGATIONS if j.tag == "kl005")
    _fake_run(protocol, tmp_path, "base", [0.5] * 5)
    _fake_run(protocol, tmp_path, "gacl", [0.95, 0.35], base_seed=1)
    protocol.main(["--results", str(tmp_path), "plan"])
    plan = capsys.readouterr().out
    assert ("todo   python experiments/protocol.py run --env nav --reference barn250 --method gacl --time-limit 7 "
            "--seeds 2 --base-seed 1 --set student.target_kl=0.05 --tag kl005   # device: "
            'PROTOCOL_SET="student.target_kl=0.05" PROTOCOL_TAG=kl005 PROTOCOL_SEEDS=2 '
            "bash benchmarks/protocol_call.sh nav/barn250/student/gacl/1   (" + job.question + ")") in plan
    assert ('# device: PROTOCOL_MINUTES=8.3 PROTOCOL_SET="curriculum.teacher_horizon=1 teacher.num_minibatches=64" '
            "PROTOCOL_TAG=tsteps bash benchmarks/protocol_call.sh quadruped/generated250/student/gacl") in plan
    _fake_run(protocol, tmp_path, "gacl", [0.94, 0.93], base_seed=1, tag="kl005")
    protocol.main(["--results", str(tmp_path), "plan"])
    assert "done   python experiments/protocol.py run --env nav --reference barn250 --method gacl --time-limit 7 " \
           "--seeds 2 --base-seed 1 --set student.target_kl=0.05 --tag kl005   (" in capsys.readouterr().out
    protocol.main(["--results", str(tmp_path), "tables"])
    table = (tmp_path / "tables.md").read_text()
    assert "## Investigations" in table
    assert "  - generated: 0.940, 0.930 (the protocol's run: 0.950, 0.350)" in table
    assert ("  - the student's largest PPO approx_kl per seed and its outer step, beside the success on generated: "
            "0.940, 0.930\n") in table  # the fake run's metrics hold no approx_kl
    # no base rerun under kl005: the rerun beside the protocol's Base RL row, (0.94 + 0.93) / 2 - 0.5
    assert ("- **kl005** (nav, barn250, gacl), minus the protocol's base (5 seeds) in points [95 % interval]: "
            "generated +43.5 [") in table


def test_an_investigation_of_gacl_and_base_under_one_tag_is_tabulated_as_their_difference(tmp_path, capsys):
    """envs128 reruns gacl and base at the paper's 128 envs with 4x the outer steps (the same
    student env steps): both are planned, and once both are evaluated tables prints gacl - base."""
    protocol = scripts.load("protocol")
    jobs = [j for j in protocol.INVESTIGATIONS if j.tag == "envs128"]
    assert sorted(j.method for j in jobs) == ["base", "gacl"]
    cfg = protocol.config("nav", "gacl", "student", overrides=dict(item.split("=") for item in jobs[0].sets))
    size = protocol.SIZES["nav"]
    assert cfg.num_envs == 128 and cfg.num_envs * cfg.num_outer_steps == size["num_envs"] * size["num_outer_steps"]
    _fake_run(protocol, tmp_path, "base", [0.5] * 5)
    protocol.main(["--results", str(tmp_path), "plan"])
    plan = capsys.readouterr().out
    for method in ("gacl", "base"):
        assert (f'PROTOCOL_SET="num_envs=128 num_outer_steps=1536" PROTOCOL_TAG=envs128 bash '
                f"benchmarks/protocol_call.sh nav/barn250/student/{method}") in plan
    _fake_run(protocol, tmp_path, "gacl", [0.9, 0.8, 0.9, 0.8, 0.9], tag="envs128")
    protocol.main(["--results", str(tmp_path), "tables"])
    assert "gacl - base" not in capsys.readouterr().out  # base's rerun still missing
    _fake_run(protocol, tmp_path, "base", [0.7] * 5, tag="envs128")
    protocol.main(["--results", str(tmp_path), "tables"])
    assert "- **envs128**, gacl - base in points [95 % interval]: generated +16.0 [" in capsys.readouterr().out


def test_a_script_piped_into_a_reader_that_stops_early_ends_quietly(tmp_path):
    """`protocol.py plan | true`: the reader is gone before the script's first line (it imports
    for seconds first), and the script ends without a BrokenPipeError traceback."""
    import subprocess
    import sys

    script = scripts.ROOT / "experiments" / "protocol.py"
    done = subprocess.run(f"'{sys.executable}' '{script}' plan | true", shell=True, capture_output=True, text=True,
                          timeout=120, env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr


def test_an_evaluation_cut_off_resumes_at_the_first_test_set_not_saved(tmp_path):
    """A call whose time runs out mid-evaluation (the quadruped's second device call, session 21)
    keeps the sets it finished: the next call evaluates only the rest, a set saved at another size
    again, and writes the same record as an evaluation that ran through; no partial file is left."""
    protocol = scripts.load("protocol")
    sets = {name: np.zeros((n, 2)) for name, n in (("a", 3), ("b", 4), ("c", 5))}
    evaluated = []

    def evaluate(tasks, cut_at=None):
        n = len(tasks)
        if n == cut_at:
            raise TimeoutError("the call's time limit")
        evaluated.append(n)
        return {"num_tasks": n, "mean": {"success": n / 10}, "std": {"success": 0.0},
                "per_seed": {"success": np.full(2, n / 10)}}

    through, folder = tmp_path / "through", tmp_path / "cut"
    through.mkdir(), folder.mkdir()
    whole = protocol.evaluate_test_sets(through, sets, evaluate)
    assert evaluated == [3, 4, 5] and not (through / protocol.PARTIAL_EVALUATION_FILE).exists()
    evaluated.clear()
    with pytest.raises(TimeoutError):
        protocol.evaluate_test_sets(folder, sets, lambda t: evaluate(t, cut_at=5))
    assert evaluated == [3, 4] and not (folder / protocol.EVALUATION_FILE).exists()
    evaluated.clear()
    resumed = protocol.evaluate_test_sets(folder, sets | {"b": np.zeros((6, 2))}, evaluate)
    assert evaluated == [6, 5]  # "a" came from the saved part; "b" was saved at 4 tasks, not 6
    assert resumed["tasks"] == {"a": 3, "b": 6, "c": 5}
    assert json.loads((folder / protocol.EVALUATION_FILE).read_text()) == resumed
    assert not (folder / protocol.PARTIAL_EVALUATION_FILE).exists()
    assert resumed["reports"]["a"] == whole["reports"]["a"] == json.loads(json.dumps(whole["reports"]["a"]))


def test_difficulty_places_each_test_set_and_t_real_on_the_difficulty_axis(tmp_path, barn_npz, capsys, monkeypatch):
    """`protocol.py difficulty`: one row per test set and one for T_real (barn50's 50 maps), each
    the count, mean and percentiles of the domain's difficulty over its own tasks; the same table
    goes to --out; a reference the env lacks is named. (Test sets of real maps stand in for the
    generated ones, whose generator takes long to compile on a CPU; tests above check those.)"""
    from gacl_jax import domains
    from gacl_jax.tasks.reference import load_reference

    protocol = scripts.load("protocol")
    real = load_reference(barn_npz)
    fake = {"first": jax.tree.map(lambda x: x[:5], real), "last": jax.tree.map(lambda x: x[-5:], real)}
    monkeypatch.setattr(protocol, "test_sets", lambda cfg, reference, maps, num_tasks: fake)
    out = tmp_path / "difficulty.md"
    assert protocol.main(["difficulty", "--reference", "barn50", "--tasks", "5", "--maps", str(barn_npz),
                          "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.read_text() == printed
    rows = {line.split(" | ")[0].strip("| "): [float(c.strip(" |")) for c in line.split(" | ")[1:]]
            for line in printed.splitlines() if line.startswith("| ") and not line.startswith(("| set", "| ---"))}
    assert {name: int(cells[0]) for name, cells in rows.items()} == {"T_real (barn50)": 50, "first": 5, "last": 5}
    domain = domains.make(protocol.config("nav", "base", "student"), real)
    for name, tasks in fake.items():
        d = np.asarray(domain.difficulty(tasks))
        np.testing.assert_allclose(rows[name][1:], [d.mean(), *np.percentile(d, [10, 50, 90])], atol=5e-4)
    with pytest.raises(SystemExit, match="--reference: the quadruped has only 'generated250'"):
        protocol.main(["difficulty", "--env", "quadruped", "--reference", "barn50"])
