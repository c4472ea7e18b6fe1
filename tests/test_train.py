"""make_train: one jitted scan, vmap over seeds, chunks equal the whole, every method runs.

Compile cost rules this file: the gacl family and clutr share one compiled program (their
differences are traced values in the state), so after the first they hit the persistent
compilation cache; base is a program of its own; manual, dr, paired and the quadruped runs are
marked slow.
"""
import jax
import numpy as np
import pytest

import gacl_jax as gj
from gacl_jax.agents import ppo
from gacl_jax.config import METHODS

# Metrics that are NaN by design when a step has no slot of that kind (e.g. no grounded slot).
# (decode shares: when every slot replays a PLR buffer level, nothing was decoded.)
MAY_BE_NAN = ("student_return_norm_teacher", "student_return_norm_grounded", "difficulty_teacher", "difficulty_grounded",
              "decode_repaired", "decode_replaced")
SEEDS = 2


def _tiny(env="nav", **overrides):
    return gj.Config.preset(env, "tiny", reference_size=16, **overrides)


@pytest.fixture(scope="module")
def nav_reference():
    return gj.tasks.reference.generated_reference(jax.random.PRNGKey(3), 16, _tiny().barn)


def _keys(seed):
    return jax.random.split(jax.random.PRNGKey(seed), SEEDS)


@pytest.fixture(scope="module")
def gacl_run(nav_reference):
    cfg = _tiny(method="gacl")
    train = gj.make_train(cfg, reference=nav_reference)
    jitted = jax.jit(train)
    return cfg, train, jitted, jax.block_until_ready(jitted(jax.random.PRNGKey(0)))


def _finite(metrics):
    for k, v in metrics.items():
        if k in MAY_BE_NAN:
            continue
        assert np.all(np.isfinite(np.asarray(v))), f"metric {k} not finite: {v}"


def test_one_seed_runs_and_counts_steps(gacl_run):
    cfg, _, jitted, out = gacl_run
    out2 = jax.block_until_ready(jitted(jax.random.PRNGKey(1)))
    assert jitted._cache_size() == 1, "a second key must not recompile"
    for k, v in out.metrics.items():
        assert v.shape == (cfg.num_outer_steps,), k
    _finite(out.metrics)
    p = jax.tree.leaves(out.state.student.params)[0]
    assert not np.allclose(p, jax.tree.leaves(out2.state.student.params)[0]), "two keys trained the same student"
    steps = np.asarray(out.metrics["env_steps_student"])
    np.testing.assert_allclose(steps, cfg.num_envs * cfg.rollout_steps * np.arange(1, cfg.num_outer_steps + 1))
    np.testing.assert_allclose(out.metrics["env_steps_total"], 2 * out.metrics["env_steps_student"])
    assert int(out.state.step) == cfg.num_outer_steps


@pytest.mark.slow
def test_vmap_over_seeds_equals_seeds_one_by_one(gacl_run):
    """jit(vmap(train)) over SEEDS keys runs (it used to hang on the CPU: see test_vmap_init.py)
    and gives per seed the metrics and final state of jit(train) on that key alone, to float
    tolerance (batching reorders reductions)."""
    cfg, train, one_seed, _ = gacl_run
    keys = _keys(0)
    out = jax.block_until_ready(jax.jit(jax.vmap(train))(keys))
    for k, v in out.metrics.items():
        assert v.shape == (SEEDS, cfg.num_outer_steps), k
    for s in range(SEEDS):
        alone = jax.block_until_ready(one_seed(keys[s]))
        assert alone.metrics.keys() == out.metrics.keys()
        for k, v in alone.metrics.items():
            np.testing.assert_allclose(out.metrics[k][s], v, rtol=1e-4, atol=1e-6, err_msg=f"seed {s}: {k}")
        for a, b in zip(jax.tree.leaves(out.state), jax.tree.leaves(alone.state)):
            np.testing.assert_allclose(np.asarray(a)[s], b, rtol=1e-4, atol=1e-6, err_msg=f"seed {s}: state")


def _assert_same_run(a, b):
    """Integer, boolean and key leaves equal; float leaves to float32 rounding (rtol 1e-5, atol
    1e-7): two compiled programs need not associate their float reductions alike."""
    a, b = np.asarray(a), np.asarray(b)
    if np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    else:
        np.testing.assert_array_equal(a, b)


def test_chunks_equal_one_scan(gacl_run):
    """train.run in chunks of one outer step gives the state and metrics of one scan over all:
    the same keys, counters, buffers and tasks, and floats equal to float32 rounding. Bit
    identity is not asked for: the chunked program is another XLA program than the whole one,
    free to fuse and associate its float reductions otherwise (with mujoco-mjx 4.2.0 on the
    CPU the weights differ by up to 3e-8, a relative 3e-7). A resume at the same chunk size is
    bit for bit (test_faults)."""
    cfg, train, _, whole = gacl_run
    state = jax.jit(train.init)(jax.random.PRNGKey(0))
    run = jax.jit(lambda s: train.run(s, 1))
    chunks = []
    for _ in range(cfg.num_outer_steps):
        state, m = jax.block_until_ready(run(state))
        chunks.append(m)
    for a, b in zip(jax.tree.leaves(whole.state), jax.tree.leaves(state)):
        _assert_same_run(a, b)
    for k in ("regret", "student/value_loss", "difficulty"):
        _assert_same_run(np.concatenate([np.asarray(c[k]) for c in chunks]), whole.metrics[k])


def test_student_and_antagonist_learn_as_each_would_alone(gacl_run):
    """The two agents' rollouts and updates run side by side through one vmap; each must end
    where ppo.rollout and ppo.update on that agent alone take it, from the outer step's own
    tasks, first states and keys (to float tolerance: batching reorders reductions)."""
    cfg, train, _, _ = gacl_run
    state = jax.jit(train.init)(jax.random.PRNGKey(4))
    after, _ = jax.jit(lambda s: train.run(s, 1))(state)

    @jax.jit
    def alone(state):
        _, k_prop, k_reset, k_roll_s, k_roll_a, k_upd_s, k_upd_a, _ = jax.random.split(state.key, 8)
        tasks, _ = train.curriculum.propose(state.curriculum, k_prop)
        first = jax.vmap(train.env.reset)(jax.random.split(k_reset, cfg.num_envs), tasks)
        out = []
        for agent, k_roll, k_upd in ((state.student, k_roll_s, k_upd_s), (state.antagonist, k_roll_a, k_upd_a)):
            _, tr, last = ppo.rollout(cfg.student, train.network, agent, train.env, first, k_roll, cfg.rollout_steps)
            out.append(ppo.update(cfg.student, train.network, agent, tr, last, k_upd)[0])
        return out

    student, antagonist = alone(state)
    assert not np.allclose(jax.tree.leaves(student.params)[0], jax.tree.leaves(antagonist.params)[0])
    for name, want, got in (("student", student, after.student), ("antagonist", antagonist, after.antagonist)):
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6, err_msg=name)


def test_typed_and_raw_keys_agree(gacl_run):
    _, train, _, _ = gacl_run
    a = jax.jit(train.init)(jax.random.key(9))
    b = jax.jit(train.init)(jax.random.PRNGKey(9))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# The ablations differ from gacl (which the tests above run on nav) only in traced teacher
# switches and epsilon (tested in test_teacher.py), so they run with -m slow, as the other
# methods do, to keep the default suite short; clutr (its own VAE data, noise input, episodic
# teacher) and base run here.
FAST_METHODS = ("clutr", "base")


@pytest.mark.parametrize("method", [m if m in FAST_METHODS else pytest.param(m, marks=pytest.mark.slow)
                                    for m in METHODS if m != "gacl"])
def test_every_method_runs_on_nav(method, nav_reference):
    cfg = _tiny(method=method)
    out = jax.block_until_ready(jax.jit(gj.make_train(cfg, reference=nav_reference))(jax.random.PRNGKey(0)))
    _finite(out.metrics)
    grounded = np.asarray(out.metrics["grounded_share"])
    if method in ("base", "manual"):
        assert np.all(grounded == 1.0)
    if method in ("dr", "clutr", "paired", "gacl_no_grounding"):
        assert np.all(grounded == 0.0)
    has_antagonist = method not in ("base", "manual", "dr", "plr", "accel")
    assert ("antagonist/value_loss" in out.metrics) == has_antagonist
    if method not in ("plr", "accel"):  # PLR scores its levels with the student's regret estimate
        assert ("regret" in out.metrics) == has_antagonist


def test_fewer_envs_and_reference_tasks_than_the_snapshot_keeps(nav_reference):
    """With 2 envs and a reference set of 3 tasks (the snapshot keeps 4 of each outer step's
    tasks), the state's snapshot holds the 2 tasks of the last outer step from the start."""
    cfg = _tiny(method="base", num_envs=2)
    reference = jax.tree.map(lambda x: x[:3], nav_reference)
    train = gj.make_train(cfg, reference=reference)
    first = jax.jit(train.init)(jax.random.PRNGKey(0))
    last, metrics = jax.jit(train.run, static_argnums=1)(first, 2)
    assert first.snapshot.grid.shape == last.snapshot.grid.shape == (2, 30, 30)
    _finite(metrics)
    # base draws reference tasks: every snapshot task is one of the three
    matches = np.asarray(last.snapshot.grid)[:, None] == np.asarray(reference.grid)[None]
    assert np.all(np.any(np.all(matches, axis=(2, 3)), axis=1))


@pytest.mark.slow
@pytest.mark.parametrize("method", METHODS)
def test_every_method_runs_on_quadruped(method):
    cfg = _tiny("quadruped", method=method)
    out = jax.jit(gj.make_train(cfg))(jax.random.PRNGKey(0))
    _finite(out.metrics)
