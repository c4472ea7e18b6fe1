"""Sweeps: a hyperparameter vmapped with the seeds (train(key, hparams)), which fields can be
swept, the CLI's --sweep, and results grouped per value (metrics.csv's sweep_value column and
sweep_summary.json).

The sweeps run on the MJX cart (tests/interop_envs.py) through a custom domain. By default the
vmapped values x seeds program is only traced (no compile); training it (the learning rate acts
in the update only, each row equals a plain run of its value), the epsilon sweep on GACL and the
CLI end to end are slow.
"""
import json

import jax
import numpy as np
import pytest

import gacl_jax as gj
import interop_envs as ie
import scripts
from gacl_jax import domains, experiment
from gacl_jax.train import SWEEPABLE, check_hparams, sweep_field

LEARNING_RATES = (1e-3, 3e-2)
SEEDS = 2



def _cart_cfg(**overrides):
    return gj.Config.preset("quadruped", "tiny", method="dr", **overrides)


def _cart_train(cfg):
    env = ie.adapter()
    domain = domains.Domain(cfg, env, env.sample_target_tasks(jax.random.PRNGKey(0), 8), lambda t: t.mass)
    return gj.make_train(cfg, domain=domain)


# ---- which fields, which values -----------------------------------------------------------------


def test_sweep_field_names():
    assert sweep_field("epsilon") == "curriculum.epsilon"
    assert sweep_field("learning_rate") == "student.learning_rate"
    assert sweep_field("student.ent_coef") == "student.ent_coef"
    for name in ("num_envs", "student.hidden_sizes", "teacher.learning_rate", "vae.latent_dim", "nope"):
        with pytest.raises(gj.ConfigError, match=f"^{name}: cannot be swept.*changes array shapes"):
            sweep_field(name)


def test_sweep_values_are_checked_as_the_config_checks_them():
    cfg = gj.Config.preset("nav", "tiny", method="gacl")
    check_hparams(cfg, {"curriculum.epsilon": [0.1, 0.25, 0.5], "student.ent_coef": 0.01})
    with pytest.raises(gj.ConfigError, match=r"^curriculum.epsilon: must be in \[0.0, 1.0\], got 1.5"):
        check_hparams(cfg, {"curriculum.epsilon": [0.1, 1.5]})
    with pytest.raises(gj.ConfigError, match="^student.learning_rate: must be > 0, got -0.001"):
        check_hparams(cfg, {"student.learning_rate": np.array([-1e-3])})
    for method in ("base", "gacl_no_grounding", "paired", "clutr", "plr"):
        with pytest.raises(gj.ConfigError, match=f"^curriculum.epsilon: has no effect: method '{method}'"):
            check_hparams(cfg.replace(method=method), {"curriculum.epsilon": [0.1]})
    check_hparams(cfg.replace(method="gacl_plr"), {"curriculum.epsilon": [0.1]})
    with pytest.raises(gj.ConfigError, match="^num_envs: cannot be swept"):
        check_hparams(cfg, {"num_envs": [4, 8]})
    with pytest.raises(gj.ConfigError, match="distinct values"):
        experiment.check_sweep(cfg, {"field": "epsilon", "values": [0.1, 0.1]})
    assert experiment.check_sweep(cfg, {"field": "epsilon", "values": [0.1, 1]}) == {
        "field": "curriculum.epsilon", "values": [0.1, 1.0]}
    assert set(SWEEPABLE) >= {"curriculum.epsilon", "student.learning_rate", "student.ent_coef"}


def test_cli_reads_a_sweep():
    run = scripts.load("run")
    assert run.parse_sweep("epsilon=0.1,0.25,0.5") == {"field": "epsilon", "values": [0.1, 0.25, 0.5]}
    assert run.parse_sweep(None) is None
    for bad in ("epsilon", "epsilon=", "=0.1", "epsilon=a,b"):
        with pytest.raises(SystemExit, match="--sweep expects"):
            run.parse_sweep(bad)
    assert run.parse_args(["--sweep", "ent_coef=0,0.01"]).sweep == "ent_coef=0,0.01"


# ---- one program, values x seeds ----------------------------------------------------------------


def _layout():
    return experiment.sweep_layout(SEEDS, 0, {"field": "student.learning_rate", "values": list(LEARNING_RATES)})


def test_sweep_layout_pairs_every_value_with_the_same_seeds():
    keys, hparams, per_run = _layout()
    assert per_run == [LEARNING_RATES[0]] * SEEDS + [LEARNING_RATES[1]] * SEEDS
    np.testing.assert_allclose(hparams["student.learning_rate"], per_run, rtol=1e-6)
    np.testing.assert_array_equal(keys[:SEEDS], keys[SEEDS:])
    np.testing.assert_array_equal(keys[:SEEDS], jax.random.split(jax.random.PRNGKey(0), SEEDS))
    keys, hparams, per_run = experiment.sweep_layout(3, 5, None)
    assert hparams == {} and per_run is None
    np.testing.assert_array_equal(keys, jax.random.split(jax.random.PRNGKey(5), 3))


def test_a_sweep_is_one_program_over_values_and_seeds():
    """The whole train scan traces with the swept value as a batched array (no Python use of
    the value anywhere): metrics [runs, steps], the value kept per run in the state."""
    cfg = _cart_cfg()
    keys, hparams, _ = _layout()
    out = jax.eval_shape(jax.vmap(_cart_train(cfg)), keys, hparams)
    runs = len(LEARNING_RATES) * SEEDS
    assert out.state.hparams["student.learning_rate"].shape == (runs,)
    assert {v.shape for v in out.metrics.values()} == {(runs, cfg.num_outer_steps)}


@pytest.fixture(scope="module")
def lr_sweep():
    """The cart trained with LEARNING_RATES x SEEDS runs in one vmapped program."""
    cfg = _cart_cfg()
    train = _cart_train(cfg)
    keys, hparams, per_run = _layout()
    init = jax.jit(jax.vmap(train.init))(keys, hparams)
    out = jax.block_until_ready(jax.jit(jax.vmap(train))(keys, hparams))
    return cfg, keys, per_run, init, out


@pytest.mark.slow
def test_swept_value_acts_in_the_update_only(lr_sweep):
    """Runs with the same seed collect the same first rollout (the learning rate acts only in the
    update), then part; the larger learning rate moves the student further from its start."""
    cfg, _, per_run, init, out = lr_sweep
    np.testing.assert_allclose(out.state.hparams["student.learning_rate"], per_run, rtol=1e-6)
    for a in jax.tree.leaves(init.student.params):  # same seed, same initial student
        np.testing.assert_array_equal(a[:SEEDS], a[SEEDS:])
    for k, v in out.metrics.items():
        assert v.shape == (2 * SEEDS, cfg.num_outer_steps), k
        assert np.all(np.isfinite(v)), k
    np.testing.assert_array_equal(out.metrics["student/return"][:SEEDS, 0], out.metrics["student/return"][SEEDS:, 0])

    def moved(run):
        return np.sqrt(sum(float(np.sum((np.asarray(a)[run] - np.asarray(b)[run]) ** 2))
                           for a, b in zip(jax.tree.leaves(out.state.student.params),
                                           jax.tree.leaves(init.student.params))))

    for s in range(SEEDS):
        assert moved(SEEDS + s) > 3 * moved(s), f"seed {s}"


@pytest.mark.slow
def test_each_sweep_row_is_the_plain_run_of_its_value(lr_sweep):
    """Row r of the vmapped sweep equals make_train(cfg with that value) run alone on that
    seed, to float tolerance (batching reorders reductions)."""
    cfg, keys, per_run, _, out = lr_sweep
    for r in (0, 2 * SEEDS - 1):
        alone = jax.jit(_cart_train(cfg.override({"student.learning_rate": per_run[r]})))(keys[r])
        for k, v in alone.metrics.items():
            np.testing.assert_allclose(out.metrics[k][r], v, rtol=2e-4, atol=1e-6, err_msg=f"run {r}: {k}")
        for a, b in zip(jax.tree.leaves(out.state.student), jax.tree.leaves(alone.state.student)):
            np.testing.assert_allclose(np.asarray(a)[r], b, rtol=2e-4, atol=1e-6, err_msg=f"run {r}: student")


@pytest.mark.slow
def test_epsilon_sweep_sets_the_teachers_grounding_probability():
    from gacl_jax.tasks import vae

    cfg = gj.Config.preset("nav", "tiny", method="gacl", reference_size=4)
    reference = gj.tasks.reference.generated_reference(jax.random.PRNGKey(3), 4, cfg.barn)
    train = gj.make_train(cfg, reference=reference, vae_params=vae.init_params(cfg.vae, domains.make_codec(cfg), jax.random.PRNGKey(0)))
    keys, hparams, per_run = experiment.sweep_layout(1, 0, {"field": "curriculum.epsilon", "values": [0.0, 1.0]})
    state, metrics = jax.jit(jax.vmap(lambda k, h: train.run(train.init(k, h), 1)))(keys, hparams)
    np.testing.assert_allclose(state.curriculum.epsilon, per_run)
    np.testing.assert_allclose(metrics["grounded_share"][:, 0], per_run)  # epsilon 0: never, 1: always


# ---- results per value ------------------------------------------------------------------------------


def test_metrics_csv_and_summary_group_runs_by_value(tmp_path):
    """Two chunks of a 3-value x 2-seed sweep written as experiment.run writes them: one row per
    (step, run) with its seed and value; the summary's means and stds over each value's seeds
    at the last step match NumPy on the arrays themselves."""
    values, seeds = [0.1, 0.25, 0.5], 2
    per_run = [x for x in values for _ in range(seeds)]
    rng = np.random.default_rng(0)
    chunks = [{"a/x": rng.normal(size=(6, 3)), "b": rng.normal(size=(6, 3)), "scalar": np.float32(1.0)}
              for _ in range(2)]
    path = tmp_path / experiment.METRICS_FILE
    for i, m in enumerate(chunks):
        experiment._append_metrics(path, m, 3 * i, seeds, per_run)
    table = experiment.read_metrics(path)
    assert list(table) == ["step", "seed", "sweep_value", "a/x", "b"]
    assert len(table["step"]) == 2 * 3 * 6
    last = table["step"] == 6
    np.testing.assert_array_equal(table["seed"][last], [0, 1] * 3)
    np.testing.assert_array_equal(table["sweep_value"][last], per_run)
    summary = experiment.sweep_summary(path)
    assert list(summary) == [repr(x) for x in values]
    for i, x in enumerate(values):
        for name in ("a/x", "b"):
            final = chunks[1][name][i * seeds:(i + 1) * seeds, -1]
            assert summary[repr(x)][name]["mean"] == pytest.approx(final.mean(), rel=1e-12)
            assert summary[repr(x)][name]["std"] == pytest.approx(final.std(), rel=1e-12)
    plain = tmp_path / "plain.csv"
    experiment._append_metrics(plain, chunks[0], 0)
    assert list(experiment.read_metrics(plain))[:3] == ["step", "seed", "a/x"]
    with pytest.raises(ValueError, match="not the metrics of a sweep"):
        experiment.sweep_summary(plain)


def test_evaluation_reports_per_value():
    from gacl_jax import evaluation as ev

    run = scripts.load("run")
    per_seed = {"success": np.array([0.0, 0.5, 1.0, 1.0]), "return": np.array([1.0, 2.0, 3.0, 5.0])}
    grouped = run.per_value_reports(ev.report(per_seed, 10), {"field": "curriculum.epsilon", "values": [0.1, 0.5]})
    assert list(grouped) == ["0.1", "0.5"]
    assert grouped["0.1"]["mean"]["success"] == pytest.approx(0.25)
    assert grouped["0.5"]["mean"]["return"] == pytest.approx(4.0) and grouped["0.5"]["std"]["return"] == 1.0
    json.dumps(grouped)


@pytest.mark.slow
def test_cli_sweep_end_to_end_and_resume(tmp_path):
    """run.py --sweep trains values x seeds on nav (Base RL, tiny); the folder has the grouped
    CSV and summary, the policy checkpoint holds every run, and a stopped sweep resumes to the
    same metrics."""
    out = tmp_path / "sweep"
    argv = ["--env", "nav", "--preset", "tiny", "--method", "base", "--set", "num_outer_steps=2", "--chunk", "1",
            "--checkpoint-every", "1", "--sweep", "learning_rate=0.001,0.003", "--no-eval", "--out", str(out)]
    assert scripts.load("run").main(argv) == 0
    table = experiment.read_metrics(out / experiment.METRICS_FILE)
    np.testing.assert_array_equal(table["sweep_value"], [0.001, 0.003] * 2)
    summary = json.loads((out / experiment.SWEEP_FILE).read_text())
    assert list(summary) == ["0.001", "0.003"]
    record = experiment.load_run_config(out)
    assert record["sweep"] == {"field": "student.learning_rate", "values": [0.001, 0.003]}
    _, agents = experiment.load_agents(out)
    assert jax.tree.leaves(agents)[0].shape[0] == 2
    cfg = gj.Config.from_dict(record["config"])
    stopped = tmp_path / "stopped"
    experiment.run(cfg, stopped, chunk=1, progress=False, stop_after_chunks=1, sweep=record["sweep"])
    experiment.resume(stopped, progress=False)
    resumed = experiment.read_metrics(stopped / experiment.METRICS_FILE)
    for k, v in table.items():
        np.testing.assert_allclose(resumed[k], v, rtol=1e-5, atol=1e-7, err_msg=k)
