"""Recurrent (GRU) PPO: config, hidden-state resets at episode ends, the update's re-run of the
recurrence against the rollout, a memory task an MLP cannot solve, and make_train on nav."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from hypothesis import given, settings
from hypothesis import strategies as st

import gacl_jax as gj
from gacl_jax import ConfigError
from gacl_jax.agents import ppo
from gacl_jax.agents.networks import make_network
from gacl_jax.envs.base import State
from gacl_jax.evaluation import run_episodes

# ---- a memory task --------------------------------------------------------------------------


@struct.dataclass
class CueTask:
    cue: jax.Array  # float32 [], -1 or +1


@dataclasses.dataclass(frozen=True)
class CueEnv:
    """The cue (+-1) is shown at step 0 only; the action at step `delay` is rewarded by
    -(action - cue)^2 and ends the episode (terminated). obs [2]: (cue at step 0 else 0, step /
    delay). A memoryless policy acts alike for both cues at step `delay`, so its mean final
    reward over the two cues is -(a^2 + 1) <= -1; a policy that remembers the cue reaches 0."""

    delay: int = 3
    observation_size: int = 2
    action_size: int = 1

    def _obs(self, steps, cue):
        return jnp.stack([jnp.where(steps == 0, cue, 0.0), steps / self.delay]).astype(jnp.float32)

    def reset(self, key, task):
        zero = jnp.zeros(())
        steps = jnp.zeros((), jnp.int32)
        obs = self._obs(steps, task.cue)
        return State(data=steps, obs=obs, reward=zero, done=zero, metrics={"return": zero, "success": zero},
                     info={"truncation": zero, "final_obs": obs, "steps": steps, "rng": key}, task=task,
                     next_task=task)

    def step(self, state, action):
        last = state.data == self.delay
        error = jnp.square(jnp.clip(action[0], -1.0, 1.0) - state.task.cue)
        reward = jnp.where(last, -error, 0.0)
        done = last.astype(jnp.float32)
        rng, cue_key = jax.random.split(state.info["rng"])
        next_cue = jnp.where(jax.random.bernoulli(cue_key), 1.0, -1.0)  # a new cue each episode
        steps = jnp.where(last, 0, state.data + 1)
        task = CueTask(jnp.where(last, next_cue, state.task.cue))
        final_obs = self._obs(state.data + 1, state.task.cue)
        metrics = {"return": reward, "success": (last & (error < 0.25)).astype(jnp.float32)}
        return State(data=steps, obs=self._obs(steps, task.cue), reward=reward, done=done, metrics=metrics,
                     info={"truncation": jnp.zeros(()), "final_obs": final_obs, "steps": steps, "rng": rng},
                     task=task, next_task=task)

    def sample_target_tasks(self, key, n):
        return CueTask(jnp.where(jax.random.bernoulli(key, shape=(n,)), 1.0, -1.0))


ENV = CueEnv()
NUM_ENVS = 8


def fresh_states(key, num_envs=NUM_ENVS):
    k_task, k_reset = jax.random.split(key)
    return jax.vmap(ENV.reset)(jax.random.split(k_reset, num_envs), ENV.sample_target_tasks(k_task, num_envs))


def gru_config(**changes):
    return ppo.PPOConfig(**{"hidden_sizes": (16,), "recurrent": "gru", "recurrent_size": 16, "num_minibatches": 2,
                            **changes})


# ---- config ---------------------------------------------------------------------------------


@pytest.mark.parametrize("field,bad", [("recurrent", "lstm"), ("recurrent", None), ("recurrent_size", 0),
                                       ("recurrent_size", 8.0)])
def test_config_rejects_bad_values(field, bad):
    with pytest.raises(ConfigError, match=f"^{field}:"):
        ppo.PPOConfig(**{field: bad})


def test_recurrent_minibatches_split_the_envs():
    ppo.check_batch(gru_config(num_minibatches=4), 3, 8, "student")
    with pytest.raises(ConfigError, match=r"^student\.num_minibatches: must divide num_envs = 6"):
        ppo.check_batch(gru_config(num_minibatches=4), 8, 6, "student")  # 48 samples would split, 6 envs do not


@pytest.fixture(scope="module")
def agent():
    cfg = gru_config()
    network = make_network(cfg, ENV.action_size)
    return cfg, network, ppo.init_agent(cfg, network, jax.random.PRNGKey(0), ENV.observation_size)


def test_missing_hidden_is_a_clear_error(agent):
    cfg, network, agent_state = agent
    with pytest.raises(ConfigError, match="^hidden:"):
        ppo.act(cfg, network, agent_state, jnp.zeros((3, 2)), jax.random.PRNGKey(1))


# ---- rollout and update ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_windows(agent):
    """Two consecutive 6-step windows (the second starts mid-episode, from a nonzero hidden state)."""
    cfg, network, agent_state = agent

    @jax.jit
    def run(key):
        k0, k1, k2 = jax.random.split(key, 3)
        state, first, _ = ppo.rollout(cfg, network, agent_state, ENV, fresh_states(k0), k1, 6)
        state, second, last_value = ppo.rollout(cfg, network, agent_state, ENV, state, k2, 6)
        return state, first, second, last_value

    return run(jax.random.PRNGKey(1))


def test_hidden_state_is_zero_exactly_after_episode_ends(two_windows):
    state, first, second, _ = two_windows
    hidden = np.concatenate([first.hidden, second.hidden])  # [12, B, H]
    done = np.concatenate([first.terminated + first.truncated, second.terminated + second.truncated])
    starts = np.concatenate([np.ones((1, NUM_ENVS)), done[:-1]]) > 0  # step 0 of every episode
    np.testing.assert_array_equal(starts, np.broadcast_to(np.arange(12)[:, None] % (ENV.delay + 1) == 0, starts.shape))
    assert np.all(hidden[starts] == 0.0)
    assert np.all(np.abs(hidden[~starts]).max(-1) > 0.0)
    # the carried state after the last step, which ended every episode (12 steps = 3 episodes)
    assert isinstance(state, ppo.RolloutState) and np.all(done[-1] > 0)
    assert state.hidden.shape == (NUM_ENVS, 16) and np.all(state.hidden == 0.0)


def test_update_reruns_the_recurrence_exactly(agent, two_windows):
    """The second window starts mid-episode: re-running from transitions.hidden[0] with resets at
    the window's dones reproduces every behaviour log-prob and value, so the first ratio is 1."""
    cfg, network, agent_state = agent
    _, _, tr, last_value = two_windows
    done = tr.terminated + tr.truncated
    batch = ppo.LossBatch(obs=ppo.normalize(cfg, agent_state.obs_stats, tr.obs), action=tr.action,
                          log_prob=tr.log_prob, value=tr.value, advantage=jnp.zeros_like(tr.reward),
                          target=jnp.zeros_like(tr.reward), policy_mask=jnp.ones_like(tr.reward),
                          reset=jnp.concatenate([jnp.zeros_like(done[:1]), done[:-1]]))
    batch = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), batch).replace(hidden=tr.hidden[0])
    log_prob, _, value = jax.jit(ppo._unroll, static_argnums=0)(network, agent_state.params, batch)
    np.testing.assert_allclose(log_prob.T, tr.log_prob, atol=1e-5)
    np.testing.assert_allclose(value.T, tr.value, atol=1e-5)

    one_step = dataclasses.replace(cfg, update_epochs=1, num_minibatches=1)
    _, metrics = jax.jit(lambda t, v, k: ppo.update(one_step, network, agent_state, t, v, k))(
        tr, last_value, jax.random.PRNGKey(2))
    assert abs(float(metrics["approx_kl"])) < 1e-6 and float(metrics["clip_frac"]) == 0.0


@settings(max_examples=10, deadline=None)
@given(st.lists(st.booleans(), min_size=8, max_size=8), st.integers(0, 2 ** 16))
def test_unroll_restarts_at_every_reset(agent, resets, seed):
    """With reset flags placed anywhere, changing everything before the last reset (observations,
    actions, the initial hidden state) leaves the unroll from that reset on unchanged, and
    without any reset a change of the initial hidden state reaches the last step."""
    _, network, agent_state = agent
    resets = jnp.asarray(resets, jnp.float32)
    a = _random_window(jax.random.PRNGKey(seed), resets)
    b = _random_window(jax.random.PRNGKey(seed + 1), resets)
    last = int(np.flatnonzero(resets).max()) if resets.any() else None
    # b: a's window from the last reset on, other data before it
    keep = (jnp.arange(8) >= (8 if last is None else last))[None]
    b = jax.tree.map(lambda x, y: jnp.where(keep.reshape(keep.shape + (1,) * (x.ndim - 2)), x, y),
                     a.replace(hidden=None), b.replace(hidden=None)).replace(hidden=b.hidden)
    log_a = np.asarray(_jit_unroll(network, agent_state.params, a)[0])
    log_b = np.asarray(_jit_unroll(network, agent_state.params, b)[0])
    if last is None:
        assert log_a[0, -1] != log_b[0, -1]
    else:
        np.testing.assert_array_equal(log_a[:, last:], log_b[:, last:])


@jax.jit
def _random_window(key, resets):
    """One env window [1, T] of random observations and actions from a random hidden state."""
    k_obs, k_act, k_h = jax.random.split(key, 3)
    zeros = jnp.zeros((1, resets.shape[0]))
    return ppo.LossBatch(obs=jax.random.normal(k_obs, (*zeros.shape, 2)), action=jax.random.normal(k_act, (*zeros.shape, 1)),
                         log_prob=zeros, value=zeros, advantage=zeros, target=zeros, policy_mask=zeros + 1.0,
                         hidden=jax.random.normal(k_h, (1, 16)), reset=resets[None])


_jit_unroll = jax.jit(ppo._unroll, static_argnums=0)


# ---- learning the memory task ---------------------------------------------------------------


def _train_and_score(cfg, num_updates, num_envs=16, num_steps=16):
    """num_updates of PPO on CueEnv (rollouts continue across windows); returns the mean final
    reward of the deterministic policy over the two cues."""
    network = make_network(cfg, ENV.action_size)
    recurrent = network.is_recurrent

    @jax.jit
    def run(key):
        k_init, k_env, k_loop = jax.random.split(key, 3)
        agent_state = ppo.init_agent(cfg, network, k_init, ENV.observation_size)
        state = fresh_states(k_env, num_envs)
        if recurrent:
            state = ppo.RolloutState(state, network.zero_hidden((num_envs,)))

        def iteration(carry, k):
            agent_state, state = carry
            k_roll, k_upd = jax.random.split(k)
            state, tr, last_value = ppo.rollout(cfg, network, agent_state, ENV, state, k_roll, num_steps)
            agent_state, _ = ppo.update(cfg, network, agent_state, tr, last_value, k_upd)
            return (agent_state, state), None

        (agent_state, _), _ = jax.lax.scan(iteration, (agent_state, state), jax.random.split(k_loop, num_updates))
        tasks = CueTask(jnp.array([-1.0, 1.0]))
        if recurrent:
            def act_fn(states, hidden, k):
                a, _, _, hidden = ppo.act(cfg, network, agent_state, states.obs, k, deterministic=True, hidden=hidden)
                return a, hidden
            metrics = run_episodes(ENV, act_fn, tasks, key, ENV.delay + 1, network.zero_hidden((2,)))
        else:
            metrics = run_episodes(ENV, lambda s, k: ppo.act(cfg, network, agent_state, s.obs, k, deterministic=True)[0],
                                   tasks, key, ENV.delay + 1)
        return metrics["return"].mean()

    return float(run(jax.random.PRNGKey(0)))


LEARN = dict(hidden_sizes=(32,), recurrent_size=32, learning_rate=3e-3, num_minibatches=2, update_epochs=4,
             ent_coef=0.0, gamma=0.9)


def test_gru_learns_the_cue_a_little():
    """Cheap check: 30 updates already beat every memoryless policy's bound of -1."""
    assert _train_and_score(gru_config(**LEARN), 30) > -0.8


@pytest.mark.slow
def test_gru_solves_the_memory_task_an_mlp_cannot():
    mlp = _train_and_score(ppo.PPOConfig(**LEARN), 300)
    gru = _train_and_score(gru_config(**LEARN), 300)
    assert mlp <= -1.0 + 1e-6  # the bound of any memoryless policy
    assert gru > -0.1


# ---- make_train on nav ----------------------------------------------------------------------


@pytest.mark.slow
def test_make_train_with_a_recurrent_student_on_nav():
    cfg = gj.Config.preset("nav", "tiny", reference_size=16, method="gacl",
                           **{"student.recurrent": "gru", "student.recurrent_size": 8})
    reference = gj.tasks.reference.generated_reference(jax.random.PRNGKey(3), 16, cfg.barn)
    train = gj.make_train(cfg, reference=reference)
    out = jax.block_until_ready(jax.jit(train)(jax.random.PRNGKey(0)))
    assert "gru" in out.state.student.params["params"] and "gru" in out.state.antagonist.params["params"]
    for k in ("student/policy_loss", "student/value_loss", "antagonist/approx_kl", "student/grad_norm"):
        assert np.all(np.isfinite(np.asarray(out.metrics[k]))), k
    assert float(np.max(out.metrics["nonfinite"])) == 0.0
    report = gj.evaluate(cfg, out.state, jax.random.PRNGKey(1), num_tasks=4, reference=reference)
    assert np.isfinite(report["mean"]["success"])
