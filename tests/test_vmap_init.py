"""Network initialisation under `jax.vmap` over seeds (the cause of the old hang of
`jit(vmap(train))` on the CPU): no LAPACK call is batched, every seed gets the weights it gets
alone, and the kernels are orthogonal at the documented scales.

jaxlib 0.10's CPU LAPACK kernels split a batched call over XLA's intra-op thread pool and block
until it is done; with as many independent batched QRs running at once as the pool has threads
they wait on each other forever. A batched call in the lowered program is that risk, so the first
test looks for one there instead of waiting for a hang.
"""
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gacl_jax.agents import PPOConfig, make_network

OBS_SIZE = 729  # the navigation env's observation (720 LiDAR beams + 9)
SEEDS = 3
SCALES = {"actor_hidden_0": np.sqrt(2.0), "actor_hidden_1": np.sqrt(2.0), "actor_mean": 0.01,
          "critic_hidden_0": np.sqrt(2.0), "critic_hidden_1": np.sqrt(2.0), "critic_value": 1.0}


@pytest.fixture(scope="module")
def init():
    network = make_network(PPOConfig(hidden_sizes=(32, 32)), 2)
    return lambda key: network.init(key, jnp.zeros((OBS_SIZE,), jnp.float32))


@pytest.fixture(scope="module", params=["raw", "typed"])
def keys(request):
    if request.param == "raw":
        return jax.random.split(jax.random.PRNGKey(0), SEEDS)
    return jax.random.split(jax.random.key(0), SEEDS)


@pytest.fixture(scope="module")
def vmapped_params(init, keys):
    """The parameters of SEEDS seeds initialised together (leading seed axis)."""
    return jax.block_until_ready(jax.jit(jax.vmap(init))(keys))


def test_no_lapack_call_is_batched_over_seeds(init, keys):
    text = jax.jit(jax.vmap(init)).lower(keys).as_text()
    calls = re.findall(r'custom_call @(lapack_\w+)\(.*?num_batch_dims = "(\d+)"', text)
    assert calls, "expected the orthogonal initialiser's QR as LAPACK calls in the lowered program"
    batched = sorted({name for name, dims in calls if dims != "0"})
    assert not batched, f"LAPACK calls batched over the seed axis (deadlock on the CPU): {batched}"


def test_each_seed_gets_its_one_seed_weights(init, keys, vmapped_params):
    one = jax.jit(init)
    for s in range(SEEDS):
        for a, b in zip(jax.tree.leaves(vmapped_params), jax.tree.leaves(one(keys[s]))):
            np.testing.assert_array_equal(np.asarray(a)[s], np.asarray(b))
    kernel = np.asarray(vmapped_params["params"]["actor_hidden_0"]["kernel"])
    assert not np.allclose(kernel[0], kernel[1]), "two seeds got the same weights"


def test_kernels_are_orthogonal_at_their_scales(vmapped_params):
    for name, scale in SCALES.items():
        for k in np.asarray(vmapped_params["params"][name]["kernel"], np.float64):
            gram = k.T @ k if k.shape[0] >= k.shape[1] else k @ k.T
            np.testing.assert_allclose(gram, scale**2 * np.eye(len(gram)), atol=1e-5 * max(scale**2, 1.0),
                                       err_msg=name)
