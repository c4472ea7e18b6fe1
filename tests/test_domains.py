"""The domain registry: a domain registered from outside the package (tests/toy_domain.py)
trains with every kind of curriculum and is evaluated by experiments/evaluate.py; registration
errors; the VAE's compiled programs do not depend on the rest of the config."""
import json

import jax
import numpy as np
import pytest
import scripts
import toy_domain
from toy_env import PointTask

import gacl_jax as gj
from gacl_jax import domains, evaluation, experiment
from gacl_jax.tasks import vae


def toy_config(method, **overrides):
    return gj.Config.preset("toy", "tiny", method=method, num_outer_steps=2, reference_size=16, **overrides)


@pytest.fixture(autouse=True)
def vae_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GACL_JAX_VAE_CACHE", str(tmp_path / "vae"))


@pytest.mark.parametrize("method", ["gacl", "clutr", "plr", "base", "manual"])
def test_a_registered_domain_trains_with_every_kind_of_curriculum(method):
    """Teacher in the VAE's latent space (gacl, clutr: the VAE trained on the codec's random
    images), a level buffer (plr), reference tasks (base, manual): all through the codec."""
    cfg = toy_config(method)
    train = gj.make_train(cfg)
    out = jax.jit(train)(jax.random.key(0))
    assert isinstance(out.state.snapshot, PointTask) and out.state.snapshot.goal.shape == (4, 2)
    assert int(out.state.step) == 2
    for name in ("difficulty", "student/return", "env_steps_student"):
        assert np.isfinite(np.asarray(out.metrics[name])).all(), name
    goals = np.asarray(out.state.snapshot.goal)
    assert (np.abs(goals) <= toy_domain.ENV.goal_range + 1e-6).all()  # decoded goals repaired into range
    if method in ("base", "manual"):  # reference goals only, within half the range
        assert (np.abs(goals) <= toy_domain.ENV.goal_range / 2).all()
        assert np.asarray(out.metrics["grounded_share"]).min() == 1.0
    if method in ("gacl", "clutr"):
        assert np.isfinite(np.asarray(out.metrics["regret"])).all()


def test_a_registered_domain_is_evaluated_by_the_evaluate_script(tmp_path, capsys):
    cfg = toy_config("base")
    run = tmp_path / "toy-base"
    experiment.run(cfg, run, chunk=2, progress=False, tensorboard=False)
    report = tmp_path / "eval.json"
    assert scripts.load("evaluate").main([str(run), "--tasks", "6", "--sampled", "--json", str(report)]) == 0
    record = json.loads(report.read_text())
    assert record["env"] == "toy" and record["num_tasks"] == [6]
    assert set(record["results"]) == {str(run), f"{run} (sampled)"}  # --sampled: a row of its own
    for row in record["results"].values():
        assert set(toy_domain.SPEC.metrics) <= set(row["mean"]) and 0.0 <= row["mean"]["success"] <= 1.0
    table = capsys.readouterr().out
    assert "| policy | seeds | success | return |" in table  # the domain's metrics are the columns


def test_sampled_evaluation_is_reproducible_and_tends_to_the_mean_as_the_noise_vanishes():
    """evaluate_student(deterministic=False) samples the student's Gaussian with each step's key:
    the same key gives the same episodes, another key other ones, and a policy whose std is ~0
    acts as with its mean (the deterministic default)."""
    cfg = toy_config("base")
    student = jax.jit(gj.make_train(cfg))(jax.random.key(0)).state.student
    tasks = evaluation.held_out_tasks(cfg, 8)

    def returns(agent_state, key, deterministic):
        report = evaluation.evaluate_student(cfg, agent_state, key, seed_axis=False, tasks=tasks, per_task=True,
                                             deterministic=deterministic)
        return np.asarray(report["per_task"]["return"])

    key, other = jax.random.PRNGKey(0), jax.random.PRNGKey(1)
    sampled = returns(student, key, False)
    np.testing.assert_array_equal(sampled, returns(student, key, False))
    assert not np.allclose(sampled, returns(student, other, False))
    assert not np.allclose(sampled, returns(student, key, True))
    params = student.params
    still = student.replace(params={**params, "params": {**params["params"],
                                                          "log_std": params["params"]["log_std"] - 30.0}})
    np.testing.assert_allclose(returns(still, key, False), returns(student, key, True), rtol=1e-6)


def test_registration_errors_name_the_problem():
    with pytest.raises(gj.ConfigError, match="'nav' is a built-in domain"):
        domains.register("nav", toy_domain.SPEC)
    with pytest.raises(gj.ConfigError, match="spec: must be a domains.DomainSpec"):
        domains.register("other", object())
    with pytest.raises(gj.ConfigError, match="metrics: must be a non-empty tuple"):
        domains.DomainSpec(**{**vars(toy_domain.SPEC), "metrics": ()})
    with pytest.raises(gj.ConfigError, match=r"env: unknown domain 'unknown'; expected one of \('nav', 'quadruped', 'toy'.*domains.register"):
        gj.Config(env="unknown")
    assert domains.get("toy") is toy_domain.SPEC and "toy" in domains.names()


def test_the_vae_compiles_once_whatever_the_other_sections_say():
    """The VAE's jitted functions are keyed on its own section and the codec: a run that
    changes the student's learning rate (or the method, where the data stays the same) reuses
    every program; a change of vae.* compiles anew."""
    cfg = toy_config("gacl").override({"vae.steps": 2, "vae.log_every": 2, "vae.kl_warmup_steps": 1})
    reference = domains.make(cfg).reference
    jitted = (vae.init_params, vae._jit_step, vae._encode, vae._decode)

    def use(cfg):
        vc, codec = vae.training_config(cfg), domains.make_codec(cfg)
        params = vae.train_vae(vc, codec, reference, jax.random.key(0))
        z, _ = vae.encode(vc, codec, params, reference)
        vae.decode(vc, codec, params, z, reference, jax.random.key(1))
        return [f._cache_size() for f in jitted]

    first = use(cfg)
    assert use(cfg.override({"student.learning_rate": 1e-2})) == first
    assert use(cfg.replace(method="gacl_no_task")) == first
    assert all(b > a for a, b in zip(first, use(cfg.override({"vae.hidden": 24}))))
