"""Faults during a run lose nothing: NaN/inf is caught at the chunk boundary and named, a failed
save leaves the previous checkpoint, a run killed with SIGKILL resumes to the very parameters of
a run never killed, and the same seed gives bit-identical parameters.

NaN is injected without test hooks in the library: NaN parameters in a checkpoint that a run
resumes from, or a huge learning rate that makes an update overflow. The kill and determinism
tests run the driver below in subprocesses (slow).
"""
import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

import gacl_jax as gj
from gacl_jax import checkpoint, experiment

CKPT = experiment.CHECKPOINT_DIR


def read_rows(out):
    return experiment.read_metrics(pathlib.Path(out) / experiment.METRICS_FILE)


def assert_same_tree(a, b, what):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b), what
    for i, (x, y) in enumerate(zip(la, lb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"{what}: leaf {i}")


def finite(tree) -> bool:
    return all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


# ---- atomic checkpoints ---------------------------------------------------------------------


def small_state(value):
    return {"w": np.full((3, 4), value, np.float32), "count": np.int32(value)}


def test_a_failed_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    """The JSON writer dies half-way through step 2 (after writing part of its file): the save
    raises CheckpointError, step 1 is still the newest and restores exactly, and once the fault
    is gone step 2 saves over the leftover temporary folder."""
    checkpoint.save(tmp_path, 1, small_state(1.0), {"step": 1})
    original = ocp.JsonCheckpointHandler.async_save

    async def dies_mid_write(self, directory, *args, **kwargs):
        directory.mkdir(parents=True, exist_ok=True)
        (directory / "metadata").write_text('{"step": ')
        raise OSError("no space left on device (injected)")

    monkeypatch.setattr(ocp.JsonCheckpointHandler, "async_save", dies_mid_write)
    with pytest.raises(checkpoint.CheckpointError, match=r"saving checkpoint step 2 .* failed \(OSError: no space"):
        checkpoint.save(tmp_path, 2, small_state(2.0), {"step": 2})
    assert checkpoint.steps(tmp_path) == [1]
    state, meta = checkpoint.restore(tmp_path, small_state(0.0))
    assert meta == {"step": 1}
    assert_same_tree(state, small_state(1.0), "step 1 after the failed save")

    monkeypatch.setattr(ocp.JsonCheckpointHandler, "async_save", original)
    checkpoint.save(tmp_path, 2, small_state(2.0), {"step": 2})
    assert checkpoint.steps(tmp_path) == [1, 2]
    state, meta = checkpoint.restore(tmp_path, small_state(0.0))
    assert meta == {"step": 2} and int(state["count"]) == 2


def test_steps_only_grow(tmp_path):
    """Saving at or below the newest step is refused (orbax alone skips it silently, so a fresh run
    in an old run's folder would keep the old checkpoints and resume from them)."""
    checkpoint.save(tmp_path, 3, small_state(3.0))
    for step in (1, 3):
        with pytest.raises(checkpoint.CheckpointError, match=f"already holds step 3; cannot save step {step}"):
            checkpoint.save(tmp_path, step, small_state(9.0))
    state, _ = checkpoint.restore(tmp_path, small_state(0.0))
    assert_same_tree(state, small_state(3.0), "step 3")


# ---- NaN / inf --------------------------------------------------------------------------------


def flagged_metrics(runs, steps, flags):
    """Metrics of one chunk as the scan returns them ([runs, steps]); `flags` maps
    (agent, run) -> first step at which that agent's flag is set."""
    metrics = {f"{a}/nonfinite": np.zeros((runs, steps), np.float32) for a in ("student", "antagonist", "teacher")}
    for (agent, run), step in flags.items():
        metrics[f"{agent}/nonfinite"][run, step:] = 1.0
    carried = np.maximum.accumulate(np.max(np.stack(list(metrics.values())), axis=0), axis=1)
    return {**metrics, "nonfinite": carried, "regret": np.zeros((runs, steps))}


@pytest.mark.parametrize("runs, flags, agents, step, in_runs", [
    (1, {("teacher", 0): 2}, "teacher", 13, ""),
    # NaN spreads: the antagonist went first, the student and teacher followed; only the first counts
    (1, {("antagonist", 0): 1, ("student", 0): 2, ("teacher", 0): 3}, "antagonist", 12, ""),
    (1, {("student", 0): 0, ("antagonist", 0): 0}, "antagonist and student", 11, ""),
    (3, {("student", 2): 1, ("teacher", 0): 3}, "student", 12, " in run(s) [2] of 3"),
    (3, {("student", 2): 1, ("teacher", 1): 1}, "student and teacher", 12, " in run(s) [1, 2] of 3"),
])
def test_nonfinite_message_names_the_first_agent_step_and_run(tmp_path, runs, flags, agents, step, in_runs):
    """After a chunk that started at outer step 10: the message names the agents flagged at the
    first bad step (numbered as in metrics.csv), the runs, and the newest (last good) checkpoint."""
    metrics = flagged_metrics(runs, 4, flags)
    with pytest.raises(experiment.NonFiniteError) as info:
        experiment._raise_nonfinite(metrics, 10, tmp_path)
    expected = (f"non-finite loss, gradient or parameters in {agents} at outer step {step}{in_runs}; "
                "no checkpoint was written before it")
    assert str(info.value) == expected
    checkpoint.save(tmp_path / CKPT, 10, small_state(1.0))
    with pytest.raises(experiment.NonFiniteError, match=rf"the newest checkpoint, step 10, is from before it: .*{CKPT}$"):
        experiment._raise_nonfinite(metrics, 10, tmp_path)


# test_experiments.py's Base RL config: the same compiled program (persistent cache), so this
# module adds no compile of its own to the default suite.
BASE = gj.Config.preset("nav", "tiny", method="base", num_outer_steps=4)


def test_nan_parameters_stop_the_run_naming_the_student_and_the_step(tmp_path):
    """A run resumed from a state whose student parameters are NaN (a checkpoint written as a
    diverged update would leave it) stops at the end of its first chunk: NonFiniteError names
    the student and outer step 2, nothing is checkpointed for the bad chunk, metrics.csv flags
    that step, and the good run it was copied from still restores finite parameters."""
    good = tmp_path / "good"
    state = experiment.run(BASE, good, chunk=1, checkpoint_every=1, progress=False, tensorboard=False,
                           stop_after_chunks=1)["state"]
    _, meta = checkpoint.restore(good / CKPT, state)
    nan_params = jax.tree.map(lambda p: np.full_like(p, np.nan), state.student.params)
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(good / experiment.CONFIG_FILE, bad / experiment.CONFIG_FILE)
    checkpoint.save(bad / CKPT, 1, state.replace(student=state.student.replace(params=nan_params)), meta)

    with pytest.raises(experiment.NonFiniteError, match=r"in student at outer step 2; the newest checkpoint, step 1, "
                                                        r"is from before it"):
        experiment.resume(bad, progress=False, tensorboard=False)
    assert checkpoint.steps(bad / CKPT) == [1] and checkpoint.steps(bad / experiment.POLICY_DIR) == []
    rows = read_rows(bad)
    np.testing.assert_array_equal(rows["step"], [2])
    assert rows["student/nonfinite"][0] == 1.0 and rows["nonfinite"][0] == 1.0
    restored, _ = checkpoint.restore(good / CKPT, state)
    assert finite(restored.student.params)


@pytest.mark.slow
def test_a_diverging_teacher_is_named_and_the_last_good_checkpoint_restores(tmp_path):
    """GACL with a teacher learning rate of 1e30: the teacher's first update (outer step 2, H_T =
    2) overflows. The run stops naming the teacher alone at step 2; checkpoint 1 is the newest,
    restores with finite parameters, and resuming from it meets the same fault again."""
    cfg = gj.Config.preset("nav", "tiny", reference_size=8, num_outer_steps=4, **{"teacher.learning_rate": 1e30})
    out = tmp_path / "run"
    message = r"in teacher at outer step 2; the newest checkpoint, step 1, is from before it"
    with pytest.raises(experiment.NonFiniteError, match=message):
        experiment.run(cfg, out, chunk=1, checkpoint_every=1, progress=False, tensorboard=False)
    assert checkpoint.steps(out / CKPT) == [1]
    rows = read_rows(out)
    np.testing.assert_array_equal(rows["teacher/nonfinite"], [0.0, 1.0])
    np.testing.assert_array_equal(rows["student/nonfinite"], [0.0, 0.0])
    _, agents = experiment.load_agents(out)
    assert finite(agents.params)
    with pytest.raises(experiment.NonFiniteError, match=message):
        experiment.resume(out, progress=False, tensorboard=False)


# ---- killed runs and determinism (subprocesses) ---------------------------------------------

DRIVER = """
import json, sys
import gacl_jax as gj
from gacl_jax import experiment
mode, out = sys.argv[1], sys.argv[2]
if mode == "run":
    cfg = gj.Config.from_dict(json.loads(sys.argv[3]))
    experiment.run(cfg, out, chunk=1, checkpoint_every=int(sys.argv[4]), tensorboard=False)
else:
    experiment.resume(out, tensorboard=False)
"""
KILL_CFG = gj.Config.preset("nav", "tiny", reference_size=8, num_outer_steps=6)


def driver_env():
    """The child uses the test session's persistent compilation cache (conftest sets it here)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1",
               JAX_COMPILATION_CACHE_DIR=str(jax.config.jax_compilation_cache_dir),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def start_driver(mode, out, cfg=None, checkpoint_every=1, stdout=subprocess.DEVNULL):
    """The driver in a subprocess: "run" trains `cfg` into `out` in chunks of one outer step with a
    checkpoint every `checkpoint_every` chunks, printing a progress line per chunk to `stdout`;
    "resume" continues the run in `out`."""
    args = [sys.executable, "-c", DRIVER, mode, str(out)]
    if mode == "run":
        args += [cfg.to_json(), str(checkpoint_every)]
    return subprocess.Popen(args, env=driver_env(), stdout=stdout, stderr=subprocess.STDOUT, text=True)


def final_state(out, template):
    """The newest checkpoint of the run in `out`, restored into `template`'s structure."""
    state, meta = checkpoint.restore(pathlib.Path(out) / CKPT, template)
    return state, meta["step"]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """KILL_CFG run in this process from start to end: (folder, final train state)."""
    out = tmp_path_factory.mktemp("faults") / "whole"
    result = experiment.run(KILL_CFG, out, chunk=1, checkpoint_every=1, progress=False, tensorboard=False)
    return out, result["state"]


@pytest.mark.slow
def test_a_run_killed_at_a_random_moment_resumes_to_the_same_parameters(uninterrupted, tmp_path):
    whole, state = uninterrupted
    out = tmp_path / "killed"
    child = start_driver("run", out, KILL_CFG)
    try:
        deadline = time.monotonic() + 540
        while not checkpoint.steps(out / CKPT):
            assert child.poll() is None, f"the driver ended (rc {child.returncode}) before its first checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within the deadline"
            time.sleep(0.05)
        delay = random.uniform(0.0, 1.5)  # anywhere in the next chunks: stepping, writing CSV, saving
        time.sleep(delay)
        alive = child.poll() is None
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    killed_at = checkpoint.steps(out / CKPT)[-1]
    assert alive and killed_at < KILL_CFG.num_outer_steps, f"killed too late (delay {delay:.2f} s)"

    resumed = experiment.resume(out, progress=False, tensorboard=False)
    assert resumed["steps"] == KILL_CFG.num_outer_steps
    assert_same_tree(resumed["state"], state, f"killed after checkpoint {killed_at} (+{delay:.2f} s), resumed")
    restored, step = final_state(out, state)
    assert step == KILL_CFG.num_outer_steps
    assert_same_tree(restored, state, "the resumed run's final checkpoint")
    a, b = read_rows(out), read_rows(whole)
    assert a.keys() == b.keys()
    for k in b:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"metrics.csv column {k}")


@pytest.mark.slow
def test_same_seed_gives_bit_identical_parameters(uninterrupted, tmp_path):
    """A second run of the same config and seed, in a fresh process, ends with every array of the
    train state (all parameters, optimiser states, the teacher's buffer, the key) bit-identical."""
    _, state = uninterrupted
    child = start_driver("run", tmp_path / "again", KILL_CFG)
    assert child.wait(timeout=540) == 0
    restored, step = final_state(tmp_path / "again", state)
    assert step == KILL_CFG.num_outer_steps
    assert_same_tree(restored, state, "two runs with seed 0")
    assert finite(restored.student.params)
    with open(tmp_path / "again" / experiment.CONFIG_FILE) as f:
        assert gj.Config.from_dict(json.load(f)["config"]) == KILL_CFG
