"""Regret estimators and episode statistics against float64 NumPy references."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gacl_jax import ConfigError
from gacl_jax.agents import ppo
from gacl_jax.curriculum import regret
from gacl_jax.curriculum.settings import CurriculumConfig

T, B = 9, 5
SETTINGS = settings(max_examples=25, deadline=None)


def random_window(seed: int, shape=(T, B), end_prob: float = 0.3):
    """[T, B] rewards / values and random end flags: each step ends its episode with end_prob,
    as a termination, a truncation or (sometimes) both."""
    rng = np.random.default_rng(seed)
    ended = rng.random(shape) < end_prob
    kind = rng.integers(0, 3, shape)  # 0 terminated, 1 truncated, 2 both
    terminated = (ended & (kind != 1)).astype(np.float32)
    truncated = (ended & (kind != 0)).astype(np.float32)
    return dict(rewards=rng.normal(size=shape).astype(np.float32), terminated=terminated, truncated=truncated,
                bootstrap_values=rng.normal(size=shape).astype(np.float32),
                last_value=rng.normal(size=shape[1:]).astype(np.float32),
                values=rng.normal(size=shape).astype(np.float32))


def reference_episode_returns(w, gamma):
    """Per slot, the list of discounted episode returns, summed forward episode by episode."""
    n_steps, n_slots = w["rewards"].shape
    out = []
    for b in range(n_slots):
        returns, start = [], 0
        for t in range(n_steps):
            term, trunc = w["terminated"][t, b] > 0, w["truncated"][t, b] > 0
            last = t == n_steps - 1
            if term or trunc or last:
                rewards = np.asarray(w["rewards"][start:t + 1, b], np.float64)
                g = float(np.sum(rewards * gamma ** np.arange(len(rewards))))
                if term:
                    tail = 0.0
                elif trunc:
                    tail = float(w["bootstrap_values"][t, b])
                else:
                    tail = float(w["last_value"][b])
                returns.append(g + gamma ** len(rewards) * tail)
                start = t + 1
        out.append(returns)
    return out


@pytest.fixture(scope="module")
def stats_fn():
    return jax.jit(regret.episode_return_stats)


def check_stats(stats_fn, w, gamma):
    got = stats_fn(w["rewards"], w["terminated"], w["truncated"], w["bootstrap_values"], w["last_value"], gamma)
    ref = reference_episode_returns(w, gamma)
    np.testing.assert_array_equal(got["count"], [len(r) for r in ref])
    np.testing.assert_allclose(got["mean"], [np.mean(r) for r in ref], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["max"], [np.max(r) for r in ref], rtol=1e-5, atol=1e-5)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), gamma=st.floats(0.0, 1.0), end_prob=st.sampled_from([0.0, 0.2, 0.6, 1.0]))
def test_episode_return_stats_matches_reference(stats_fn, seed, gamma, end_prob):
    check_stats(stats_fn, random_window(seed, end_prob=end_prob), gamma)


def test_episode_return_stats_edge_patterns(stats_fn):
    w = random_window(0)
    zeros = np.zeros((T, B), np.float32)
    # Ends on the last step start no further episode; a single-step window is one episode.
    ends_last = zeros.copy()
    ends_last[-1] = 1.0
    for terminated, truncated in [(zeros, zeros), (ends_last, zeros), (zeros, ends_last), (zeros + 1, zeros)]:
        check_stats(stats_fn, dict(w, terminated=terminated, truncated=truncated), 0.9)
    got = stats_fn(w["rewards"], zeros, zeros, w["bootstrap_values"], w["last_value"], 0.9)
    np.testing.assert_array_equal(got["count"], np.ones(B))
    one_step = jax.tree.map(lambda x: x[:1] if x.ndim == 2 else x, w)
    check_stats(jax.jit(regret.episode_return_stats), one_step, 0.5)


def test_episode_return_stats_rejects_bad_shapes():
    w = random_window(1)
    with pytest.raises(AssertionError):
        regret.episode_return_stats(w["rewards"], w["terminated"][:-1], w["truncated"], w["bootstrap_values"],
                                    w["last_value"], 0.9)
    with pytest.raises(AssertionError):
        regret.episode_return_stats(w["rewards"], w["terminated"], w["truncated"], w["bootstrap_values"],
                                    w["last_value"][:-1], 0.9)


def reference_gae(w, gamma, lam):
    """float64 GAE, step by step."""
    n_steps, n_slots = w["rewards"].shape
    adv = np.zeros((n_steps, n_slots))
    for b in range(n_slots):
        running = 0.0
        for t in reversed(range(n_steps)):
            term, trunc = w["terminated"][t, b] > 0, w["truncated"][t, b] > 0
            if term:
                next_value = 0.0
            elif trunc:
                next_value = w["bootstrap_values"][t, b]
            elif t == n_steps - 1:
                next_value = w["last_value"][b]
            else:
                next_value = w["values"][t + 1, b]
            delta = w["rewards"][t, b] + gamma * next_value - w["values"][t, b]
            running = delta + (0.0 if (term or trunc) else gamma * lam * running)
            adv[t, b] = running
    return adv


_agent_scores = jax.jit(lambda t, last_value: regret.agent_scores(t, last_value, 0.95, 0.9))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_agent_scores_matches_reference(seed):
    w = random_window(seed)
    transitions = ppo.Transition(obs=np.zeros((T, B, 1), np.float32), action=np.zeros((T, B, 1), np.float32),
                                 log_prob=np.zeros((T, B), np.float32), value=w["values"], reward=w["rewards"],
                                 terminated=w["terminated"], truncated=w["truncated"],
                                 bootstrap_value=w["bootstrap_values"])
    scores = _agent_scores(transitions, w["last_value"])
    ref = reference_episode_returns(w, 0.95)
    np.testing.assert_allclose(scores.mean_return, [np.mean(r) for r in ref], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(scores.max_return, [np.max(r) for r in ref], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(scores.first_value, w["values"][0])
    np.testing.assert_allclose(scores.positive_value_loss, np.maximum(reference_gae(w, 0.95, 0.9), 0).mean(0),
                               rtol=1e-5, atol=1e-5)


# ---- estimators ------------------------------------------------------------------------------


def random_scores(rng, n):
    mean = rng.normal(size=n)
    return regret.AgentScores(mean_return=jnp.asarray(mean, jnp.float32),
                              max_return=jnp.asarray(mean + rng.exponential(size=n), jnp.float32),
                              first_value=jnp.asarray(rng.normal(size=n), jnp.float32),
                              positive_value_loss=jnp.asarray(rng.exponential(size=n), jnp.float32))


def reference_regret(name, s, a):
    s, a = jax.tree.map(np.asarray, s), jax.tree.map(np.asarray, a)
    out = []
    for i in range(len(s.mean_return)):
        if name == "flexible":
            if a.max_return[i] >= s.max_return[i]:
                out.append(a.max_return[i] - s.mean_return[i])
            else:
                out.append(s.max_return[i] - a.mean_return[i])
        elif name == "paired":
            out.append(a.max_return[i] - s.mean_return[i])
        elif name == "value":
            out.append(a.first_value[i] - s.first_value[i])
        else:
            out.append(s.positive_value_loss[i])
    return np.array(out)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), name=st.sampled_from(sorted(regret.ESTIMATORS)))
def test_estimators_match_reference(seed, name):
    rng = np.random.default_rng(seed)
    student, antagonist = random_scores(rng, 16), random_scores(rng, 16)
    # ties in max return: the designated antagonist keeps its role
    antagonist = antagonist.replace(max_return=antagonist.max_return.at[:2].set(student.max_return[:2]))
    got = regret.get(name)(student, antagonist)
    np.testing.assert_allclose(got, reference_regret(name, student, antagonist), rtol=1e-6, atol=1e-6)


def test_flexible_does_not_depend_on_which_agent_is_called_the_antagonist():
    rng = np.random.default_rng(3)
    s, a = random_scores(rng, 64), random_scores(rng, 64)
    assert np.all(np.asarray(s.max_return) != np.asarray(a.max_return))
    np.testing.assert_array_equal(regret.flexible(s, a), regret.flexible(a, s))


def test_get_rejects_unknown_names_and_config_accepts_exactly_the_estimators():
    with pytest.raises(ConfigError, match="curriculum.regret"):
        regret.get("maxmc")
    for name in regret.ESTIMATORS:
        assert CurriculumConfig(regret=name).regret == name
    with pytest.raises(ConfigError, match="curriculum.regret"):
        CurriculumConfig(regret="maxmc")
