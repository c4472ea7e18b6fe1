"""PPO: GAE and losses against NumPy references, running statistics, rollout auto-reset, and
learning on the toy point-mass env (tests/toy_env.py)."""
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gacl_jax import ConfigError
from gacl_jax.agents import ppo
from gacl_jax.agents.networks import ActorCritic, make_network
from toy_env import PointMassEnv, PointTask, reset_batch

# ---- config ---------------------------------------------------------------------------------


@pytest.mark.parametrize("field,bad", [
    ("learning_rate", 0.0), ("learning_rate", math.nan), ("update_epochs", 0), ("update_epochs", 2.0),
    ("num_minibatches", 0), ("gamma", 1.5), ("gae_lambda", -0.1), ("clip_eps", 0.0), ("vf_coef", -1.0),
    ("ent_coef", -0.01), ("max_grad_norm", 0.0), ("clip_value", 1), ("normalize_obs", "yes"),
    ("hidden_sizes", (64, 0)), ("hidden_sizes", [64]), ("activation", "gelu"), ("init_log_std", math.inf),
    ("anneal_updates", -1), ("obs_clip", 0.0),
])
def test_config_rejects_bad_values(field, bad):
    with pytest.raises(ConfigError, match=f"^{field}:"):
        ppo.PPOConfig(**{field: bad})


def test_anneal_needs_a_horizon():
    with pytest.raises(ConfigError, match="^anneal_updates:"):
        ppo.PPOConfig(anneal_lr=True)


def test_check_batch_names_the_field():
    cfg = ppo.PPOConfig(num_minibatches=3)
    ppo.check_batch(cfg, 6, 4, "student")
    with pytest.raises(ConfigError, match=r"^teacher\.num_minibatches: .*4 \* 4 = 16"):
        ppo.check_batch(cfg, 4, 4, "teacher")


def test_annealed_learning_rate_reaches_zero():
    """anneal_updates=2 calls of 1 epoch x 2 minibatches: the 5th optimiser step no longer moves."""
    cfg = ppo.PPOConfig(anneal_lr=True, anneal_updates=2, update_epochs=1, num_minibatches=2, max_grad_norm=1e6)
    tx = ppo.make_optimizer(cfg)
    params = {"w": jnp.ones(3)}

    @jax.jit
    def step_sizes(opt_state):
        def step(opt_state, _):
            updates, opt_state = tx.update({"w": jnp.ones(3)}, opt_state, params)
            return opt_state, jnp.abs(updates["w"]).max()
        return jax.lax.scan(step, opt_state, None, length=5)[1]

    steps = [float(x) for x in step_sizes(tx.init(params))]
    assert steps[0] == pytest.approx(cfg.learning_rate, rel=1e-3)  # Adam's first step is lr * sign(g)
    assert steps[0] > steps[1] > steps[2] > steps[3] > 0.0 and steps[4] == 0.0


# ---- GAE ------------------------------------------------------------------------------------


def gae_reference(rewards, values, terminated, truncated, bootstrap, last_value, gamma, lam):
    """Plain float64 loop over time and envs."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            if terminated[t, b]:
                next_value = 0.0
            elif truncated[t, b]:
                next_value = bootstrap[t, b]
            else:
                next_value = values[t + 1, b] if t + 1 < T else last_value[b]
            done = terminated[t, b] or truncated[t, b]
            delta = rewards[t, b] + gamma * next_value - values[t, b]
            running = delta + gamma * lam * (0.0 if done else running)
            adv[t, b] = running
    return adv, adv + values


_gae_jit = jax.jit(ppo.gae)
_loss_jit = jax.jit(ppo.ppo_loss, static_argnums=(0, 1))


@settings(max_examples=25, deadline=None)
@given(shape=st.sampled_from([(1, 2), (6, 3)]), seed=st.integers(0, 2**31 - 1),
       p_done=st.sampled_from([0.0, 0.3, 0.7]), last_done=st.sampled_from(["none", "terminated", "truncated"]),
       gamma=st.floats(0.0, 1.0), lam=st.floats(0.0, 1.0))
def test_gae_matches_numpy_loop(shape, seed, p_done, last_done, gamma, lam):
    rng = np.random.default_rng(seed)
    rewards, values, bootstrap = (rng.normal(size=shape).astype(np.float32) for _ in range(3))
    last_value = rng.normal(size=shape[1:]).astype(np.float32)
    done = rng.random(shape) < p_done
    truncated = done & (rng.random(shape) < 0.5)
    terminated = done & ~truncated
    if last_done != "none":
        (terminated if last_done == "terminated" else truncated)[-1] = True
        (truncated if last_done == "terminated" else terminated)[-1] = False
    adv, ret = _gae_jit(rewards, values, terminated.astype(np.float32), truncated.astype(np.float32), bootstrap,
                        last_value, gamma, lam)
    ref_adv, ref_ret = gae_reference(rewards, values, terminated, truncated, bootstrap, last_value, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-4, atol=1e-4)


def test_gae_rejects_mismatched_shapes():
    x = jnp.zeros((4, 2))
    with pytest.raises(AssertionError, match="last_value must be"):
        ppo.gae(x, x, x, x, x, jnp.zeros(3), 0.99, 0.95)


# ---- running observation statistics ---------------------------------------------------------

_update_stats_jit = jax.jit(ppo.update_stats)


@settings(max_examples=20, deadline=None)
@given(sizes=st.lists(st.sampled_from([1, 3, 8]), min_size=1, max_size=5), seed=st.integers(0, 2**31 - 1),
       loc=st.floats(-10.0, 10.0), scale=st.floats(0.01, 5.0))
def test_running_stats_equal_numpy_over_concatenation(sizes, seed, loc, scale):
    rng = np.random.default_rng(seed)
    chunks = [(loc + scale * rng.normal(size=(n, 3))).astype(np.float32) for n in sizes]
    stats = ppo.init_stats(3)
    for chunk in chunks:
        stats = _update_stats_jit(stats, chunk)
    data = np.concatenate(chunks).astype(np.float64)
    assert float(stats.count) == len(data)
    np.testing.assert_allclose(stats.mean, data.mean(0), rtol=1e-5, atol=1e-5 * scale)
    np.testing.assert_allclose(stats.var, data.var(0), rtol=1e-3, atol=1e-5 * scale**2)


# ---- the clipped loss -----------------------------------------------------------------------

LOSS_CFG = dict(clip_eps=0.2, vf_coef=0.5, ent_coef=0.01, hidden_sizes=(), normalize_obs=False)


def loss_case(seed=0, n=8, obs_dim=3, act_dim=2):
    """A linear actor-critic (hidden_sizes=()) with random parameters and a batch whose ratios
    and value changes straddle the clip range, plus its float64 NumPy forward pass."""
    net = ActorCritic(action_dim=act_dim, hidden_sizes=())
    rng = np.random.default_rng(seed)
    params = {"params": {
        "actor_mean": {"kernel": rng.normal(size=(obs_dim, act_dim)), "bias": rng.normal(size=act_dim)},
        "log_std": rng.normal(size=act_dim) * 0.3,
        "critic_value": {"kernel": rng.normal(size=(obs_dim, 1)), "bias": rng.normal(size=1)}}}
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    p = jax.tree.map(lambda x: np.asarray(x, np.float64), params["params"])
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    action = rng.normal(size=(n, act_dim)).astype(np.float32)
    mean = obs @ p["actor_mean"]["kernel"] + p["actor_mean"]["bias"]
    log_std = p["log_std"]
    new_log_prob = np.sum(-0.5 * ((action - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    new_value = (obs @ p["critic_value"]["kernel"])[:, 0] + p["critic_value"]["bias"][0]
    log_ratio = np.linspace(-0.5, 0.5, n)  # ratios 0.61 .. 1.65: some inside, some outside [0.8, 1.2]
    value_change = np.linspace(0.5, -0.5, n)  # new - old value: some inside, some outside +-0.2
    batch = ppo.LossBatch(
        obs=jnp.asarray(obs), action=jnp.asarray(action),
        log_prob=jnp.asarray(new_log_prob - log_ratio, jnp.float32),
        value=jnp.asarray(new_value - value_change, jnp.float32),
        advantage=jnp.asarray(rng.normal(size=n), jnp.float32),
        target=jnp.asarray(new_value + rng.normal(size=n), jnp.float32),
        policy_mask=jnp.asarray(rng.random(n) < 0.6, jnp.float32).at[0].set(1.0))
    entropy = np.sum(log_std) + 0.5 * act_dim * (1 + np.log(2 * np.pi))
    return net, params, batch, new_value, entropy


def numpy_ppo_loss(batch, new_value, entropy, clip_eps, vf_coef, ent_coef, clip_value):
    b = jax.tree.map(lambda x: np.asarray(x, np.float64), batch)
    m = b.policy_mask
    ratio = np.exp(np.linspace(-0.5, 0.5, len(m)))
    surrogate = np.minimum(ratio * b.advantage, np.clip(ratio, 1 - clip_eps, 1 + clip_eps) * b.advantage)
    policy_loss = -np.sum(m * surrogate) / m.sum()
    err = (new_value - b.target) ** 2
    if clip_value:
        clipped = b.value + np.clip(new_value - b.value, -clip_eps, clip_eps)
        err = np.maximum(err, (clipped - b.target) ** 2)
    value_loss = 0.5 * err.mean()
    return policy_loss, value_loss, policy_loss + vf_coef * value_loss - ent_coef * entropy


@pytest.mark.parametrize("clip_value", [True, False])
def test_loss_matches_hand_computation(clip_value):
    cfg = ppo.PPOConfig(clip_value=clip_value, **LOSS_CFG)
    net, params, batch, new_value, entropy = loss_case()
    total, terms = _loss_jit(cfg, net, params, batch)
    policy_loss, value_loss, ref_total = numpy_ppo_loss(batch, new_value, entropy, 0.2, 0.5, 0.01, clip_value)
    assert float(terms["policy_loss"]) == pytest.approx(policy_loss, rel=1e-4, abs=1e-5)
    assert float(terms["value_loss"]) == pytest.approx(value_loss, rel=1e-4, abs=1e-5)
    assert float(terms["entropy"]) == pytest.approx(entropy, rel=1e-5)
    assert float(total) == pytest.approx(ref_total, rel=1e-4, abs=1e-5)
    ratio = np.exp(np.linspace(-0.5, 0.5, 8))
    m = np.asarray(batch.policy_mask)
    assert float(terms["clip_frac"]) == pytest.approx(np.sum(m * (np.abs(ratio - 1) > 0.2)) / m.sum(), abs=1e-6)


def test_coefficients_stand_in_for_the_configs_numbers_and_may_be_traced():
    """A sweep passes clip_eps, vf_coef and ent_coef (with the other numeric fields) as a
    Coefficients pytree of traced values; the PPOConfig stays as it was built."""
    cfg = ppo.PPOConfig(**LOSS_CFG)
    net, params, batch, new_value, entropy = loss_case()
    assert ppo.Coefficients.of(cfg) == ppo.Coefficients(learning_rate=cfg.learning_rate, gamma=cfg.gamma,
                                                         gae_lambda=cfg.gae_lambda, clip_eps=0.2, vf_coef=0.5,
                                                         ent_coef=0.01, max_grad_norm=cfg.max_grad_norm)
    traced = jax.jit(lambda c: ppo.ppo_loss(cfg, net, params, batch, coefficients=c)[0])
    swept = ppo.Coefficients.of(cfg).replace(clip_eps=jnp.float32(0.3), vf_coef=jnp.float32(1.0),
                                             ent_coef=jnp.float32(0.1))
    _, _, expected = numpy_ppo_loss(batch, new_value, entropy, 0.3, 1.0, 0.1, cfg.clip_value)
    assert float(traced(swept)) == pytest.approx(expected, rel=1e-4, abs=1e-5)
    assert (cfg.clip_eps, cfg.vf_coef, cfg.ent_coef) == (0.2, 0.5, 0.01)


def test_policy_mask_removes_samples_from_policy_loss_only():
    cfg = ppo.PPOConfig(**LOSS_CFG)
    net, params, batch, _, _ = loss_case(seed=1)
    masked = np.asarray(batch.policy_mask) == 0
    assert masked.any() and (~masked).any()

    def term(name, advantage, log_prob, target):
        b = batch.replace(advantage=advantage, log_prob=log_prob, target=target)
        return ppo.ppo_loss(cfg, net, params, b)[1][name]

    args = (batch.advantage, batch.log_prob, batch.target)
    g_adv, g_logp, _ = jax.jit(jax.grad(functools.partial(term, "policy_loss"), argnums=(0, 1, 2)))(*args)
    np.testing.assert_array_equal(np.asarray(g_adv)[masked], 0.0)
    np.testing.assert_array_equal(np.asarray(g_logp)[masked], 0.0)
    assert np.all(np.asarray(g_adv)[~masked] != 0.0)
    g_target = jax.jit(jax.grad(functools.partial(term, "value_loss"), argnums=2))(*args)
    assert np.all(np.asarray(g_target)[masked] != 0.0)
    # The masked samples' advantages can be anything: the policy loss does not move.
    wild = jnp.where(jnp.asarray(masked), 1e6, batch.advantage)
    policy_loss = jax.jit(functools.partial(term, "policy_loss"))
    assert float(policy_loss(wild, *args[1:])) == float(policy_loss(*args))


# ---- rollout and update on the toy env ------------------------------------------------------

ROLL_T, ROLL_B = 12, 4
ROLL_CFG = ppo.PPOConfig(hidden_sizes=(16,), num_minibatches=4, update_epochs=2)
# Goal 0 sits at the start: every step terminates. The others are out of reach in 5 steps:
# every 5th step truncates.
ROLL_GOALS = np.array([[0.0, 0.0], [1.0, 1.0], [-0.8, 0.9], [0.9, -1.0]], np.float32)


@pytest.fixture(scope="module")
def rolled():
    env = PointMassEnv(episode_length=5, start_noise=0.01)
    net = make_network(ROLL_CFG, env.action_size)
    agent = ppo.init_agent(ROLL_CFG, net, jax.random.key(0), env.observation_size)
    # Non-trivial statistics, so that normalisation inside act/value matters.
    agent = agent.replace(obs_stats=ppo.RunningStats(jnp.array([0.5, -0.2, 0.1, 0.0]), jnp.array([0.3, 2.0, 0.5, 1.5]),
                                                     jnp.float32(10.0)))
    env_state = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), ROLL_B), PointTask(goal=jnp.asarray(ROLL_GOALS)))
    roll = jax.jit(lambda a, s, k: ppo.rollout(ROLL_CFG, net, a, env, s, k, ROLL_T))
    final_state, transitions, last_value = roll(agent, env_state, jax.random.key(2))
    return dict(env=env, net=net, agent=agent, env_state=env_state, final_state=final_state,
                transitions=transitions, last_value=last_value)


def test_rollout_auto_reset_and_bootstrap(rolled):
    env, net, agent, tr = rolled["env"], rolled["net"], rolled["agent"], rolled["transitions"]
    step = jax.jit(jax.vmap(env.step))
    critic = jax.jit(lambda obs: ppo.value(ROLL_CFG, net, agent, obs))
    # Replay the recorded actions through the env, one step at a time.
    state = rolled["env_state"]
    for t in range(ROLL_T):
        np.testing.assert_allclose(tr.obs[t], state.obs, rtol=1e-5, atol=1e-6)
        state = step(state, tr.action[t])
        np.testing.assert_allclose(tr.reward[t], state.reward, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(tr.terminated[t] + tr.truncated[t], state.done)
        trunc = np.asarray(tr.truncated[t]) > 0
        np.testing.assert_allclose(np.asarray(tr.bootstrap_value[t])[trunc], np.asarray(critic(state.info["final_obs"]))[trunc],
                                   rtol=1e-5, atol=1e-6)
        done = np.asarray(state.done) > 0
        # After a done the next observation is a fresh episode's (velocity exactly 0), not final_obs.
        np.testing.assert_array_equal(np.asarray(state.obs)[done, 2:], 0.0)
        assert np.all(np.asarray(state.info["steps"])[done] == 0)
        assert np.all(np.any(np.asarray(state.info["final_obs"])[done] != np.asarray(state.obs)[done], axis=-1))
    np.testing.assert_allclose(rolled["final_state"].obs, state.obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rolled["last_value"], critic(state.obs), rtol=1e-5, atol=1e-6)

    expected_trunc = np.zeros((ROLL_T, ROLL_B), np.float32)
    expected_trunc[4::5, 1:] = 1.0
    np.testing.assert_array_equal(tr.terminated[:, 0], 1.0)
    np.testing.assert_array_equal(tr.terminated[:, 1:], 0.0)
    np.testing.assert_array_equal(tr.truncated, expected_trunc)
    np.testing.assert_array_equal(np.asarray(tr.env_metrics["length"])[expected_trunc > 0], 5.0)


def test_act_normalises_and_deterministic_is_the_mean(rolled):
    net, agent = rolled["net"], rolled["agent"]
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(5, 4)), jnp.float32)

    @jax.jit
    def both(agent, obs, key):
        s = agent.obs_stats
        dist, ref_value = net.apply(agent.params, (obs - s.mean) / jnp.sqrt(s.var + 1e-8))
        reference = (dist.mean(), dist.log_prob(dist.mean()), ref_value)
        return (reference, ppo.act(ROLL_CFG, net, agent, obs, key, deterministic=True),
                ppo.act(ROLL_CFG, net, agent, obs, key)[0])

    reference, deterministic, sampled = both(agent, obs, jax.random.key(0))
    for got, want in zip(deterministic, reference):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not np.allclose(sampled, deterministic[0])


@pytest.fixture(scope="module")
def masked_update(rolled):
    net = rolled["net"]
    return jax.jit(lambda a, tr, lv, k, m: ppo.update(ROLL_CFG, net, a, tr, lv, k, policy_mask=m))


def test_update_metrics_and_statistics(rolled, masked_update):
    agent, tr = rolled["agent"], rolled["transitions"]
    new, metrics = masked_update(agent, tr, rolled["last_value"], jax.random.key(3), jnp.ones((ROLL_T, ROLL_B)))
    assert set(metrics) == {"policy_loss", "value_loss", "entropy", "approx_kl", "clip_frac", "grad_norm",
                            "explained_variance", "kl_stopped", "nonfinite"}
    assert float(metrics["kl_stopped"]) == 0.0  # target_kl is off
    assert all(m.shape == () and m.dtype == jnp.float32 and np.isfinite(m) for m in metrics.values())
    assert float(metrics["nonfinite"]) == 0.0 and float(metrics["grad_norm"]) > 0.0
    assert int(new.updates) == 1
    # Statistics: the previous 10 samples (mean, var) merged with the rollout's observations.
    obs = np.asarray(tr.obs, np.float64).reshape(-1, 4)
    s = agent.obs_stats
    n0, n1 = 10.0, len(obs)
    mean = (n0 * np.asarray(s.mean) + n1 * obs.mean(0)) / (n0 + n1)
    second = (n0 * (np.asarray(s.var) + np.asarray(s.mean) ** 2) + n1 * (obs**2).mean(0)) / (n0 + n1)
    np.testing.assert_allclose(new.obs_stats.mean, mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new.obs_stats.var, second - mean**2, rtol=1e-4, atol=1e-6)
    assert float(new.obs_stats.count) == n0 + n1


def test_target_kl_stops_an_update_at_the_first_minibatch_past_its_bound(rolled):
    """target_kl: the steps from the first minibatch whose approx_kl exceeds 1.5 * target_kl on
    are skipped. A bound below any step's KL leaves one step (the first minibatch's KL is 0
    exactly): the same parameters as an update of one minibatch step; a bound no step reaches
    changes nothing against target_kl=None (up to float rounding)."""
    net, agent, tr, lv = rolled["net"], rolled["agent"], rolled["transitions"], rolled["last_value"]

    def run(cfg):
        return jax.jit(lambda a: ppo.update(cfg, net, a, tr, lv, jax.random.key(3)))(agent)

    off, off_metrics = run(ROLL_CFG)
    loose, loose_metrics = run(dataclasses.replace(ROLL_CFG, target_kl=1e6))
    for a, b in zip(jax.tree.leaves(off.params), jax.tree.leaves(loose.params)):  # the same steps (up to XLA fusion)
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    assert float(loose_metrics["kl_stopped"]) == 0.0 and float(off_metrics["approx_kl"]) > 0.0
    tight, tight_metrics = run(dataclasses.replace(ROLL_CFG, target_kl=1e-12))
    steps = ROLL_CFG.update_epochs * ROLL_CFG.num_minibatches
    np.testing.assert_allclose(float(tight_metrics["kl_stopped"]), (steps - 1) / steps)
    def step_counts(opt_state):  # Adam's counts of the steps it took
        return [int(x) for x in jax.tree.leaves(opt_state) if jnp.ndim(x) == 0 and jnp.issubdtype(x.dtype, jnp.integer)]

    # one step (the first minibatch's), against every step without the bound
    assert step_counts(tight.opt_state) and all(c == 1 for c in step_counts(tight.opt_state)), step_counts(tight.opt_state)
    assert all(c == steps for c in step_counts(off.opt_state))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(tight.params), jax.tree.leaves(agent.params)))
    with pytest.raises(ConfigError, match="target_kl"):
        dataclasses.replace(ROLL_CFG, target_kl=0.0)


def test_update_with_everything_masked_moves_only_the_critic(rolled, masked_update):
    agent = rolled["agent"]
    new, _ = masked_update(agent, rolled["transitions"], rolled["last_value"], jax.random.key(3),
                           jnp.zeros((ROLL_T, ROLL_B)))
    old_p, new_p = agent.params["params"], new.params["params"]
    for name in old_p:
        changed = any(np.any(a != b) for a, b in zip(jax.tree.leaves(old_p[name]), jax.tree.leaves(new_p[name])))
        assert changed == name.startswith("critic"), name


def test_update_flags_nonfinite(rolled, masked_update):
    tr = rolled["transitions"]
    bad = tr.replace(reward=tr.reward.at[3, 1].set(jnp.nan))
    _, metrics = masked_update(rolled["agent"], bad, rolled["last_value"], jax.random.key(3), jnp.ones((ROLL_T, ROLL_B)))
    assert float(metrics["nonfinite"]) == 1.0


def test_update_rejects_bad_shapes(rolled):
    net, agent, tr = rolled["net"], rolled["agent"], rolled["transitions"]
    with pytest.raises(AssertionError, match="policy_mask must be"):
        jax.eval_shape(lambda: ppo.update(ROLL_CFG, net, agent, tr, rolled["last_value"], jax.random.key(0),
                                          policy_mask=jnp.ones((ROLL_B, ROLL_T))))
    with pytest.raises(ConfigError, match="num_minibatches"):
        jax.eval_shape(lambda: ppo.update(ppo.PPOConfig(hidden_sizes=(16,), num_minibatches=5), net, agent, tr,
                                          rolled["last_value"], jax.random.key(0)))


NORM_CFG = ppo.PPOConfig(hidden_sizes=(16,), num_minibatches=4, update_epochs=2, normalize_returns=True)


@pytest.fixture(scope="module")
def scaled_update(rolled):
    """cfg -> jitted scale -> (values, (agent, metrics)): one update of an agent whose
    value-target statistics are (3 scale, (2 scale)^2) on the rollout with every reward, value
    and bootstrap value multiplied by `scale`."""
    net, tr = rolled["net"], rolled["transitions"]

    def make(cfg):
        def run(scale):
            agent = rolled["agent"].replace(return_stats=ppo.RunningStats(
                jnp.array([3.0]) * scale, jnp.array([4.0]) * scale**2, jnp.float32(50.0)))
            values = ppo.value(cfg, net, agent, tr.obs)
            scaled = tr.replace(reward=tr.reward * scale, value=values, bootstrap_value=tr.bootstrap_value * scale)
            last = ppo.value(cfg, net, agent, rolled["final_state"].obs)
            return values, ppo.update(cfg, net, agent, scaled, last, jax.random.key(3))
        return jax.jit(run)

    return {cfg.normalize_returns: make(cfg) for cfg in (NORM_CFG, dataclasses.replace(NORM_CFG, normalize_returns=False))}


@settings(max_examples=5, deadline=None)
@given(scale=st.sampled_from([0.1, 0.5, 7.0, 600.0, 1e4]))
def test_normalized_returns_make_the_update_scale_free(scaled_update, scale):
    """With normalize_returns, multiplying rewards (and so the value-target statistics and the
    critic's values) by a scale > 0 leaves the update's parameters and losses unchanged, and
    value() answers in reward units; without it the critic's update depends on the scale.
    (Scales are kept where the variance floor _VAR_EPS = 1e-8 is negligible.)"""
    values_1, (new_1, m_1) = scaled_update[True](1.0)
    values_s, (new_s, m_s) = scaled_update[True](scale)
    np.testing.assert_allclose(values_s, scale * values_1, rtol=1e-4, atol=1e-6 * scale)
    for a, b in zip(jax.tree.leaves(new_1.params), jax.tree.leaves(new_s.params)):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5)
    for name in ("value_loss", "policy_loss", "explained_variance"):
        np.testing.assert_allclose(m_1[name], m_s[name], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(new_s.return_stats.mean, scale * new_1.return_stats.mean, rtol=1e-4)
    np.testing.assert_allclose(new_s.return_stats.var, scale**2 * new_1.return_stats.var, rtol=1e-3)
    assert float(new_s.return_stats.count) == 50.0 + ROLL_T * ROLL_B
    # the same experiment without normalisation: the value loss grows with the scale squared
    _, (_, plain_1) = scaled_update[False](1.0)
    _, (_, plain_s) = scaled_update[False](600.0)
    assert float(plain_s["value_loss"]) > 1e3 * float(plain_1["value_loss"])


def test_first_normalized_update_standardises_by_its_own_batch(rolled):
    """An agent with no value-target statistics yet: its critic's old outputs are its raw values
    and the targets are standardised by this batch's statistics, which it then keeps."""
    net, tr = rolled["net"], rolled["transitions"]
    agent = rolled["agent"]
    assert float(agent.return_stats.count) == 0.0
    new, metrics = jax.jit(lambda: ppo.update(NORM_CFG, net, agent, tr, rolled["last_value"], jax.random.key(3)))()
    _, returns = ppo.gae(tr.reward, tr.value, tr.terminated, tr.truncated, tr.bootstrap_value, rolled["last_value"],
                         NORM_CFG.gamma, NORM_CFG.gae_lambda)
    np.testing.assert_allclose(new.return_stats.mean, [np.mean(returns)], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new.return_stats.var, [np.var(returns)], rtol=1e-4, atol=1e-6)
    assert np.isfinite(float(metrics["value_loss"])) and float(metrics["value_loss"]) < 10.0


# ---- PPO learns -----------------------------------------------------------------------------


def mean_episode_return(transitions):
    done = transitions.terminated + transitions.truncated
    return (transitions.env_metrics["return"] * done).sum() / jnp.maximum(done.sum(), 1.0)


def test_ppo_learns_point_mass():
    """40 updates of 16 envs x 32 steps (20k env steps), evaluated over 128 steps of 16 envs.
    Measured mean episode return: random uniform actions -2.90 (success 0.03), trained policy
    +0.74 (success 1.00)."""
    env = PointMassEnv()
    cfg = ppo.PPOConfig(learning_rate=1e-3, update_epochs=4, num_minibatches=4, hidden_sizes=(32, 32), gamma=0.95)
    net = make_network(cfg, env.action_size)
    num_envs, num_steps, num_updates = 16, 32, 40

    @jax.jit
    def train_and_evaluate(key):
        init_key, env_key, train_key, eval_key, random_key = jax.random.split(key, 5)
        agent = ppo.init_agent(cfg, net, init_key, env.observation_size)

        def iteration(carry, k):
            agent, env_state = carry
            roll_key, update_key = jax.random.split(k)
            env_state, transitions, last_value = ppo.rollout(cfg, net, agent, env, env_state, roll_key, num_steps)
            agent, _ = ppo.update(cfg, net, agent, transitions, last_value, update_key)
            return (agent, env_state), None

        (agent, _), _ = jax.lax.scan(iteration, (agent, reset_batch(env, env_key, num_envs)),
                                     jax.random.split(train_key, num_updates))
        eval_state = reset_batch(env, eval_key, num_envs)
        _, transitions, _ = ppo.rollout(cfg, net, agent, env, eval_state, eval_key, 4 * env.episode_length)

        def random_step(state, k):
            state = jax.vmap(env.step)(state, jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1))
            return state, (state.metrics["return"] * state.done, state.done, state.metrics["success"] * state.done)

        _, (ret, done, success) = jax.lax.scan(random_step, eval_state, jax.random.split(random_key, 4 * env.episode_length))
        done_trained = transitions.terminated + transitions.truncated
        return (mean_episode_return(transitions), transitions.terminated.sum() / done_trained.sum(),
                ret.sum() / done.sum(), success.sum() / done.sum())

    trained_return, trained_success, random_return, random_success = train_and_evaluate(jax.random.key(0))
    print(f"trained return {float(trained_return):.3f} (success {float(trained_success):.2f}), "
          f"random return {float(random_return):.3f} (success {float(random_success):.2f})")
    assert float(trained_return) > float(random_return) + 1.5
    assert float(trained_success) > 0.8 and float(random_success) < 0.2
