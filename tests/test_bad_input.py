"""Bad input at the public boundaries: one table of (group, input, call, error, message), the
source of docs/bad_input.md, and hypothesis properties over generated bad and edge values.

Each call raises the error named in its row with the message fragment in its text, outside jit
(config errors before anything is traced). After changing TABLE, regenerate the doc with
`python tests/test_bad_input.py` (test_doc_matches_the_table fails until then).
"""
import dataclasses
import functools
import json
import math
import pathlib
import shutil

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import gacl_jax as gj
import scripts
from gacl_jax import checkpoint, domains, experiment
from gacl_jax.agents.ppo import PPOConfig
from gacl_jax.curriculum.settings import CurriculumConfig
from gacl_jax.tasks import barn, reference, terrain, vae

ConfigError, TaskError, CheckpointError = gj.ConfigError, gj.TaskError, checkpoint.CheckpointError
RunFolderError = experiment.RunFolderError
NoRunFolderError = experiment.NoRunFolderError
RunFolderExistsError = experiment.RunFolderExistsError
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "bad_input.md"
S = barn.GRID_SIZE
TC = terrain.TerrainConfig()
NX, NY = TC.grid_shape
NAV = gj.Config.preset("nav", "tiny")
QUAD = gj.Config.preset("quadruped", "tiny")


def tiny(**overrides):
    return gj.Config.preset("nav", "tiny", **overrides)


# ---- valid inputs, made bad one field at a time ---------------------------------------------


def nav_reference(n=3, **changes) -> barn.NavTask:
    """n open maps (walls only) with the straight path along row 15: a valid reference set."""
    grid = np.zeros((n, S, S), np.uint8)
    grid[:, [0, S - 1]] = 1
    path = np.full((n, barn.MAX_PATH, 2), -1, np.int32)
    path[:, :S] = np.stack([np.full(S, 15), np.arange(S)], axis=-1)
    tasks = barn.NavTask(grid=grid, start=np.tile(np.float32(barn.START_POSE), (n, 1)),
                         goal=np.tile(np.float32(barn.GOAL_XY), (n, 1)), path=path,
                         path_length=np.full(n, S, np.int32))
    return tasks.replace(**changes)


def terrain_reference(n=2, **changes) -> terrain.TerrainTask:
    """n flat corridors without ceiling obstacles: a valid reference set."""
    floor = np.zeros((n, NX, NY), np.float32)
    tasks = terrain.TerrainTask(floor=floor, ceiling=floor + TC.free_gap,
                                start=np.tile(np.float32([TC.start_x, 0, 0]), (n, 1)),
                                goal=np.tile(np.float32([TC.goal_x, 0]), (n, 1)))
    return tasks.replace(**changes)


def with_entry(a, index, value):
    a = np.array(a)
    a[index] = value
    return a


FLOOR = np.zeros((NX, NY), np.float32)
CEILING = FLOOR + TC.free_gap


def npz(tmp, **arrays):
    path = tmp / "reference.npz"
    np.savez(path, **arrays)
    return path


def not_an_npz(tmp, content=b"random bytes, not a zip archive"):
    path = tmp / "garbage.npz"
    path.write_bytes(content)
    return path


def unsolvable_grids(n=3, which=1):
    grids = np.asarray(nav_reference(n).grid).copy()
    grids[which, :, 10] = 1  # a full column of obstacles
    return grids


# ---- checkpoints ---------------------------------------------------------------------------


def ck_state(n=3, dtype=jnp.float32):
    return {"w": jnp.arange(n * 4, dtype=dtype).reshape(n, 4), "step": jnp.int32(1)}


def saved(tmp, steps=(1,)):
    folder = tmp / "ck"
    for step in steps:
        checkpoint.save(folder, step, ck_state(), {"step": step})
    return folder


def damaged(tmp, how):
    folder = saved(tmp)
    files = [f for f in (folder / "1").rglob("*") if f.is_file()]
    if how == "truncate":
        for f in files:
            if "state" in f.parts and f.name != "_METADATA" and f.stat().st_size > 0:
                f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    elif how == "garbage":
        for f in files:
            if "state" in f.parts and f.name != "_METADATA":
                f.write_bytes(b"\x00garbage" * 7)
    elif how == "metadata":
        (folder / "1" / "meta" / "metadata").write_text("{not json")
    elif how == "no state":
        shutil.rmtree(folder / "1" / "state")
    elif how in ("same-size garbage", "one flipped bit"):
        f = max((f for f in files if f.parent.name == "d"), key=lambda f: f.stat().st_size)
        data = bytearray(f.read_bytes())
        if how == "one flipped bit":
            data[len(data) // 2] ^= 1
        else:
            data[8:24] = b"\x00garbage\x00garbage"
        f.write_bytes(bytes(data))
    elif how == "no checksums":
        (folder / "1" / checkpoint.CHECKSUM_FILE).unlink()
    return folder


def empty_folder(tmp):
    (tmp / "empty").mkdir()
    return tmp / "empty"


def run_folder_without_config(tmp):
    (tmp / "run" / experiment.CHECKPOINT_DIR).mkdir(parents=True)
    return tmp / "run"


def run_folder(tmp, edit=None, text=None, reference=None):
    """A run folder's config.json as a tiny nav run writes it (with `reference`: a reference file
    `reference`'s maps, its copy and hash), then `edit(record)` applied or `text` written instead."""
    out = tmp / "run"
    out.mkdir()
    digest = None
    if reference is not None:
        digest = experiment.tasks_sha256(reference.load_reference(npz(tmp, **reference_arrays(nav_reference()))))
        shutil.copy(tmp / "reference.npz", out / experiment.REFERENCE_FILE)
    experiment.save_run_config(out, NAV, 1, 0, 1, 1, None if reference is None else "reference.npz",
                               reference_sha256=digest)
    path = out / experiment.CONFIG_FILE
    if edit is not None:
        record = json.loads(path.read_text())
        edit(record)
        path.write_text(json.dumps(record))
    if text is not None:
        path.write_text(text(path.read_text()))
    return out


def reference_arrays(tasks):
    return {"grids": np.asarray(tasks.grid), "paths": np.asarray(tasks.path), "path_lengths": tasks.path_length}


def replaced_reference(tmp):
    """A run folder whose copy of the reference set was replaced by other maps."""
    out = run_folder(tmp, reference=reference)
    other = nav_reference(2)
    np.savez(out / experiment.REFERENCE_FILE, **reference_arrays(other))
    return out


def without(*names):
    def edit(record):
        for name in names:
            section = record
            *parents, last = name.split(".")
            for part in parents:
                section = section[part]
            del section[last]
    return edit


def user_folder(tmp):
    """A folder of the user's own files (not a run)."""
    (tmp / "mine").mkdir()
    (tmp / "mine" / "config.json").write_text('{"my": "settings"}')
    (tmp / "mine" / "metrics.csv").write_text("a,b\n1,2\n")
    return tmp / "mine"


def run_cli(*argv):
    return scripts.load("run").main(list(argv))


def policy_folder(tmp):
    """A run folder of the tiny nav config holding an untrained student as its policy."""
    from gacl_jax.agents import networks, ppo

    out = tmp / "run"
    out.mkdir()
    experiment.save_run_config(out, NAV, seeds=1, seed=0, chunk=1, checkpoint_every=1, reference=None)
    env = nav_env()
    network = networks.make_network(NAV.student, env.action_size)
    agent = ppo.init_agent(NAV.student, network, jax.random.key(0), env.observation_size)
    checkpoint.save(out / experiment.POLICY_DIR, 1, jax.tree.map(lambda x: x[None], agent), {"step": 1})
    return out


@functools.cache
def nav_env():
    return domains.make_env(NAV)


@functools.cache
def quad_env():
    return domains.make_env(QUAD)


def one_task(tasks, i=0):
    return jax.tree.map(lambda x: x[i], tasks)


def env_state(env, batch=()):
    """An env state as far as `step` looks at it before it steps: obs [*batch, observation_size]
    (what `env.reset`, or `jax.vmap(env.reset)` for a batch, returns)."""
    from gacl_jax.envs.base import State

    zeros = np.zeros(batch, np.float32)
    return State(data=None, obs=np.zeros((*batch, env.observation_size), np.float32), reward=zeros, done=zeros,
                 metrics={}, info={}, task=None, next_task=None)


@functools.cache
def tiny_vae():
    """(VAEConfig, codec, params) of an untrained tiny task VAE (latent_dim 32)."""
    codec = domains.make_codec(NAV)
    return NAV.vae, codec, vae.init_params(NAV.vae, codec, jax.random.key(0))


def saved_vae(tmp):
    return vae.save_vae(tmp / "vae", *tiny_vae())


# ---- the table -----------------------------------------------------------------------------
# (group, input, call(tmp), error type, fragment of the message)

TABLE = [
    # config: each raises while the Config is built, before anything is traced or compiled
    ("config", "unknown method", lambda t: gj.Config(method="ppo"), ConfigError, "method: must be one of"),
    ("config", "unknown env", lambda t: gj.Config(env="car"), ConfigError, "env: unknown domain 'car'"),
    ("config", "unknown preset", lambda t: gj.Config.preset("nav", "huge"), ConfigError, "preset: must be one of"),
    ("config", "num_envs = 0", lambda t: tiny(num_envs=0), ConfigError, "num_envs: must be > 0"),
    ("config", "negative rollout_steps", lambda t: tiny(rollout_steps=-16), ConfigError, "rollout_steps: must be > 0"),
    ("config", "num_outer_steps not an integer", lambda t: tiny(num_outer_steps=2.5), ConfigError,
     "num_outer_steps: must be an integer"),
    ("config", "vae.latent_dim = 0", lambda t: tiny(**{"vae.latent_dim": 0}), ConfigError, "vae.latent_dim: must be > 0"),
    ("config", "negative vae.batch_size", lambda t: tiny(**{"vae.batch_size": -8}), ConfigError,
     "vae.batch_size: must be > 0"),
    ("config", "terrain.grid_shape with a side of 1", lambda t: tiny(**{"terrain.grid_shape": (1, 32)}), ConfigError,
     "terrain.grid_shape: must be two ints >= 2"),
    ("config", "negative student.learning_rate", lambda t: tiny(**{"student.learning_rate": -1e-3}), ConfigError,
     "student.learning_rate: must be > 0"),
    ("config", "teacher.gamma above 1", lambda t: tiny(**{"teacher.gamma": 1.5}), ConfigError,
     "teacher.gamma: must be in [0.0, 1.0]"),
    ("config", "curriculum.epsilon above 1", lambda t: tiny(**{"curriculum.epsilon": 1.5}), ConfigError,
     "curriculum.epsilon: must be in [0.0, 1.0], got 1.5"),
    ("config", "curriculum.epsilon below 0", lambda t: tiny(**{"curriculum.epsilon": -0.1}), ConfigError,
     "curriculum.epsilon: must be in [0.0, 1.0], got -0.1"),
    ("config", "curriculum.epsilon NaN", lambda t: tiny(**{"curriculum.epsilon": math.nan}), ConfigError,
     "curriculum.epsilon: must be in [0.0, 1.0], got nan"),
    ("config", "student minibatches that do not divide rollout_steps x num_envs",
     lambda t: tiny(**{"student.num_minibatches": 7}), ConfigError,
     "student.num_minibatches: must divide the batch of num_steps * num_envs = 16 * 4 = 64, got 7"),
    ("config", "teacher minibatches that do not divide teacher_horizon x num_envs",
     lambda t: tiny(num_envs=3), ConfigError,
     "teacher.num_minibatches: must divide the batch of num_steps * num_envs = 2 * 3 = 6, got 4"),
    ("config", "a field PPOConfig checks, in a saved config",
     lambda t: gj.Config.from_dict({**NAV.to_dict(), "teacher": {**NAV.to_dict()["teacher"], "update_epochs": 0}}),
     ConfigError, "teacher.update_epochs: must be > 0"),
    ("config", "unknown field", lambda t: tiny(**{"vae.latent_size": 16}), ConfigError,
     "vae.latent_size: unknown field 'latent_size' of VAEConfig"),
    ("config", "unknown fields in a saved config", lambda t: gj.Config.from_dict({"env": "nav", "lr": 1e-3}),
     ConfigError, "config: unknown fields ['lr']"),
    ("config", "a section set to a value", lambda t: tiny(vae=16), ConfigError, "vae: is a section"),
    ("config", "a command-line value of the wrong type", lambda t: tiny(num_envs="many"), ConfigError,
     "num_envs: cannot read 'many' as int"),
    ("config", "experiment.run with seeds = 0", lambda t: experiment.run(NAV, t / "run", seeds=0), ConfigError,
     "seeds: must be > 0, got 0"),
    ("config", "experiment.run with a negative chunk", lambda t: experiment.run(NAV, t / "run", chunk=-1),
     ConfigError, "chunk: must be > 0, got -1"),
    ("config", "experiment.run with checkpoint_every = 0",
     lambda t: experiment.run(NAV, t / "run", checkpoint_every=0), ConfigError, "checkpoint_every: must be > 0, got 0"),
    ("config", "latent size that does not match a loaded VAE",
     lambda t: vae.load_vae(saved_vae(t), tiny(**{"vae.latent_dim": 16}).vae, domains.make_codec(NAV)), ConfigError,
     "vae.latent_dim: the VAE checkpoint at"),
    ("config", "latents of another size than vae.latent_dim",
     lambda t: vae.decode(*tiny_vae(), jnp.zeros((2, 16))), TaskError, "z: expected shape [n, 32] (vae.latent_dim)"),
    # maps
    ("tasks", "maps of the wrong shape", lambda t: barn.check_grids(np.zeros((3, 29, 30), np.uint8)), TaskError,
     "grids: expected shape [..., 30, 30], got (3, 29, 30)"),
    ("tasks", "float maps", lambda t: barn.check_grids(np.zeros((2, S, S), np.float32)), TaskError,
     "grids: dtype must be integer or bool"),
    ("tasks", "maps with NaN", lambda t: barn.check_grids(with_entry(np.zeros((2, S, S)), (1, 4, 5), np.nan)),
     TaskError, "grids: contain NaN (1 entries, first at (1, 4, 5))"),
    ("tasks", "map values other than 0 and 1", lambda t: barn.check_grids(with_entry(np.zeros((2, S, S), np.int32),
                                                                                     (0, 3, 7), 2)),
     TaskError, "grids: values must be 0 (free) or 1 (obstacle); 1 entries are not, the first np.int32(2) at (0, 3, 7)"),
    ("tasks", "negative map values", lambda t: barn.check_grids(np.full((1, S, S), -1, np.int8)), TaskError,
     "grids: values must be 0 (free) or 1 (obstacle)"),
    ("tasks", "ragged nested lists as maps", lambda t: barn.check_grids([[0, 1], [0]]), TaskError,
     "grids: cannot be read as an array"),
    ("tasks", "text as maps", lambda t: barn.check_grids(np.full((1, S, S), "x")), TaskError,
     "grids: dtype must be integer or bool"),
    ("tasks", "unsolvable maps where solvable ones are required",
     lambda t: barn.check_grids(unsolvable_grids(), require_solvable=True), TaskError,
     "grids: 1 of 3 maps have no path for a robot of radius 2 cells from column 0 to column 29: indices [1]"),
    # heightmaps
    ("tasks", "heightmaps of the wrong shape", lambda t: terrain.check_heightmaps(FLOOR[:-1], CEILING[:-1]),
     TaskError, "floor: shape must be (64, 32) or (n, 64, 32), got (63, 32)"),
    ("tasks", "floor and ceiling of different shapes",
     lambda t: terrain.check_heightmaps(FLOOR[None].repeat(2, 0), CEILING), TaskError,
     "floor and ceiling shapes differ: (2, 64, 32) vs (64, 32)"),
    ("tasks", "text heightmaps", lambda t: terrain.check_heightmaps(np.full((NX, NY), "x"), CEILING), TaskError,
     "floor: must be a numeric array"),
    ("tasks", "ragged heightmaps", lambda t: terrain.check_heightmaps([[0.0, 0.1], [0.0]], CEILING), TaskError,
     "floor: cannot be read as an array"),
    ("tasks", "an empty batch of heightmaps",
     lambda t: terrain.check_heightmaps(np.zeros((0, NX, NY)), np.zeros((0, NX, NY))), TaskError,
     "floor: holds no heightmaps"),
    ("tasks", "NaN floor height", lambda t: terrain.check_heightmaps(with_entry(FLOOR, (5, 6), np.nan), CEILING),
     TaskError, "floor: 1 non-finite values (NaN or inf), first at index (5, 6)"),
    ("tasks", "infinite ceiling height", lambda t: terrain.check_heightmaps(FLOOR, with_entry(CEILING, (0, 1), np.inf)),
     TaskError, "ceiling: 1 non-finite values (NaN or inf), first at index (0, 1)"),
    ("tasks", "floor outside terrain.floor_range", lambda t: terrain.check_heightmaps(FLOOR + 1.0, CEILING + 1.0),
     TaskError, "floor: heights must be in terrain.floor_range [0.0, 0.5] m"),
    ("tasks", "ceiling too low to pass", lambda t: terrain.check_heightmaps(FLOOR, with_entry(CEILING, (9, 3), 0.1)),
     TaskError, "below terrain.min_clearance 0.25 m"),
    # reference files
    ("tasks", "reference file missing", lambda t: reference.load_reference(t / "missing.npz"), TaskError,
     "reference file not found"),
    ("tasks", "reference file that is not an .npz", lambda t: reference.load_reference(not_an_npz(t)), TaskError,
     "garbage.npz: cannot be read as an .npz file: it is not a zip archive"),
    ("tasks", "reference file that is text", lambda t: reference.load_reference(not_an_npz(t, b"grids = 0\n")),
     TaskError, "garbage.npz: cannot be read as an .npz file: it is not a zip archive"),
    ("tasks", "an empty reference file", lambda t: reference.load_reference(not_an_npz(t, b"")), TaskError,
     "garbage.npz: cannot be read as an .npz file: the file is empty (0 bytes)"),
    ("tasks", "reference .npz without 'grids'", lambda t: reference.load_reference(npz(t, maps=np.zeros((2, S, S)))),
     TaskError, "missing key 'grids'"),
    ("tasks", "reference .npz with 'paths' but no 'path_lengths'",
     lambda t: reference.load_reference(npz(t, grids=nav_reference().grid, paths=nav_reference().path)), TaskError,
     "'paths' and 'path_lengths' go together"),
    ("tasks", "terrain .npz without 'ceiling'",
     lambda t: reference.load_terrain_reference(npz(t, floor=FLOOR[None])), TaskError, "missing key(s) ['ceiling']"),
    ("tasks", "reference .npz with no maps", lambda t: reference.load_reference(npz(t, grids=np.zeros((0, S, S),
                                                                                                     np.uint8))),
     TaskError, "'grids' holds no maps"),
    ("tasks", "reference .npz with an unsolvable map",
     lambda t: reference.load_reference(npz(t, grids=unsolvable_grids())), TaskError,
     "1 of 3 maps have no path for a robot of radius 2 cells"),
    ("tasks", "terrain .npz with NaN heights",
     lambda t: reference.load_terrain_reference(npz(t, floor=with_entry(FLOOR[None], (0, 2, 2), np.nan),
                                                    ceiling=CEILING[None])),
     TaskError, "floor: 1 non-finite values"),
    # reference sets in memory (make_train's `reference`)
    ("tasks", "an empty reference set", lambda t: domains.check_reference(NAV, nav_reference(0)), TaskError,
     "reference: holds no tasks"),
    ("tasks", "an unsolvable reference set",
     lambda t: domains.check_reference(NAV, nav_reference(grid=unsolvable_grids())), TaskError,
     "reference: grids: 1 of 3 maps have no path"),
    ("tasks", "a reference set that is not a task batch", lambda t: domains.check_reference(NAV, np.zeros((3, S, S))),
     TaskError, "reference: expected a NavTask batch for env 'nav', got ndarray"),
    ("tasks", "terrain tasks as the nav reference set", lambda t: domains.check_reference(NAV, terrain_reference()),
     TaskError, "reference: expected a NavTask batch for env 'nav', got TerrainTask"),
    ("tasks", "one map instead of a batch",
     lambda t: domains.check_reference(NAV, nav_reference(1, grid=nav_reference(1).grid[0])), TaskError,
     "reference.grid: expected shape [n, H, W]"),
    ("tasks", "reference starts with NaN",
     lambda t: domains.check_reference(NAV, nav_reference(start=with_entry(nav_reference().start, (1, 0), np.nan))),
     TaskError, "reference.start: must be finite numbers, got dtype float32 with 1 non-finite values"),
    ("tasks", "reference goals of the wrong shape",
     lambda t: domains.check_reference(NAV, nav_reference(goal=np.zeros((3, 3), np.float32))), TaskError,
     "reference.goal: expected shape [3, 2], got [3, 3]"),
    ("tasks", "reference path_length of 0",
     lambda t: domains.check_reference(NAV, nav_reference(path_length=np.array([30, 0, 30], np.int32))), TaskError,
     "reference.path_length: must be in [1, 128], got 0 at index 1"),
    ("tasks", "terrain reference set with a NaN floor",
     lambda t: domains.check_reference(QUAD, terrain_reference(floor=with_entry(terrain_reference().floor,
                                                                                  (1, 3, 4), np.nan))),
     TaskError, "reference: floor: 1 non-finite values (NaN or inf), first at index (1, 3, 4)"),
    # envs and policies: API misuse
    ("envs", "a batch of tasks to the nav env's reset",
     lambda t: nav_env().reset(jax.random.key(0), nav_reference(2)), TaskError,
     "task.grid: expected shape (30, 30), got (2, 30, 30) (reset takes one task; vmap it over a batch)"),
    ("envs", "a batch of tasks to the quadruped's reset",
     lambda t: quad_env().reset(jax.random.key(0), terrain_reference(2)), TaskError,
     f"task.floor: expected shape ({NX}, {NY}), got (2, {NX}, {NY}) (reset takes one task; vmap it over a batch)"),
    ("envs", "a navigation task to the quadruped's reset",
     lambda t: quad_env().reset(jax.random.key(0), one_task(nav_reference())), TaskError,
     "task: has no field 'floor'; expected a gacl_jax.tasks.terrain.TerrainTask, got NavTask"),
    ("envs", "a quadruped task to the nav env's reset",
     lambda t: nav_env().reset(jax.random.key(0), one_task(terrain_reference())), TaskError,
     "task: has no field 'grid'; expected a gacl_jax.tasks.barn.NavTask, got TerrainTask"),
    ("envs", "a batch of nav states with one env's action",
     lambda t: nav_env().step(env_state(nav_env(), (4,)), np.zeros(2)), ValueError,
     "step: the state is a batch [4] of envs"),
    ("envs", "a batch of quadruped states with one env's action",
     lambda t: quad_env().step(env_state(quad_env(), (4,)), np.zeros(12)), ValueError,
     "step: the state is a batch [4] of envs"),
    ("envs", "an action of the wrong shape", lambda t: quad_env().step(env_state(quad_env()), np.zeros(11)),
     ValueError, "step: action must have shape (12,) per env (vmap step over a batch), got (11,)"),
    ("envs", "observations of the wrong size to a loaded policy",
     lambda t: gj.load_policy(policy_folder(t))(np.zeros((729, 1), np.float32)), ValueError,
     f"policy: obs must have shape [..., {nav_env().observation_size}] (the nav env's observation), got [729, 1]"),
    # checkpoints
    ("checkpoints", "a missing checkpoint folder", lambda t: checkpoint.restore(t / "nope", ck_state()),
     CheckpointError, "does not exist"),
    ("checkpoints", "a folder without a complete checkpoint",
     lambda t: checkpoint.restore(empty_folder(t), ck_state()),
     CheckpointError, "holds no complete checkpoint"),
    ("checkpoints", "a step the folder does not have", lambda t: checkpoint.restore(saved(t), ck_state(), step=5),
     CheckpointError, "has no step 5; it has [1]"),
    ("checkpoints", "truncated data files", lambda t: checkpoint.restore(damaged(t, "truncate"), ck_state()),
     CheckpointError, "does not match its checksum"),
    ("checkpoints", "data files overwritten with garbage", lambda t: checkpoint.restore(damaged(t, "garbage"),
                                                                                         ck_state()),
     CheckpointError, "does not match its checksum"),
    ("checkpoints", "garbage of the same size inside a data file",
     lambda t: checkpoint.restore(damaged(t, "same-size garbage"), ck_state()), CheckpointError,
     "step 1 is damaged: state/ocdbt.process_0/d/"),
    ("checkpoints", "one flipped bit in a data file",
     lambda t: checkpoint.restore(damaged(t, "one flipped bit"), ck_state()), CheckpointError,
     "does not match its checksum"),
    ("checkpoints", "corrupted JSON metadata", lambda t: checkpoint.restore(damaged(t, "metadata"), ck_state()),
     CheckpointError, "step 1 is damaged: meta/metadata does not match its checksum"),
    ("checkpoints", "the arrays' folder deleted", lambda t: checkpoint.restore(damaged(t, "no state"), ck_state()),
     CheckpointError, "step 1 is damaged: state/_METADATA is missing"),
    ("checkpoints", "a save killed before its checksums", lambda t: checkpoint.verify(damaged(t, "no checksums"), 1),
     CheckpointError, "has no checksums.sha256: its save did not finish"),
    ("checkpoints", "no checkpoint that passes its checksums",
     lambda t: checkpoint.newest_good(damaged(t, "one flipped bit")), CheckpointError,
     "passes its checksums: checkpoint"),
    ("checkpoints", "a checkpoint of another config: other shapes",
     lambda t: checkpoint.restore(saved(t), ck_state(n=5)), CheckpointError,
     "['w'] is float32[3, 4], expected float32[5, 4] (a checkpoint of another config?)"),
    ("checkpoints", "a checkpoint of another config: other dtypes",
     lambda t: checkpoint.restore(saved(t), ck_state(dtype=jnp.int32)), CheckpointError,
     "['w'] is float32[3, 4], expected int32[3, 4]"),
    ("checkpoints", "a checkpoint of another config: other structure",
     lambda t: checkpoint.restore(saved(t), {"w": ck_state()["w"], "opt": jnp.zeros(2)}), CheckpointError,
     "cannot be restored"),
    ("checkpoints", "saving a step at or below the newest (a folder of another run)",
     lambda t: checkpoint.save(saved(t, steps=(1, 4)), 2, ck_state()), CheckpointError,
     "already holds step 4; cannot save step 2"),
    ("checkpoints", "resuming a folder that is not a run", lambda t: experiment.resume(run_folder_without_config(t)),
     NoRunFolderError, "not a gacl-jax run folder"),
    ("checkpoints", "resuming a folder that does not exist", lambda t: experiment.resume(t / "nothing"),
     NoRunFolderError, "nothing/config.json not found: not a gacl-jax run folder"),
    ("checkpoints", "a policy from a folder that is not a run", lambda t: gj.load_policy(t / "nothing"),
     NoRunFolderError, "not a gacl-jax run folder"),
    # run folders: each refused before anything is trained or written
    ("run folders", "training into a folder of the user's own files",
     lambda t: experiment.run(NAV, user_folder(t)), RunFolderExistsError,
     "is not empty and not a run folder (it holds config.json, metrics.csv): train into a new or empty folder"),
    ("run folders", "training into a folder that holds a run", lambda t: experiment.run(NAV, run_folder(t)),
     RunFolderExistsError, "already holds a run: continue it with resume"),
    ("run folders", "config.json without num_outer_steps",
     lambda t: experiment.resume(run_folder(t, without("config.num_outer_steps"))), RunFolderError,
     "config.json: config.num_outer_steps missing (a saved config is complete; nothing takes a default)"),
    ("run folders", "config.json without a field of a section",
     lambda t: experiment.resume(run_folder(t, without("config.vae.steps"))), RunFolderError,
     "config.json: config.vae.steps missing"),
    ("run folders", "config.json with an empty config",
     lambda t: experiment.resume(run_folder(t, lambda r: r.update(config={}))), RunFolderError,
     "config.json: config.env, config.method, config.num_envs"),
    ("run folders", "config.json without seeds", lambda t: experiment.resume(run_folder(t, without("seeds"))),
     RunFolderError, "config.json: field 'seeds' is missing"),
    ("run folders", "config.json with seeds = 0",
     lambda t: experiment.resume(run_folder(t, lambda r: r.update(seeds=0))), RunFolderError,
     "config.json: seeds: must be >= 1, got 0"),
    ("run folders", "config.json with a value the config refuses",
     lambda t: experiment.resume(run_folder(t, lambda r: r["config"].update(num_envs=0))), RunFolderError,
     "config.json: num_envs: must be > 0"),
    ("run folders", "truncated config.json", lambda t: experiment.resume(run_folder(t, text=lambda x: x[:50])),
     RunFolderError, "config.json: not valid JSON"),
    ("run folders", "a policy of a folder with a truncated config.json",
     lambda t: gj.load_policy(run_folder(t, text=lambda x: x[:50])), RunFolderError, "config.json: not valid JSON"),
    ("run folders", "the run folder's copy of the reference set replaced",
     lambda t: experiment.resume(replaced_reference(t)), RunFolderError,
     "the reference set differs from the one the run started with"),
    ("run folders", "a run given its reference set in memory, resumed without it",
     lambda t: experiment.resume(run_folder(t, lambda r: r.update(reference="<in memory>", reference_sha256="0" * 64))),
     RunFolderError, "was given its reference set in memory (<in memory>) and holds no reference.npz"),
    ("run folders", "a reference set given to the resume of a run without one",
     lambda t: experiment.resume(run_folder(t), reference=nav_reference()), RunFolderError,
     "the run trains on the generated reference set; resume it without one"),
    # command line: run.py refuses before a run folder is touched
    ("command line", "--resume with --set", lambda t: run_cli("--resume", str(t), "--set", "num_outer_steps=9"),
     SystemExit, "--resume continues the run as its config.json describes; --set applies to a new run"),
    ("command line", "--resume with --seeds and --env",
     lambda t: run_cli("--resume", str(t), "--seeds", "1", "--env", "nav"), SystemExit,
     "--env, --seeds apply to a new run"),
    ("command line", "--resume with --method, --reference or --out",
     lambda t: run_cli("--resume", str(t), "--method", "base", "--reference", "x.npz", "--out", str(t)), SystemExit,
     "--method, --reference, --out apply to a new run"),
    ("command line", "--out on a folder of the user's own files",
     lambda t: run_cli("--preset", "tiny", "--out", str(user_folder(t))), SystemExit,
     "/mine is not empty and not a run folder"),
    ("command line", "--resume of a folder with a truncated config.json",
     lambda t: run_cli("--resume", str(run_folder(t, text=lambda x: x[:50]))), SystemExit,
     "/run/config.json: not valid JSON"),
]


NEEDS_A_VAE = ("latent size that does not match a loaded VAE", "latents of another size than vae.latent_dim")


@pytest.mark.parametrize("group, description, call, error, message", TABLE, ids=[row[1] for row in TABLE])
def test_bad_input_is_a_clear_error(tmp_path, group, description, call, error, message):
    with pytest.raises(error) as info:
        call(tmp_path)
    assert type(info.value) is error, f"{description}: got {type(info.value).__name__}: {info.value}"
    assert message in str(info.value), f"{description}: {message!r} not in {str(info.value)!r}"
    assert "\n" not in str(info.value), f"{description}: not one line"


def test_config_errors_come_before_any_tracing(tmp_path):
    """No config row traces (let alone compiles) anything before it raises."""
    traced = []

    def listener(event, duration, **kwargs):
        if event.startswith("/jax/core/compile"):
            traced.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        for group, description, call, error, _ in TABLE:
            if group == "config" and description not in NEEDS_A_VAE:
                with pytest.raises(ConfigError):
                    call(tmp_path)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert traced == []


def test_valid_inputs_pass(tmp_path):
    """The valid inputs the rows start from are accepted (so every row fails for its one change)."""
    tasks = nav_reference()
    assert domains.check_reference(NAV, tasks) is tasks
    tasks = terrain_reference()
    assert domains.check_reference(QUAD, tasks) is tasks
    floor, ceiling = terrain.check_heightmaps(FLOOR, CEILING)
    np.testing.assert_array_equal(ceiling - floor, np.float32(TC.free_gap))
    np.testing.assert_array_equal(barn.check_grids(nav_reference().grid, require_solvable=True), nav_reference().grid)
    state, meta = checkpoint.restore(saved(tmp_path), ck_state())
    assert meta == {"step": 1}
    np.testing.assert_array_equal(state["w"], ck_state()["w"])


# ---- the doc --------------------------------------------------------------------------------


def render_doc() -> str:
    def cell(text):
        return str(text).replace("|", "\\|")

    lines = ["# Bad input: what the library raises", "",
             "Generated from `TABLE` in tests/test_bad_input.py (`python tests/test_bad_input.py`), where each row",
             "is also a test. Every error is raised outside jit, naming the field or the problem; config errors",
             "before anything is traced. `ConfigError` and `TaskError` are `gacl_jax.ConfigError` /",
             "`gacl_jax.TaskError` (both `ValueError`s), `CheckpointError` is `gacl_jax.checkpoint.CheckpointError`,",
             "`RunFolderError` is `gacl_jax.experiment.RunFolderError` (a `ValueError`; `NoRunFolderError`, for a",
             "folder without config.json, is one and a `FileNotFoundError` too); all are `gacl_jax.GaclError`s,",
             "which the command-line scripts print as one line (`gacl_jax.cli`).",
             "Reference sets given in memory are checked by `gacl_jax.domains.check_reference(cfg, tasks)`.",
             "Faults during a run (kills, damaged checkpoints, failed saves, a folder in use, NaN/inf) are in",
             "docs/faults.md.", ""]
    for group in dict.fromkeys(row[0] for row in TABLE):
        lines += [f"## {group.capitalize()}", "", "| Input | Error | Message contains |", "|---|---|---|"]
        lines += [f"| {cell(d)} | `{e.__name__}` | `{cell(m)}` |" for g, d, _, e, m in TABLE if g == group]
        lines.append("")
    return "\n".join(lines)


def test_doc_matches_the_table():
    assert DOC.exists() and DOC.read_text() == render_doc(), \
        "docs/bad_input.md is out of date: run `python tests/test_bad_input.py`"


# ---- properties ------------------------------------------------------------------------------


def leaf_fields(obj, prefix=""):
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from leaf_fields(value, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name


ODD_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**9, 10**9),
                       st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4),
                       st.lists(st.integers(-2, 64), max_size=3), st.lists(st.floats(-2.0, 2.0), max_size=3))


@settings(max_examples=150, deadline=None)
@given(field=st.sampled_from(sorted(leaf_fields(NAV))), value=ODD_VALUES)
def test_any_value_for_any_field_is_accepted_or_a_config_error_naming_it(field, value):
    """Config.override with an arbitrary value: a Config, or a ConfigError whose message names the
    field; never another exception (TypeError, AttributeError, ...)."""
    try:
        cfg = NAV.override({field: value})
    except ConfigError as e:
        assert field in str(e), f"{field}={value!r}: {e}"
        return
    assert gj.Config.from_dict(json.loads(cfg.to_json())).to_json() == cfg.to_json(), "does not survive resume"


@settings(max_examples=40, deadline=None)
@given(epsilon=st.floats(allow_nan=True, allow_infinity=True))
def test_epsilon_is_accepted_exactly_in_the_unit_interval(epsilon):
    inside = 0.0 <= epsilon <= 1.0
    try:
        cfg = tiny(**{"curriculum.epsilon": epsilon})
    except ConfigError as e:
        assert not inside and str(e).startswith("curriculum.epsilon: must be in [0.0, 1.0]")
    else:
        assert inside and cfg.curriculum.epsilon == epsilon


@settings(max_examples=40, deadline=None)
@given(envs=st.integers(1, 12), steps=st.integers(1, 12), horizon=st.integers(1, 6),
       student_mb=st.integers(1, 16), teacher_mb=st.integers(1, 16))
def test_minibatches_must_divide_their_batch(envs, steps, horizon, student_mb, teacher_mb):
    """A Config is built iff both agents' minibatch counts divide their batches; the error names
    the first that does not."""
    def build():
        return gj.Config(num_envs=envs, rollout_steps=steps, curriculum=CurriculumConfig(teacher_horizon=horizon),
                         student=PPOConfig(num_minibatches=student_mb), teacher=PPOConfig(num_minibatches=teacher_mb))

    student_ok, teacher_ok = (steps * envs) % student_mb == 0, (horizon * envs) % teacher_mb == 0
    if student_ok and teacher_ok:
        build()
        return
    with pytest.raises(ConfigError, match="^student" if not student_ok else "^teacher"):
        build()


@settings(max_examples=40, deadline=None)
@given(shape=hnp.array_shapes(min_dims=1, max_dims=4, min_side=0, max_side=31))
def test_grids_of_any_other_shape_are_refused(shape):
    if len(shape) >= 2 and shape[-2:] == (S, S):
        shape = shape[:-1] + (S - 1,)
    with pytest.raises(TaskError, match=r"grids: expected shape \[\.\.\., 30, 30\]"):
        barn.check_grids(np.zeros(shape, np.uint8))


@settings(max_examples=40, deadline=None)
@given(grids=hnp.arrays(st.sampled_from([np.int8, np.int32, np.int64]), st.tuples(st.integers(1, 3),
                        st.just(S), st.just(S)), elements=st.integers(-3, 3)))
def test_grid_values_other_than_0_and_1_are_named(grids):
    """Integer grids pass iff every value is 0 or 1 (then as uint8, unchanged); otherwise the error
    counts the bad values and names the first one's index (NumPy order)."""
    bad = (grids != 0) & (grids != 1)
    if not bad.any():
        out = barn.check_grids(grids)
        assert out.dtype == np.uint8
        np.testing.assert_array_equal(out, grids)
        return
    first = tuple(int(i) for i in np.argwhere(bad)[0])
    with pytest.raises(TaskError, match=rf"{int(bad.sum())} entries are not, the first .* at {re_tuple(first)}"):
        barn.check_grids(grids)


@settings(max_examples=40, deadline=None)
@given(grids=hnp.arrays(st.sampled_from([np.float16, np.float32, np.float64]), st.tuples(st.integers(1, 2),
                        st.just(S), st.just(S)), elements=st.sampled_from([0.0, 1.0, np.nan, np.inf])))
def test_float_grids_are_refused_and_nan_is_named(grids):
    message = "contain NaN" if np.isnan(grids).any() else "dtype must be integer or bool"
    with pytest.raises(TaskError, match=message):
        barn.check_grids(grids)


def re_tuple(t):
    return r"\(" + ", ".join(map(str, t)) + (",)" if len(t) == 1 else r"\)")


HEIGHTS = hnp.arrays(np.float32, (NX, NY), elements=st.floats(0.0, 0.5, width=32))


@settings(max_examples=40, deadline=None)
@given(floor=HEIGHTS, which=st.sampled_from(["floor", "ceiling"]), i=st.integers(0, NX - 1), j=st.integers(0, NY - 1),
       bad=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_one_non_finite_height_is_found(floor, which, i, j, bad):
    """Valid maps pass unchanged; one NaN/inf anywhere is named with its array and index."""
    ceiling = floor + np.float32(TC.free_gap)
    f, c = terrain.check_heightmaps(floor, ceiling)
    np.testing.assert_array_equal(f, floor)
    np.testing.assert_array_equal(c, ceiling)
    arrays = {"floor": floor, "ceiling": ceiling}
    arrays[which] = with_entry(arrays[which], (i, j), bad)
    with pytest.raises(TaskError, match=rf"^{which}: 1 non-finite values \(NaN or inf\), first at index \({i}, {j}\)"):
        terrain.check_heightmaps(arrays["floor"], arrays["ceiling"])


@settings(max_examples=40, deadline=None)
@given(floor=HEIGHTS, i=st.integers(0, NX - 1), j=st.integers(0, NY - 1), gap=st.floats(-1.0, 0.24))
def test_a_gap_below_min_clearance_is_found_where_it_is(floor, i, j, gap):
    ceiling = with_entry(floor + np.float32(TC.free_gap), (i, j), floor[i, j] + np.float32(gap))
    with pytest.raises(TaskError, match=rf"^ceiling: gap ceiling - floor is .* m at index \({i}, {j}\)"):
        terrain.check_heightmaps(floor, ceiling)


@settings(max_examples=30, deadline=None)
@given(floor=HEIGHTS, i=st.integers(0, NX - 1), j=st.integers(0, NY - 1),
       height=st.floats(-10.0, -1e-3) | st.floats(0.5 + 1e-3, 10.0))
def test_a_floor_outside_its_range_is_refused(floor, i, j, height):
    floor = with_entry(floor, (i, j), height)
    with pytest.raises(TaskError, match=r"^floor: heights must be in terrain.floor_range"):
        terrain.check_heightmaps(floor, floor + np.float32(TC.free_gap))


if __name__ == "__main__":
    DOC.parent.mkdir(exist_ok=True)
    DOC.write_text(render_doc())
    print(f"wrote {DOC}")


def test_vae_params_of_another_latent_size_are_refused_before_compiling():
    from gacl_jax.tasks import vae

    cfg = gj.Config.preset("nav", "tiny", method="gacl")
    codec = domains.make_codec(cfg)
    other = vae.init_params(cfg.override({"vae.latent_dim": 16}).vae, codec, jax.random.key(0))
    with pytest.raises(gj.ConfigError, match=r"vae\.latent_dim.*size 16.*latent_dim=32"):
        gj.make_train(cfg, vae_params=other)
    wider = vae.init_params(cfg.override({"vae.hidden": 64}).vae, codec, jax.random.key(0))
    with pytest.raises(gj.ConfigError, match=r"vae\.widths"):
        gj.make_train(cfg, vae_params=wider)


def test_command_line_overrides_parse_or_name_the_bad_item():
    from gacl_jax.config import parse_overrides

    assert parse_overrides([" nav.collision = scene", "num_envs=64", "vae.beta=0.1=x"]) == {
        "nav.collision": "scene", "num_envs": "64", "vae.beta": "0.1=x"}
    cfg = gj.Config.preset("nav", "tiny", **parse_overrides(["num_envs=8", "nav.collision=scene"]))
    assert (cfg.num_envs, cfg.nav.collision) == (8, "scene")
    with pytest.raises(gj.ConfigError, match="FIELD=VALUE, got 'num_envs'"):
        parse_overrides(["num_envs"])


# ---- the command lines -----------------------------------------------------------------------
# Every script's main(argv) is called in-process: the errors come before anything compiles.

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = [("experiments", name) for name in ("run", "evaluate", "reproduce")] + \
          [("benchmarks", p.stem) for p in sorted((ROOT / "benchmarks").glob("*.py"))]


@pytest.mark.parametrize("folder, name", SCRIPTS, ids=[f"{f}/{n}" for f, n in SCRIPTS])
def test_every_script_main_goes_through_the_shared_entry_point(folder, name):
    assert "\n@cli.entry_point\ndef main(" in (ROOT / folder / f"{name}.py").read_text()


def npz_without_grids(tmp):
    return npz(tmp, maps=np.zeros((2, S, S), np.uint8))


CLI_ERRORS = [
    ("run", lambda t: ["--preset", "tiny", "--reference", str(not_an_npz(t)), "--out", str(t / "run")],
     "run.py: TaskError: {t}/garbage.npz: cannot be read as an .npz file: it is not a zip archive"),
    ("run", lambda t: ["--preset", "tiny", "--reference", str(npz_without_grids(t)), "--out", str(t / "run")],
     "run.py: TaskError: {t}/reference.npz: missing key 'grids'"),
    ("run", lambda t: ["--resume", str(t / "run")], "run.py: NoRunFolderError: {t}/run/config.json not found"),
    ("run", lambda t: ["--preset", "tiny", "--set", "num_envs=-3", "--out", str(t / "run")],
     "run.py: ConfigError: num_envs: must be > 0, got -3"),
    ("reproduce", lambda t: ["--set", "num_envs=-3", "--out", str(t / "run")],
     "reproduce.py: ConfigError: num_envs: must be > 0, got -3"),
    ("reproduce", lambda t: ["--envs", "nav", "--methods", "base", "gacl", "--set", "vae.latent_dim=0", "--out",
                             str(t / "run")], "reproduce.py: ConfigError: vae.latent_dim: must be > 0"),
    ("evaluate", lambda t: ["--env", "nav", "--maps", str(not_an_npz(t, b""))],
     "evaluate.py: TaskError: {t}/garbage.npz: cannot be read as an .npz file: the file is empty (0 bytes)"),
]


@pytest.mark.parametrize("script, argv, message", CLI_ERRORS, ids=[f"{s}: {m.split(': ', 2)[-1][:40]}"
                                                                   for s, _, m in CLI_ERRORS])
def test_library_errors_end_a_script_in_one_line(tmp_path, script, argv, message):
    """A gacl_jax.GaclError becomes SystemExit(one line): Python prints that line to stderr, no
    traceback, exit status 1; nothing is written."""
    import scripts

    with pytest.raises(SystemExit) as info:
        scripts.load(script).main(argv(tmp_path))
    assert isinstance(info.value.code, str) and "\n" not in info.value.code
    assert info.value.code.startswith(message.format(t=tmp_path)), info.value.code
    assert not (tmp_path / "run").exists()


def test_other_exceptions_keep_their_traceback():
    from gacl_jax import cli

    def main(argv=None):
        raise ZeroDivisionError("a bug")

    with pytest.raises(ZeroDivisionError):
        cli.entry_point(main)([])


BAD_COUNTS = [("run", "--seeds", "0"), ("run", "--seeds", "-2"), ("run", "--chunk", "-1"),
              ("run", "--checkpoint-every", "0"), ("run", "--eval-tasks", "0"), ("run", "--devices", "0"),
              ("run", "--seeds", "two"), ("reproduce", "--seeds", "0"), ("reproduce", "--eval-tasks", "-5"),
              ("evaluate", "--tasks", "0")]


@pytest.mark.parametrize("script, flag, value", BAD_COUNTS, ids=[f"{s} {f} {v}" for s, f, v in BAD_COUNTS])
def test_command_line_counts_are_checked_while_parsing(tmp_path, capsys, script, flag, value):
    """argparse refuses them, naming the flag (exit status 2), before a run folder is made."""
    import scripts

    argv = [flag, value, "--out", str(tmp_path / "run")] if script != "evaluate" else [flag, value]
    with pytest.raises(SystemExit) as info:
        scripts.load(script).main(argv)
    assert info.value.code == 2
    shown = value if value.lstrip("-").isdigit() else repr(value)
    assert f"argument {flag}: must be an integer > 0, got {shown}" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_evaluate_checks_its_output_folders_first(tmp_path, capsys):
    import scripts

    for flag in ("--json", "--csv", "--html"):
        with pytest.raises(SystemExit) as info:
            scripts.load("evaluate").main(["--env", "nav", "--controllers", flag, str(tmp_path / "missing" / "out")])
        assert info.value.code == 2
        assert f"{flag} {tmp_path}/missing/out: the folder {tmp_path}/missing does not exist" in capsys.readouterr().err


def test_run_chooses_its_default_preset_by_backend(tmp_path, capsys):
    import scripts

    run = scripts.load("run")
    assert (run.default_preset("cpu"), run.default_preset("gpu"), run.default_preset("tpu")) == \
        ("quick", "session", "session")
    with pytest.raises(SystemExit, match="num_envs: must be > 0"):  # stops right after the choice
        run.main(["--set", "num_envs=-3", "--out", str(tmp_path / "run")])
    assert "preset quick: chosen for the cpu backend (quick on a CPU, session on a GPU or TPU); --preset overrides" \
        in capsys.readouterr().out
    assert run.parse_args(["--preset", "quick"]).preset == "quick"


def test_no_warp_noise_on_start():
    """MJX's probe for its optional warp backend prints nothing (run.py --help imports the library)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(ROOT / "experiments" / "run.py"), "--help"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "warp" not in done.stdout + done.stderr and done.stdout.startswith("usage: run.py")
