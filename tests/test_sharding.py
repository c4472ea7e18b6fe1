"""Several devices (`Config.num_devices`): the envs split over a mesh give the one-device numbers.

Two CPU devices need XLA_FLAGS=--xla_force_host_platform_device_count=2 before jax starts, so
the runs on them happen in a child process: this file run as a script (`python
tests/test_sharding.py toy OUT`), which saves every leaf of each run's final state and metrics
to OUT/<run>.npz and what it saw (shardings, devices) to OUT/<mode>_<process>.json; the tests
assert on those.
The default child trains Base RL on a point-mass custom domain (tests/toy_env.py: seconds to
compile); the slow one (`nav`) trains base and gacl at the tiny nav preset.

Tolerance of 2 devices against 1: rtol 1e-4, atol 1e-5 (measured: about 1e-6 on the toy, 6e-5
relative on nav). The programs do the same arithmetic; the partitioned one sums the batch means
(losses, gradients, advantage and observation statistics) per device and then across devices,
a different order of float additions.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
import socket
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from toy_env import PointMassEnv

import gacl_jax as gj
from gacl_jax import domains
from gacl_jax.agents import ppo
from gacl_jax.train import TrainOutput, shard_envs

RTOL, ATOL = 1e-4, 1e-5
NUM_ENVS, SEEDS, OBS_SIZE, NUM_OUTER_STEPS = 4, 2, 4, 3
SEEN: dict[str, list] = {}  # probe name -> shardings of the env step's obs batch, as XLA chose them


# ---- the toy domain (both processes) -------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class RangedPointMass(PointMassEnv):
    """The point mass with the return range that make_train normalises returns by."""

    def return_range(self, task):
        return jnp.float32(-0.3 * self.episode_length), jnp.float32(1.0)


@dataclasses.dataclass(frozen=True)
class ProbedPointMass(RangedPointMass):
    """Records in SEEN[probe], when a rollout compiles, how XLA laid out the env step's batch of
    observations. Only in the probe programs: the callback keeps a program out of the
    persistent compilation cache."""

    probe: str = ""

    def step(self, state, action):
        jax.debug.inspect_array_sharding(state.obs, callback=SEEN.setdefault(self.probe, []).append)
        return super().step(state, action)


def _toy_cfg(num_devices):
    return gj.Config.preset("nav", "tiny", method="base", num_envs=NUM_ENVS, num_outer_steps=NUM_OUTER_STEPS,
                            num_devices=num_devices)


def _toy_train(num_devices):
    cfg = _toy_cfg(num_devices)
    env = RangedPointMass(episode_length=8)
    domain = domains.Domain(cfg, env, env.sample_target_tasks(jax.random.PRNGKey(0), 8),
                            lambda t: jnp.linalg.norm(t.goal, axis=-1))
    return gj.make_train(cfg, domain=domain)


# ---- the child process -------------------------------------------------------------------------

def _save(out: pathlib.Path, name: str, tree) -> None:
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]
    np.savez(out / f"{name}.npz", **{jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves})


def _describe(sharding, shape) -> dict:
    return {"shard_shape": list(sharding.shard_shape(tuple(shape))), "devices": sorted(d.id for d in sharding.device_set),
            "replicated": bool(sharding.is_fully_replicated)}


def _rollout_obs(train, probe: str, key: jax.Array) -> jax.Array:
    """obs [T, B, obs] of a student rollout on the probed env, from env states put through
    train.py's shard_envs as outer_step does (the output itself is left to XLA)."""
    cfg, env = _toy_cfg(2), ProbedPointMass(episode_length=8, probe=probe)
    k_init, k_reset, k_roll = jax.random.split(key, 3)
    tasks = jax.tree.map(lambda x: x[:NUM_ENVS], train.reference)
    first = shard_envs(train.mesh, jax.vmap(env.reset)(jax.random.split(k_reset, NUM_ENVS), tasks))
    _, transitions, _ = ppo.rollout(cfg.student, train.network, train.init(k_init).student, env, first, k_roll,
                                    cfg.rollout_steps)
    return transitions.obs


def _shards(x: jax.Array) -> list:
    return sorted([s.device.id, list(s.data.shape)] for s in x.addressable_shards)


def _child_toy(out: pathlib.Path) -> dict:
    from gacl_jax.experiment import over_seeds

    keys = jax.random.split(jax.random.PRNGKey(0), SEEDS)
    plain = jax.jit(_toy_train(None))
    for s in range(SEEDS):
        _save(out, f"plain_{s}", jax.block_until_ready(plain(keys[s])))
    # the way experiment.run drives it: init and the scan as separate programs
    train = _toy_train(2)
    state = jax.jit(train.init)(keys[0])
    state, metrics = jax.block_until_ready(jax.jit(train.run, static_argnums=1)(state, NUM_OUTER_STEPS))
    _save(out, "sharded", TrainOutput(state=state, metrics=metrics))
    _save(out, "vmapped", jax.block_until_ready(jax.jit(over_seeds(train, SEEDS))(keys)))
    _save(out, "eager", jax.block_until_ready(train(keys[0])))  # no jax.jit around it
    obs = jax.jit(functools.partial(_rollout_obs, train, "one"))(keys[0])
    obs_seeds = jax.jit(jax.vmap(functools.partial(_rollout_obs, train, "seeds")))(keys)
    params = jax.tree.leaves(state.student.params)[0]
    return {
        "device_count": jax.device_count(),
        "env_step_obs": {"one": [_describe(s, (NUM_ENVS, OBS_SIZE)) for s in SEEN["one"]],
                         "seeds": [_describe(s, (SEEDS, NUM_ENVS, OBS_SIZE)) for s in SEEN["seeds"]]},
        "rollout_obs": {"one": _shards(obs), "seeds": _shards(obs_seeds), "T": int(obs.shape[0])},
        "params": _describe(params.sharding, params.shape),
    }


def _child_process(out: pathlib.Path) -> dict:
    """One of two processes with one CPU device each, joined by experiments/run.py's
    initialize_distributed: the 2-device toy run over both."""
    import scripts

    scripts.load("run").initialize_distributed()
    result = jax.block_until_ready(jax.jit(_toy_train(2))(jax.random.split(jax.random.PRNGKey(0), SEEDS)[0]))
    _save(out, f"process_{jax.process_index()}", result)
    params = jax.tree.leaves(result.state.student.params)[0]
    return {"process_count": jax.process_count(), "local_devices": jax.local_device_count(),
            "params": _describe(params.sharding, params.shape)}


def _child_nav(out: pathlib.Path) -> dict:
    reference = gj.tasks.reference.generated_reference(jax.random.PRNGKey(3), 16, gj.Config.preset("nav", "tiny").barn)
    for method in ("base", "gacl"):
        for num_devices in (None, 2):
            cfg = gj.Config.preset("nav", "tiny", method=method, reference_size=16, num_devices=num_devices)
            result = jax.jit(gj.make_train(cfg, reference=reference))(jax.random.PRNGKey(0))
            _save(out, f"nav_{method}_{num_devices or 'plain'}", jax.block_until_ready(result))
    return {"device_count": jax.device_count()}


# ---- the parent: run the child once per module ---------------------------------------------------

def _child_env(**extra: str) -> dict:
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
            # the compilation cache of tests/conftest.py
            "JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(jax.config.jax_persistent_cache_min_compile_time_secs),
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": str(jax.config.jax_persistent_cache_min_entry_size_bytes),
            **extra}


def _run_child(mode: str, out: pathlib.Path) -> dict:
    done = subprocess.run([sys.executable, __file__, mode, str(out)], env=_child_env(), capture_output=True,
                          text=True, timeout=1200)
    assert done.returncode == 0, f"child {mode} failed:\n{done.stdout[-3000:]}\n{done.stderr[-6000:]}"
    return json.loads((out / f"{mode}_0.json").read_text())


def _load(out: pathlib.Path, name: str) -> dict:
    with np.load(out / f"{name}.npz") as f:
        return {k: f[k] for k in f.files}


def _assert_close(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for k in a:
        if a[k].dtype.kind == "f":
            np.testing.assert_allclose(b[k], a[k], rtol=RTOL, atol=ATOL, equal_nan=True, err_msg=f"{what}: {k}")
        else:
            np.testing.assert_array_equal(b[k], a[k], err_msg=f"{what}: {k}")


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding_toy")
    return out, _run_child("toy", out)


def test_two_devices_give_the_one_device_result(toy):
    """Same key, same total batch: the final state (agents, optimisers, obs statistics, keys) and
    every metric of 2 devices (init and scan as separate programs) match the plain program."""
    out, info = toy
    assert info["device_count"] == 2
    _assert_close(_load(out, "plain_0"), _load(out, "sharded"), "2 devices vs plain")


def test_an_eager_call_on_two_devices_gives_the_one_device_result(toy):
    """`make_train(cfg with num_devices=2)(key)` called without jax.jit runs (train is jitted
    for a mesh) and ends where the plain program does."""
    out, _ = toy
    _assert_close(_load(out, "plain_0"), _load(out, "eager"), "eager 2 devices vs plain")


def test_vmapped_seeds_on_two_devices_give_each_seed_alone(toy):
    """The sharding composes with vmap over seeds: seed s of the vmapped 2-device run equals the
    plain run of that seed's key (the seed axis stays whole, the env axis is split)."""
    out, _ = toy
    vmapped = _load(out, "vmapped")
    for s in range(SEEDS):
        _assert_close(_load(out, f"plain_{s}"), {k: x[s] for k, x in vmapped.items()}, f"seed {s}")


def test_each_device_holds_its_share_of_the_env_batch(toy):
    """A rollout from env states put through shard_envs (as outer_step does): inside its scan,
    where the env steps, each of the 2 devices holds NUM_ENVS / 2 envs' observations, and so does
    the rollout's output [T, B, obs], which XLA was left to lay out; under vmap over seeds, every
    seed's share."""
    _, info = toy
    steps = info["rollout_obs"]["T"]
    for name, share in (("one", [NUM_ENVS // 2, OBS_SIZE]), ("seeds", [SEEDS, NUM_ENVS // 2, OBS_SIZE])):
        seen = info["env_step_obs"][name]
        assert seen, f"{name}: the env step never compiled"
        for s in seen:
            assert s == {"shard_shape": share, "devices": [0, 1], "replicated": False}, name
        out_share = [steps, *share] if name == "one" else [SEEDS, steps, *share[1:]]
        assert info["rollout_obs"][name] == [[0, out_share], [1, out_share]], name


def test_train_state_is_replicated_on_both_devices(toy):
    _, info = toy
    assert info["params"]["replicated"] and info["params"]["devices"] == [0, 1]


@pytest.mark.slow
def test_nav_base_and_gacl_on_two_devices_give_the_one_device_result(tmp_path):
    """The tiny nav preset, Base RL and GACL (teacher, VAE decoding, antagonist): 2 devices
    against the plain program, same key."""
    _run_child("nav", tmp_path)
    for method in ("base", "gacl"):
        _assert_close(_load(tmp_path, f"nav_{method}_plain"), _load(tmp_path, f"nav_{method}_2"), method)


@pytest.mark.slow
def test_two_processes_give_the_one_device_result(toy, tmp_path):
    """Multi-host in miniature: two processes of one CPU device each, joined through
    jax.distributed as `run.py --distributed` joins them (JAX_COORDINATOR_ADDRESS,
    JAX_NUM_PROCESSES, JAX_PROCESS_ID), run the 2-device toy program over both devices and both
    end with the one-device result, the train state replicated on the two processes' devices."""
    toy_out, _ = toy
    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    children = [subprocess.Popen([sys.executable, __file__, "process", str(tmp_path)],
                                 env=_child_env(XLA_FLAGS="", JAX_CPU_COLLECTIVES_IMPLEMENTATION="gloo",
                                                JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2",
                                                JAX_PROCESS_ID=str(i)),
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    for i, child in enumerate(children):
        log, _ = child.communicate(timeout=1200)
        assert child.returncode == 0, f"process {i} failed:\n{log[-6000:]}"
    plain = _load(toy_out, "plain_0")
    for i in range(2):
        info = json.loads((tmp_path / f"process_{i}.json").read_text())
        assert info["process_count"] == 2 and info["local_devices"] == 1
        assert info["params"]["replicated"] and len(info["params"]["devices"]) == 2
        _assert_close(plain, _load(tmp_path, f"process_{i}"), f"process {i} vs plain")


# ---- in this process (one device) ----------------------------------------------------------------

def test_bad_device_counts_are_config_errors():
    with pytest.raises(gj.ConfigError, match=r"^num_devices: must divide num_envs = 4"):
        gj.Config.preset("nav", "tiny", num_devices=3)
    for bad in (0, 1.5, True):
        with pytest.raises(gj.ConfigError, match=r"^num_devices:"):
            gj.Config.preset("nav", "tiny", num_devices=bad)
    assert gj.Config.preset("nav", "tiny").override({"num_devices": "2"}).num_devices == 2  # from --set
    with pytest.raises(gj.ConfigError, match=r"^num_devices: asks for 2 devices but jax sees 1 .*device_count=2"):
        _toy_train(2)


def test_plain_program_has_no_sharding_constraint_and_one_device_mesh_does():
    """num_devices None lowers init and the scan without any sharding constraint (the one-device
    default is the program it was); num_devices 1 has them, on a one-device mesh."""
    key = jax.random.PRNGKey(0)
    for num_devices, expected in ((None, False), (1, True)):
        train = _toy_train(num_devices)
        state = jax.eval_shape(train.init, key)
        for program in (jax.jit(train.init).lower(key), jax.jit(train.run, static_argnums=1).lower(state, 1)):
            assert ("sharding_constraint" in program.as_text()) == expected, num_devices
    assert _toy_train(1).mesh.devices.tolist() == [jax.devices()[0]] and _toy_train(None).mesh is None


def test_cli_refuses_too_many_devices_before_making_a_run_folder(tmp_path):
    import scripts

    run = scripts.load("run")
    with pytest.raises(SystemExit, match="num_devices: asks for 2 devices"):
        run.main(["--env", "nav", "--preset", "tiny", "--method", "base", "--devices", "2", "--out",
                  str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit, match="--devices applies to a new run"):
        run.main(["--resume", str(tmp_path / "run"), "--devices", "2"])


if __name__ == "__main__":  # the child process: python tests/test_sharding.py {toy,nav} OUT
    mode, folder = sys.argv[1], pathlib.Path(sys.argv[2])
    info = {"toy": _child_toy, "nav": _child_nav, "process": _child_process}[mode](folder)
    (folder / f"{mode}_{jax.process_index()}.json").write_text(json.dumps(info))
