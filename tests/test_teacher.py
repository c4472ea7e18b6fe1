"""The teacher's MDP: history ring buffer, transition buffer, method switches, grounding, and
that a PPO teacher learns from synthetic students."""
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import gacl_jax as gj
import scripts
from gacl_jax import ConfigError
from gacl_jax.agents import ppo
from gacl_jax.agents.ppo import PPOConfig
from gacl_jax.curriculum import teacher as T
from gacl_jax.curriculum.settings import CurriculumConfig
from gacl_jax.tasks.vae import VAEConfig

L = 4  # latent size for every test here


def make_cfg(method="gacl", num_slots=8, horizon=2, history=1, **curriculum):
    teacher = PPOConfig(learning_rate=1e-3, update_epochs=10, num_minibatches=2, hidden_sizes=(32, 32))
    return gj.Config(method=method, num_envs=num_slots, vae=VAEConfig(latent_dim=L), teacher=teacher,
                     curriculum=CurriculumConfig(teacher_horizon=horizon, history=history, **curriculum))


S, H, K = 32, 4, 2  # slots, teacher horizon, history of the shared config
SHARED = make_cfg(num_slots=S, horizon=H, history=K)


def teacher_step(cfg, ts, key, best, returns, grounded):
    """propose -> regret = -||z - best||^2 -> observe (recording the bounded z) -> maybe_update."""
    k_prop, k_obs, k_upd = jax.random.split(key, 3)
    proposal = T.propose(cfg.teacher, cfg.curriculum, ts, k_prop)
    regret = -jnp.sum((proposal.z - best) ** 2, -1)
    ts = T.observe(ts, proposal, regret, proposal.z, returns, grounded, k_obs)
    ts, metrics = T.maybe_update(cfg.teacher, cfg.curriculum, ts, k_upd)
    return ts, proposal, regret, metrics


# One compiled teacher step for every test below that steps a teacher: the method and the loss
# mask live in the teacher state, so the gacl config's program serves every method (see
# test_gacl_and_clutr_differ_only_in_done_flags_teacher_input_and_epsilon).
step = jax.jit(functools.partial(teacher_step, SHARED))


def new_teacher(cfg, key, num_slots, action_dim=L):
    """T.init_teacher from a whole Config's sections (its method, latent size L unless given)."""
    return T.init_teacher(cfg.teacher, cfg.curriculum, key, num_slots, action_dim, cfg.method)


def init(method="gacl", seed=0, **curriculum):
    return new_teacher(make_cfg(method, num_slots=S, horizon=H, history=K, **curriculum), jax.random.key(seed), S)


# numpy inputs (never weakly typed), so every call of `step` hits the one compiled program
HALF = np.full(S, 0.5, np.float32)
NONE_GROUNDED = np.zeros(S, bool)
ORIGIN = np.zeros((S, L), np.float32)


# ---- config ----------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("epsilon", 1.5), ("history", 0), ("teacher_horizon", 0),
                                          ("latent_bound", -1.0), ("teacher_network", "lstm"),
                                          ("teacher_mask_grounded", 1), ("epsilon_min", 0.0),
                                          ("epsilon_max", 0.01), ("epsilon_rate", 0.0)])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"curriculum.{field}"):
        CurriculumConfig(**{field: value})


def test_adaptive_epsilon_must_start_inside_its_bounds():
    with pytest.raises(ConfigError, match="curriculum.epsilon"):
        CurriculumConfig(adaptive_epsilon=True, epsilon=0.9, epsilon_max=0.5)
    CurriculumConfig(adaptive_epsilon=False, epsilon=0.9, epsilon_max=0.5)


def test_methods_without_a_teacher_are_refused():
    with pytest.raises(ConfigError, match="method"):
        new_teacher(make_cfg("dr"), jax.random.key(0), 8)


def test_slots_must_split_into_the_teacher_minibatches():
    with pytest.raises(ConfigError, match="teacher.num_minibatches"):
        new_teacher(make_cfg(horizon=3), jax.random.key(0), 1)  # a batch of 3 * 1 into 2 minibatches


# ---- history ring buffer ---------------------------------------------------------------------

_push, _observation = jax.jit(T.push), jax.jit(T.observation)


@settings(max_examples=20, deadline=None)
@given(k=st.integers(1, 4), m=st.integers(0, 9))
def test_history_after_m_pushes_holds_the_newest_min_m_k_newest_first(k, m):
    num_slots = 3
    history = T.empty_history(num_slots, k, L)
    for i in range(m):  # push i: latent i + 1 (+ the slot's number), return (i + 1) / 10
        z = np.full((num_slots, L), i + 1.0, np.float32) + np.arange(num_slots, dtype=np.float32)[:, None]
        history = _push(history, z, np.full((num_slots,), (i + 1) / 10, np.float32))
    obs = np.asarray(_observation(history)).reshape(num_slots, k, L + 2)
    for j in range(k):
        if j < min(m, k):  # the j-th newest entry is push m - 1 - j
            np.testing.assert_allclose(obs[:, j, :L], (m - j) + np.arange(num_slots)[:, None] + np.zeros(L))
            np.testing.assert_allclose(obs[:, j, L], (m - j) / 10, rtol=1e-6)
            np.testing.assert_array_equal(obs[:, j, L + 1], 1.0)
        else:
            np.testing.assert_array_equal(obs[:, j], 0.0)
    assert int(history.index) == m % k


def test_push_rejects_wrong_shapes():
    history = T.empty_history(3, 2, L)
    with pytest.raises(AssertionError, match="push"):
        T.push(history, jnp.zeros((3, L + 1)), jnp.zeros(3))
    with pytest.raises(AssertionError, match="push"):
        T.push(history, jnp.zeros((3, L)), jnp.zeros(4))


def test_observe_rejects_wrong_shapes():
    ts = init()
    zeros = jnp.zeros(S)
    proposal = T.Proposal(obs=ts.last_obs, z_raw=ORIGIN, z=ORIGIN, log_prob=zeros, value=zeros)
    with pytest.raises(AssertionError, match="observe"):
        T.observe(ts, proposal, jnp.zeros(S + 1), ORIGIN, HALF, NONE_GROUNDED, jax.random.key(1))
    with pytest.raises(AssertionError, match="observe"):
        T.observe(ts, proposal, jnp.zeros(S), ORIGIN[:, :2], HALF, NONE_GROUNDED, jax.random.key(1))


# ---- transition buffer -----------------------------------------------------------------------


def test_buffer_insertion_index_wraps_to_the_oldest_row():
    horizon, num_slots, obs_size = 3, 2, L + 2
    buffer = T.empty_buffer(horizon, num_slots, obs_size, L)
    indices = []
    for i in range(5):
        full = jnp.full((num_slots,), i + 1.0)
        transition = ppo.Transition(obs=jnp.zeros((num_slots, obs_size)), action=jnp.zeros((num_slots, L)),
                                    log_prob=full, value=full, reward=full, terminated=0 * full, truncated=0 * full,
                                    bootstrap_value=0 * full)
        buffer = T.push_transition(buffer, transition, jnp.full(num_slots, i % 2 == 0))
        indices.append(int(buffer.index))
    assert indices == [1, 2, 3, 1, 2]
    np.testing.assert_array_equal(buffer.transitions.reward[:, 0], [4.0, 5.0, 3.0])
    np.testing.assert_array_equal(buffer.grounded[:, 0], [False, True, True])


def test_teacher_updates_every_horizon_steps_from_the_filled_buffer():
    ts = init()
    updated, indices = [], []
    for i in range(2 * H + 1):
        before = ts
        ts, proposal, regret, metrics = step(ts, jax.random.key(i), ORIGIN, HALF, NONE_GROUNDED)
        updated.append(float(metrics["updated"]))
        indices.append(int(ts.buffer.index))
        if i == 1:  # row 1 of the buffer holds this step's transition
            np.testing.assert_array_equal(ts.buffer.transitions.reward[1], regret)
            np.testing.assert_array_equal(ts.buffer.transitions.obs[1], before.last_obs)
            np.testing.assert_array_equal(ts.buffer.transitions.action[1], proposal.z_raw)
            np.testing.assert_array_equal(ts.buffer.transitions.log_prob[1], proposal.log_prob)
    assert updated == [0, 0, 0, 1, 0, 0, 0, 1, 0]
    assert indices == [1, 2, 3, 0, 1, 2, 3, 0, 1]
    assert int(ts.agent.updates) == 2
    assert float(metrics["value_loss"]) == 0.0  # a skipped update reports zeros


def test_update_under_vmap_is_each_members_own():
    """Under vmap (seeds) a batch whose buffers are full for one member and not for the other:
    each member gets exactly what maybe_update gives it alone (updated, or untouched with zero
    metrics)."""
    ts = init()
    for i in range(H - 1):
        ts, *_ = step(ts, jax.random.key(i), ORIGIN, HALF, NONE_GROUNDED)
    k_prop, k_obs = jax.random.split(jax.random.key(9))
    proposal = T.propose(SHARED.teacher, SHARED.curriculum, ts, k_prop)
    full = T.observe(ts, proposal, -jnp.sum(proposal.z ** 2, -1), proposal.z, HALF, NONE_GROUNDED, k_obs)
    assert int(full.buffer.index) == H and int(ts.buffer.index) == H - 1
    pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), full, ts)
    keys = jax.random.split(jax.random.key(10), 2)
    batched = jax.jit(jax.vmap(functools.partial(T.maybe_update, SHARED.teacher, SHARED.curriculum)))(pair, keys)
    update = jax.jit(functools.partial(T.maybe_update, SHARED.teacher, SHARED.curriculum))
    for b, member in enumerate((full, ts)):
        alone = update(member, keys[b])
        for x, y in zip(jax.tree.leaves(alone), jax.tree.leaves(jax.tree.map(lambda a: a[b], batched))):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    assert np.asarray(batched[1]["updated"]).tolist() == [1.0, 0.0]
    assert int(batched[0].agent.updates[0]) == int(full.agent.updates) + 1
    assert int(batched[0].agent.updates[1]) == int(ts.agent.updates)


def test_proposals_are_bounded_but_the_buffer_keeps_the_raw_sample():
    ts, proposal, _, _ = step(init(), jax.random.key(2), ORIGIN, HALF, NONE_GROUNDED)
    np.testing.assert_array_equal(proposal.z, np.clip(proposal.z_raw, -3.0, 3.0))
    np.testing.assert_array_equal(ts.buffer.transitions.action[0], proposal.z_raw)
    # at init the gacl state is all zeros, where the policy is N(0, exp(init_log_std)^2 I)
    # (zero biases, zero-input tanh layers) and the critic 0: log_prob is of the raw sample
    std = np.exp(SHARED.teacher.init_log_std)
    z = np.asarray(proposal.z_raw, np.float64)
    log_prob = (-0.5 * (z / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)
    np.testing.assert_allclose(proposal.log_prob, log_prob, rtol=1e-5)
    np.testing.assert_allclose(proposal.value, 0.0, atol=1e-6)
    z = 5 * np.random.default_rng(0).normal(size=(64, L)).astype(np.float32)
    np.testing.assert_array_equal(T.bound_latent(1.5, z), np.clip(z, -1.5, 1.5))
    assert np.any(np.abs(z) > 1.5)


def test_masking_grounded_slots_freezes_the_policy_not_the_critic():
    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    all_grounded = jnp.ones(S, bool)
    for mask in (True, False):
        ts = init(teacher_mask_grounded=mask)
        params = ts.agent.params["params"]
        for i in range(H):
            ts, *_ = step(ts, jax.random.key(i), ORIGIN + 1.0, HALF, all_grounded)
        new = ts.agent.params["params"]
        assert int(ts.agent.updates) == 1
        assert same(params["actor_mean"], new["actor_mean"]) == mask
        assert same(params["log_std"], new["log_std"]) == mask
        assert not same(params["critic_value"], new["critic_value"])


# ---- methods as data -------------------------------------------------------------------------


def test_ablations_change_exactly_the_state_they_name():
    # one observed step with history 2: one valid entry, one empty; the same keys for every
    # method, so gacl and its ablations propose (and record) the same latents
    obs = {}
    for method in ("gacl", "gacl_no_task", "gacl_no_performance", "clutr"):
        ts, proposal, _, _ = step(init(method), jax.random.key(1), ORIGIN, HALF, NONE_GROUNDED)
        obs[method] = np.asarray(ts.last_obs).reshape(S, K, L + 2)
        if method == "gacl":
            z = np.asarray(proposal.z)
    gacl = obs["gacl"]
    np.testing.assert_array_equal(gacl[:, 0, :L], z)
    np.testing.assert_array_equal(gacl[:, 0, L:], [[0.5, 1.0]] * S)
    np.testing.assert_array_equal(gacl[:, 1], 0.0)
    latent_cols = np.zeros(gacl.shape, bool)
    latent_cols[:, 0, :L] = True  # the valid entry's latent
    return_cols = np.zeros(gacl.shape, bool)
    return_cols[:, 0, L] = True  # the valid entry's return
    np.testing.assert_array_equal(obs["gacl_no_task"] != gacl, latent_cols)
    np.testing.assert_array_equal(obs["gacl_no_performance"] != gacl, return_cols)
    returns = obs["gacl_no_performance"][:, 0, L]
    assert np.all((returns >= 0) & (returns < 1))
    assert np.all(obs["clutr"] != gacl)  # noise only: nothing of the history shows


def test_task_noise_is_fresh_each_step():
    ts, seen = init("gacl_no_task"), []
    for i in range(2):
        ts, *_ = step(ts, jax.random.key(i), ORIGIN, HALF, NONE_GROUNDED)
        seen.append(np.asarray(ts.last_obs).reshape(S, K, L + 2)[:, 0, :L])
    assert np.all(seen[0] != seen[1])


def test_clutr_input_looks_like_standard_normal_noise():
    obs = np.asarray(step(init("clutr"), jax.random.key(3), ORIGIN, HALF, NONE_GROUNDED)[0].last_obs)
    assert abs(obs.mean()) < 4 / np.sqrt(obs.size) and abs(obs.std() - 1) < 0.15  # 384 draws


def differing_leaves(a, b):
    paths_a, _ = jax.tree_util.tree_flatten_with_path(a)
    return {jax.tree_util.keystr(p) for (p, x), y in zip(paths_a, jax.tree.leaves(b)) if not np.array_equal(x, y)}


def test_gacl_and_clutr_differ_only_in_done_flags_teacher_input_and_epsilon():
    cfg_c = make_cfg("clutr", num_slots=S, horizon=H, history=K)
    ts_g, ts_c = init("gacl"), new_teacher(cfg_c, jax.random.key(0), S)
    assert differing_leaves(ts_g, ts_c) == {".last_obs", ".epsilon", ".switches.noise_input", ".switches.episodic"}
    assert float(ts_g.epsilon) == SHARED.curriculum.epsilon and float(ts_c.epsilon) == 0.0
    # one program: cfg.method is never read while stepping, the method is in the state
    args = (jax.random.key(1), ORIGIN, HALF, NONE_GROUNDED)
    jaxpr_g = jax.make_jaxpr(functools.partial(teacher_step, SHARED))(ts_g, *args)
    jaxpr_c = jax.make_jaxpr(functools.partial(teacher_step, cfg_c))(ts_c, *args)
    assert str(jaxpr_g) == str(jaxpr_c)
    new_g, new_c = step(ts_g, *args)[0], step(ts_c, *args)[0]
    np.testing.assert_array_equal(new_g.buffer.transitions.terminated[0], 0.0)
    np.testing.assert_array_equal(new_c.buffer.transitions.terminated[0], 1.0)
    np.testing.assert_array_equal(new_g.buffer.transitions.truncated, 0.0)
    np.testing.assert_array_equal(new_c.buffer.transitions.truncated, 0.0)


@pytest.mark.parametrize("method, grounds", [("gacl", True), ("gacl_no_task", True), ("gacl_no_performance", True),
                                             ("gacl_no_grounding", False), ("clutr", False), ("paired", False)])
def test_epsilon_per_method(method, grounds):
    assert float(init(method, epsilon=0.5).epsilon) == (0.5 if grounds else 0.0)


# ---- grounding -------------------------------------------------------------------------------

_ground = jax.jit(lambda key, eps: T.ground(key, eps, 20_000))


@pytest.mark.parametrize("epsilon", [0.0, 0.1, 0.25, 0.5, 1.0])
def test_grounded_share_matches_epsilon(epsilon):
    grounded = np.asarray(_ground(jax.random.key(7), jnp.float32(epsilon)))
    assert grounded.shape == (20_000,) and grounded.dtype == bool
    bound = 5 * np.sqrt(epsilon * (1 - epsilon) / grounded.size)  # 5 binomial standard deviations
    assert abs(grounded.mean() - epsilon) <= bound


def test_reference_indices_and_where_grounded():
    idx = np.asarray(T.reference_indices(jax.random.key(0), 4000, 7))
    assert idx.min() == 0 and idx.max() == 6 and np.all(np.bincount(idx) > 450)
    grounded = jnp.array([True, False, True])
    reference = {"grid": jnp.ones((3, 2, 2)), "z": jnp.ones((3, L))}
    generated = {"grid": jnp.zeros((3, 2, 2)), "z": jnp.zeros((3, L))}
    picked = T.where_grounded(grounded, reference, generated)
    np.testing.assert_array_equal(picked["grid"], np.array([1, 0, 1])[:, None, None] + np.zeros((3, 2, 2)))
    np.testing.assert_array_equal(picked["z"], np.array([1, 0, 1])[:, None] + np.zeros((3, L)))


ADAPTIVE = make_cfg(adaptive_epsilon=True, epsilon=0.25)
_adapt = jax.jit(functools.partial(T.adapt_epsilon, ADAPTIVE.curriculum))


@settings(max_examples=20, deadline=None)
@given(eps=st.floats(0.05, 0.75), ref=st.floats(0, 1), teach=st.floats(0, 1))
def test_adapt_epsilon_rule(eps, ref, teach):
    c = ADAPTIVE.curriculum
    eps32, ref32, teach32 = np.float32(eps), np.float32(ref), np.float32(teach)
    new = float(_adapt(eps32, ref32, teach32))
    expected = np.clip(eps32 + c.epsilon_rate * (teach32 - ref32), c.epsilon_min, c.epsilon_max)
    np.testing.assert_allclose(new, expected, rtol=1e-5, atol=1e-7)
    assert c.epsilon_min <= new <= c.epsilon_max
    if teach32 > ref32:  # the student lags on the reference tasks: ground more (or stay at the top)
        assert new >= eps32 or new == np.float32(c.epsilon_max)
    # no reference episode this step, a method that never grounds, the rule switched off
    assert float(_adapt(eps32, np.float32(np.nan), teach32)) == eps32
    assert float(_adapt(np.float32(0.0), ref32, teach32)) == 0.0
    assert float(T.adapt_epsilon(SHARED.curriculum, eps32, ref32, teach32)) == eps32


def test_gru_teacher_reads_every_history_entry():
    cfg = make_cfg(num_slots=S, horizon=H, history=3, teacher_network="gru")
    network = T.teacher_network(cfg.teacher, cfg.curriculum, L)
    obs_size = T.observation_size(cfg.curriculum, L)

    @jax.jit
    def run(key):
        params = network.init(key, jnp.zeros(obs_size))
        dist, value = network.apply(params, jnp.zeros((S, obs_size)))
        grad = jax.grad(lambda o: network.apply(params, o)[0].mean().sum())(jax.random.normal(key, (obs_size,)))
        return params, dist.mean(), value, grad.reshape(3, L + 2)

    params, mean, value, grad = run(jax.random.key(0))
    assert mean.shape == (S, L) and value.shape == (S,) and "gru" in params["params"]
    assert np.all(np.abs(grad).sum(-1) > 0)  # the policy mean depends on every entry


def test_teacher_can_act_in_another_space_than_the_vae_latent():
    # PAIRED's teacher writes tasks directly: its action size is the task writer's, not L
    def run(key):
        ts = new_teacher(SHARED, key, S, action_dim=6)
        ts, proposal, _, metrics = teacher_step(SHARED, ts, key, jnp.zeros((S, 6)), HALF, NONE_GROUNDED)
        return ts, proposal, metrics

    ts, proposal, metrics = jax.eval_shape(run, jax.random.key(0))  # shapes only, nothing compiled
    assert proposal.z.shape == (S, 6) and ts.last_obs.shape == (S, K * (6 + 2))
    assert ts.buffer.transitions.action.shape == (H, S, 6) and metrics["updated"].shape == ()


# ---- the teacher learns ----------------------------------------------------------------------
# Synthetic students, one per slot, stand in for the student/antagonist rollouts:
#   regret(z) = -|| z - z*(r_prev) ||^2,  z*(r) = target + slope * (2 r - 1) * ones(L),
# where r_prev is the student's normalised return on its previous task (0 before the first).
# Each task's return r ~ U(0, 1) is drawn fresh: the student's performance fluctuates from task
# to task. slope = 0 is a stationary student (best task z* = target, learnable by any teacher);
# slope > 0 is a non-stationary one whose best next task depends on how it just did, which only
# a teacher that observes the student's returns (gacl) can follow; a teacher fed noise (clutr)
# can do no better than the average best task, which loses slope^2 * L / 3 per step.

LEARN_STEPS = 300


def synthetic_run(ts, seed, target, slope):
    """Teach LEARN_STEPS steps. Returns (mean regret per step [LEARN_STEPS], the mean bounded
    latent proposed over the last 50 steps [L])."""
    returns = np.random.default_rng(seed).random((LEARN_STEPS, S), dtype=np.float32)
    last_return = np.zeros(S, np.float32)
    regrets, latents = [], []
    for t in range(LEARN_STEPS):
        best = target + slope * (2 * last_return[:, None] - 1)
        ts, proposal, regret, _ = step(ts, jax.random.key(1000 * seed + t), best.astype(np.float32), returns[t],
                                       NONE_GROUNDED)
        regrets.append(np.asarray(regret))
        latents.append(np.asarray(proposal.z))
        last_return = returns[t]
    return np.stack(regrets).mean(1), np.stack(latents[-50:]).mean((0, 1))


def test_teacher_mean_latent_moves_to_the_best_task():
    target = np.array([1.0, -1.0, 0.5, -0.5], np.float32)
    regrets, mean_z = synthetic_run(init(), 0, target, 0.0)
    distance = np.linalg.norm(mean_z - target)
    assert distance < 0.2 * np.linalg.norm(target), (distance, mean_z)
    assert regrets[-50:].mean() > 0.3 * regrets[:10].mean()  # regret is negative: it rose


def test_gacl_teacher_follows_a_non_stationary_student_better_than_clutr():
    slope, target, seeds = 1.0, np.zeros(L, np.float32), (1, 2, 3)
    late = {method: [synthetic_run(init(method, seed), seed, target, slope)[0][-LEARN_STEPS // 4:].mean()
                     for seed in seeds] for method in ("gacl", "clutr")}
    clutr_best = -slope ** 2 * L / 3
    assert all(g > c for g, c in zip(late["gacl"], late["clutr"])), late
    assert all(c < clutr_best + 0.1 for c in late["clutr"]), late  # noise-fed: no better than a fixed task
    assert np.mean(late["gacl"]) > 0.5 * clutr_best, (late, clutr_best)


# ---- the teacher learns at the paper's settings (experiments/teacher_check.py) ---------------
# Synthetic students of hidden competence per slot, whose best task (and best achievable regret)
# depends on the student: the paper's teacher (lr 1e-4, 10 epochs, gamma 0.99, (256, 256) MLP),
# the library's H_T, 128 slots, grounding with epsilon 0.25.


@pytest.mark.slow  # about 2 minutes on two cores
def test_paper_teacher_critic_fits_and_policy_finds_the_high_regret_zone():
    check = scripts.load("teacher_check")
    cfg = check.teacher_config(gj.Config().curriculum.teacher_horizon)
    assert (cfg.teacher.learning_rate, cfg.teacher.update_epochs, cfg.teacher.gamma) == (1e-4, 10, 0.99)
    s = check.summarise(jax.jit(check.make_run(cfg, 3000))(jax.random.key(0)))
    assert s["explained_variance_last"] >= 0.5, s
    assert s["in_zone_last"] >= s["in_zone_first"] + 0.25, s  # the policy moved to each student's zone
    assert s["efficiency_last"] >= s["efficiency_first"] + 0.15, s
    assert s["entropy_last"] < s["entropy_first"] - 1.0, s


def test_teacher_check_script_writes_its_table_and_figure(tmp_path, capsys):
    check = scripts.load("teacher_check")
    check.main(["--horizons", "2", "--steps", "8", "--slots", "8", "--set", "teacher.num_minibatches=2",
                "--out", str(tmp_path)])
    written = json.loads((tmp_path / "teacher_check.json").read_text())
    results = written["results"]
    assert set(results) == {"H_T=2"} and results["H_T=2"]["updates"] == 4
    assert written["args"]["set"] == ["teacher.num_minibatches=2"]
    assert (tmp_path / "teacher_check.png").stat().st_size > 0 and "H_T=2" in capsys.readouterr().out
    assert check.teacher_config(2, num_slots=8, overrides={"teacher.num_minibatches": "2"}).teacher.num_minibatches == 2
    with pytest.raises(SystemExit, match="teacher_check.py: ConfigError: .*teacher.no_such_field"):
        check.main(["--steps", "2", "--slots", "8", "--set", "teacher.no_such_field=1"])


def test_teacher_check_regret_noise_reaches_the_teacher_not_the_metrics():
    check = scripts.load("teacher_check")
    cfg = check.teacher_config(2, num_slots=8)
    clean, noisy = (jax.device_get(jax.jit(check.make_run(cfg, 2, "shared", noise))(jax.random.key(3)))
                    for noise in (0.0, 5.0))
    np.testing.assert_array_equal(clean["regret"], noisy["regret"])  # the same tasks, scored without noise
    assert clean["updated"][1] == 1 and clean["value_loss"][1] != noisy["value_loss"][1]  # the critic saw it
    with pytest.raises(ValueError, match="students"):
        check.make_run(cfg, 2, "mixed")
    with pytest.raises(ValueError, match="regret_noise"):
        check.make_run(cfg, 2, "shared", -1.0)
