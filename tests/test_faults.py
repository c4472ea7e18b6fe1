"""Faults during a run lose nothing: NaN/inf is caught at the chunk boundary and named, a failed
save leaves the previous checkpoint, a run killed with SIGKILL resumes to the very parameters of
a run never killed, and the same seed gives bit-identical parameters. Run folders survive kills
at chosen moments, damaged checkpoints and files, edited or concurrent use: `FAULTS` below is
the source of docs/faults.md, each row named by the test that reproduces it.

Faults are injected without test hooks in the library: NaN parameters in a checkpoint that a run
resumes from, a huge learning rate that makes an update overflow, a folder left as a kill at a
given moment leaves it, damaged files, a child process holding the lock, orbax failing inside.
The kill and determinism tests run the driver below in subprocesses (slow).
"""
import json
import logging
import os
import pathlib
import random
import shutil
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

import gacl_jax as gj
import scripts
from gacl_jax import checkpoint, experiment

CKPT = experiment.CHECKPOINT_DIR
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "faults.md"

# (fault, what the library does, what is kept, the tests that reproduce it: this module's, or
# test_checkpoint.py's with that prefix); the source of docs/faults.md
FAULTS = [
    ("a kill (SIGKILL) at any moment of a run", "`resume` continues from the newest checkpoint and ends "
     "exactly as a run never killed", "every checkpoint before the kill; metrics.csv up to it",
     ["test_a_run_killed_at_a_random_moment_resumes_to_the_same_parameters"]),
    ("a kill between saving `checkpoints/N` and `policy/N`", "`load_policy`, `load_agents` and evaluate.py "
     "refuse the stale policy naming both steps; `resume` first saves `policy/N` from `checkpoints/N`",
     "both folders", ["test_a_policy_behind_its_checkpoints_is_refused_and_a_resume_catches_it_up",
                      "test_a_kill_between_the_last_checkpoint_and_its_policy_is_caught_up"]),
    ("a kill or failure while orbax writes a checkpoint", "the temporary folder is ignored and replaced by the "
     "next save", "the checkpoints before it", ["test_a_failed_save_leaves_the_previous_checkpoint"]),
    ("a kill after orbax commits a step, before its checksums", "the step is not complete: a resume goes back "
     "to the one before, and saving the step again replaces it",
     "the checkpoints before it", ["test_checkpoint.py::test_a_save_killed_before_its_checksums_is_redone"]),
    ("a kill while metrics.csv is cut back on resume", "the rewrite is atomic (temporary file, fsync, rename)",
     "the old metrics.csv, byte for byte", ["test_a_kill_while_metrics_csv_is_cut_back_leaves_it_whole"]),
    ("a kill mid-append to metrics.csv (a torn last line)", "dropped with the rows past the checkpoint on resume",
     "every whole row up to the checkpoint", ["test_a_kill_while_metrics_csv_is_cut_back_leaves_it_whole"]),
    ("a damaged checkpoint: truncated, overwritten (same size too), bit flips, files deleted",
     "`restore` fails its checksums naming the file (`CheckpointError`); `resume` sets the step aside as "
     "`<step>.damaged` in one printed line and continues from the newest that passes, ending as if never "
     "damaged", "the damaged step (set aside), the older checkpoints",
     ["test_a_damaged_checkpoint_is_set_aside_and_the_run_ends_as_if_never_damaged",
      "test_checkpoint.py::test_damage_that_orbax_reads_silently_fails_the_checksum",
      "test_checkpoint.py::test_newest_good_falls_back_and_says_what_it_skipped"]),
    ("a failed save (read-only folder, full disk)", "the run stops with one `CheckpointError` line naming the "
     "failure and that the earlier checkpoints are intact; orbax's worker-thread logs are silenced",
     "every checkpoint before it: a resume is safe",
     ["test_a_failed_save_stops_the_cli_with_one_line",
      "test_checkpoint.py::test_a_failed_save_is_one_error_without_orbax_logs"]),
    ("a second run or resume in a folder in use", "`RunInUseError` naming the holder's pid, host and start; "
     "the lock (`flock` on run.lock) dies with its holder, so it is never stale", "the folder, untouched",
     ["test_a_run_folder_in_use_is_refused_naming_its_holder_and_freed_by_its_death"]),
    ("config.json edited, truncated or incomplete", "checked whole: `RunFolderError` naming the file and field "
     "(docs/bad_input.md); a complete config that differs from the checkpoint's is refused",
     "the folder, untouched", ["test_an_edited_config_json_is_refused_before_training"]),
    ("the reference file replaced, moved, or named by a relative path", "the run keeps a copy (reference.npz) "
     "and its hash in config.json; a resume trains on the copy and refuses one that no longer matches",
     "the reference set the run started with", ["test_the_reference_set_travels_with_the_run"]),
    ("NaN or inf in a loss, gradient or parameters", "`NonFiniteError` naming the agent and the outer step at "
     "the chunk's end; nothing is checkpointed after it", "the last good checkpoint",
     ["test_nan_parameters_stop_the_run_naming_the_student_and_the_step",
      "test_a_diverging_teacher_is_named_and_the_last_good_checkpoint_restores"]),
    ("the same seed run twice", "bit-identical parameters, optimiser states and metrics", "-",
     ["test_same_seed_gives_bit_identical_parameters"]),
]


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
    # policy/ caught up with checkpoint 1 as the resume began; nothing was saved for the bad chunk
    assert checkpoint.steps(bad / CKPT) == [1] and checkpoint.steps(bad / experiment.POLICY_DIR) == [1]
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


@pytest.mark.slow
def test_a_kill_between_the_last_checkpoint_and_its_policy_is_caught_up(uninterrupted, tmp_path):
    """A real SIGKILL at the chosen moment: the child kills itself as it starts saving policy/ at
    the last step, after checkpoints/ holds it. The policy is refused as stale; one resume saves
    it from the checkpoint, equal to the uninterrupted run's student."""
    whole, state = uninterrupted
    out = tmp_path / "killed"
    killer = (DRIVER.replace("from gacl_jax import experiment", "from gacl_jax import checkpoint, experiment\n"
                             "import os, signal\nsave = checkpoint.save\n"
                             "def dying(directory, step, *a, **k):\n"
                             f"    if str(directory).endswith('{experiment.POLICY_DIR}') and step == "
                             f"{KILL_CFG.num_outer_steps}:\n"
                             "        os.kill(os.getpid(), signal.SIGKILL)\n"
                             "    return save(directory, step, *a, **k)\n"
                             "checkpoint.save = dying"))
    child = subprocess.run([sys.executable, "-c", killer, "run", str(out), KILL_CFG.to_json(), "1"],
                           env=driver_env(), capture_output=True, timeout=540)
    assert child.returncode == -signal.SIGKILL, child.stderr[-2000:]
    assert checkpoint.steps(out / CKPT)[-1] == KILL_CFG.num_outer_steps
    assert checkpoint.steps(out / experiment.POLICY_DIR)[-1] == KILL_CFG.num_outer_steps - 1
    with pytest.raises(experiment.RunFolderError, match="policy/ holds step 5 but checkpoints/ step 6"):
        experiment.load_agents(out)
    experiment.resume(out, progress=False, tensorboard=False)
    assert_same_tree(experiment.load_agents(out)[1], state.student, "policy after the resume")


# ---- run folders: kills at chosen moments, damage, misuse ------------------------------------
# One tiny Base RL run (BASE: the compiled programs of the tests above) trained once; each test
# works on a copy of it, left as the fault would leave it.


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """BASE trained to its end in chunks of one outer step, checkpointed after each (kept: 2, 3,
    4): (folder, final train state)."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    result = experiment.run(BASE, out, chunk=1, checkpoint_every=1, progress=False, tensorboard=False)
    return out, result["state"]


def copy_of(tiny_run, tmp_path):
    shutil.copytree(tiny_run[0], tmp_path / "run")
    return tmp_path / "run"


def data_file(step_folder):
    """The largest array data file of a checkpoint step folder."""
    return max((f for f in (step_folder / "state").rglob("*") if f.is_file() and f.parent.name == "d"),
               key=lambda f: f.stat().st_size)


def test_a_policy_behind_its_checkpoints_is_refused_and_a_resume_catches_it_up(tiny_run, tmp_path, capsys):
    """As a kill between saving checkpoints/4 and policy/4 leaves the folder: load_policy and
    evaluate.py refuse the stale policy naming both steps; a resume of the finished run saves
    policy/4 from checkpoint 4 (the student of the uninterrupted run) and trains nothing."""
    out = copy_of(tiny_run, tmp_path)
    checkpoint.discard_after(out / experiment.POLICY_DIR, 3)
    message = "policy/ holds step 3 but checkpoints/ step 4"
    with pytest.raises(experiment.RunFolderError, match=message):
        gj.load_policy(out)
    with pytest.raises(SystemExit, match="no run to evaluate"):  # evaluate.py skips it, naming why
        scripts.load("evaluate").main([str(out), "--tasks", "2"])
    assert f"warning: skipping {out}: {out}: {message}" in capsys.readouterr().err
    before = (out / experiment.METRICS_FILE).read_bytes()
    assert experiment.resume(out, progress=False, tensorboard=False)["steps"] == 4
    assert checkpoint.steps(out / experiment.POLICY_DIR)[-1] == 4
    assert_same_tree(experiment.load_agents(out)[1], tiny_run[1].student, "policy/4 after the resume")
    assert (out / experiment.METRICS_FILE).read_bytes() == before


def test_a_damaged_checkpoint_is_set_aside_and_the_run_ends_as_if_never_damaged(tiny_run, tmp_path, capfd):
    """4 KB of garbage inside a data file of the newest checkpoint (same size: orbax alone loads
    it) and a torn last metrics.csv line (a kill mid-append): the resume says in one line that
    step 4 fails its checksum and is set aside, goes back to step 3 and ends with every array,
    the policy and metrics.csv byte for byte as the run that was never damaged."""
    out, (whole, state) = copy_of(tiny_run, tmp_path), tiny_run
    f = data_file(out / CKPT / "4")
    data = bytearray(f.read_bytes())
    data[64:64 + 4096] = np.random.default_rng(1).bytes(4096)[:len(data) - 64]
    f.write_bytes(bytes(data[:f.stat().st_size]))
    with (out / experiment.METRICS_FILE).open("ab") as m:
        m.write(b"5,0,0.12")
    capfd.readouterr()
    resumed = experiment.resume(out, progress=False, tensorboard=False)
    printed = capfd.readouterr()
    lines = [line for line in printed.out.splitlines() if "skipped" in line]
    assert len(lines) == 1 and "skipped checkpoint step 4" in lines[0] and "does not match its checksum" in lines[0]
    assert "set aside as 4.damaged; resuming from step 3" in lines[0]
    assert "Traceback" not in printed.err and "Event loop" not in printed.err
    assert (out / CKPT / "4.damaged").is_dir() and checkpoint.steps(out / CKPT) == [2, 3, 4]
    assert_same_tree(resumed["state"], state, "the resumed run")
    assert_same_tree(final_state(out, state)[0], state, "its final checkpoint")
    assert_same_tree(experiment.load_agents(out)[1], state.student, "its policy")
    assert (out / experiment.METRICS_FILE).read_bytes() == (whole / experiment.METRICS_FILE).read_bytes()


def test_a_kill_while_metrics_csv_is_cut_back_leaves_it_whole(tiny_run, tmp_path, monkeypatch):
    """The rewrite that cuts metrics.csv back to the resumed step, killed just before its rename:
    the file is the old one, byte for byte (it used to be rewritten in place: a kill left 0
    bytes). Cut back, it keeps the header and the rows up to the step, torn line dropped; a file
    killed as it was created (0 bytes) is removed."""
    path = copy_of(tiny_run, tmp_path) / experiment.METRICS_FILE
    before = path.read_bytes()

    class Killed(BaseException):
        pass

    def killed(*args):
        raise Killed

    with monkeypatch.context() as m:
        m.setattr(checkpoint.os, "replace", killed)
        with pytest.raises(Killed):
            experiment._truncate_metrics(path, 2)
    assert path.read_bytes() == before
    path.write_bytes(before + b"5,0,0.")
    experiment._truncate_metrics(path, 2)
    lines = before.splitlines(keepends=True)
    assert path.read_bytes() == b"".join(lines[:3]) and read_rows(path.parent)["step"].tolist() == [1, 2]
    path.write_bytes(b"")
    experiment._truncate_metrics(path, 2)
    assert not path.exists()


def test_a_failed_save_stops_the_cli_with_one_line(tiny_run, tmp_path, capfd, caplog, monkeypatch):
    """The folder made read-only before checkpoint 4 (orbax's writer fails there): run.py stops
    with one line that names the failure and says the earlier checkpoints are intact (no orbax
    tracebacks or logged errors); checkpoints 2 and 3 still restore."""
    out = copy_of(tiny_run, tmp_path)
    checkpoint.discard_after(out / CKPT, 3)
    checkpoint.discard_after(out / experiment.POLICY_DIR, 3)

    async def read_only(self, directory, *args, **kwargs):
        raise OSError(30, "Read-only file system (injected)", str(directory))

    monkeypatch.setattr(ocp.PyTreeCheckpointHandler, "async_save", read_only)
    capfd.readouterr()
    with pytest.raises(SystemExit) as info:
        scripts.load("run").main(["--resume", str(out), "--no-eval"])
    printed = capfd.readouterr()
    message = str(info.value)
    assert "\n" not in message and message.startswith("run.py: CheckpointError: saving checkpoint step 4 in ")
    assert "Read-only file system" in message and "checkpoints saved there before it are intact" in message
    assert "Traceback" not in printed.err + printed.out
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    assert checkpoint.steps(out / CKPT) == [2, 3]
    assert checkpoint.restore(out / CKPT, tiny_run[1], step=3)[1]["step"] == 3


HOLDER = """
import sys, time
from gacl_jax import experiment
with experiment.lock_run(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(600)
"""


def test_a_run_folder_in_use_is_refused_naming_its_holder_and_freed_by_its_death(tiny_run, tmp_path):
    """Another process holds the run folder (as a run or resume still going there would): resume
    and run.py --resume refuse, naming its pid and host, before touching a file; once it is
    killed with SIGKILL the lock is free (the OS drops it: no stale lock)."""
    out = copy_of(tiny_run, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], env=driver_env(), stdout=subprocess.PIPE,
                              text=True)
    try:
        for line in holder.stdout:  # after whatever the imports print
            if line.strip() == "locked":
                break
        else:
            pytest.fail(f"the lock holder ended (rc {holder.wait()}) without taking the lock")
        before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
        message = rf"{out} is in use by pid {holder.pid} on host {socket.gethostname()} since .*: wait until it ends"
        with pytest.raises(experiment.RunInUseError, match=message):
            experiment.resume(out, progress=False, tensorboard=False)
        with pytest.raises(SystemExit, match=message):
            scripts.load("run").main(["--resume", str(out)])
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    finally:
        holder.kill()
        holder.wait(timeout=60)
    with experiment.lock_run(out):
        assert f"pid {os.getpid()} " in (out / experiment.LOCK_FILE).read_text()


def test_an_edited_config_json_is_refused_before_training(tiny_run, tmp_path):
    """config.json edited after the run started: a complete but changed config disagrees with the
    checkpoint's and is refused naming the field; nothing was trained or written."""
    out = copy_of(tiny_run, tmp_path)
    path = out / experiment.CONFIG_FILE
    record = json.loads(path.read_text())
    record["config"]["num_outer_steps"] = 6
    path.write_text(json.dumps(record))
    before = (out / experiment.METRICS_FILE).read_bytes()
    with pytest.raises(experiment.RunFolderError, match="differs from the config of checkpoint step 4 in "
                                                        "num_outer_steps: was it edited"):
        experiment.resume(out, progress=False, tensorboard=False)
    assert (out / experiment.METRICS_FILE).read_bytes() == before


def test_config_json_records_package_versions_and_the_git_commit(tiny_run):
    record = experiment.load_run_config(tiny_run[0])
    assert set(record["packages"]) == set(experiment.RECORDED_PACKAGES)
    assert record["packages"]["flax"] and record["packages"]["optax"]
    git = record["git"]
    inside = subprocess.run(["git", "-C", str(pathlib.Path(experiment.__file__).parent), "rev-parse", "HEAD"],
                            capture_output=True, text=True)
    if inside.returncode == 0:
        assert git["commit"] == inside.stdout.strip() and isinstance(git["dirty"], bool)
    else:
        assert git is None


@pytest.mark.slow
def test_the_reference_set_travels_with_the_run(tmp_path, monkeypatch):
    """A run given a reference file by a relative path keeps a copy: resumed from another
    folder after the original was replaced by other maps, it trains on the copy (the hash in
    config.json matches); a replaced copy is refused."""
    from test_bad_input import nav_reference

    tasks = nav_reference(4)
    monkeypatch.chdir(tmp_path)
    np.savez("ref.npz", grids=tasks.grid, paths=tasks.path, path_lengths=tasks.path_length)
    experiment.run(BASE, "run", chunk=1, progress=False, tensorboard=False, stop_after_chunks=2,
                   reference_path="ref.npz")
    np.savez("ref.npz", grids=np.asarray(tasks.grid)[:2], paths=tasks.path[:2], path_lengths=tasks.path_length[:2])
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    out = tmp_path / "run"
    assert experiment.resume(out, progress=False, tensorboard=False)["steps"] == BASE.num_outer_steps
    shutil.copy(tmp_path / "ref.npz", out / experiment.REFERENCE_FILE)
    with pytest.raises(experiment.RunFolderError, match="reference set differs from the one the run started with"):
        experiment.resume(out, progress=False, tensorboard=False)


# ---- the doc --------------------------------------------------------------------------------


def render_doc() -> str:
    lines = ["# Faults: what a run folder survives", "",
             "Generated from `FAULTS` in tests/test_faults.py (`python tests/test_faults.py`); each row names the",
             "tests that reproduce the fault (slow ones run with `-m slow`). Bad input (values, files, folders,",
             "flags) is in docs/bad_input.md.", "",
             "| Fault | What the library does | What is kept | Tests |", "|---|---|---|---|"]
    for fault, does, kept, tests in FAULTS:
        lines.append(f"| {fault} | {does} | {kept} | {', '.join(f'`{t}`' for t in tests)} |")
    return "\n".join(lines) + "\n"


def test_faults_doc_matches_the_table_and_names_real_tests():
    import test_checkpoint

    for *_, tests in FAULTS:
        for name in tests:
            module, _, test = name.rpartition("::")
            assert callable(getattr(test_checkpoint if module else sys.modules[__name__], test, None)), name
    assert DOC.exists() and DOC.read_text() == render_doc(), \
        "docs/faults.md is out of date: run `python tests/test_faults.py`"


if __name__ == "__main__":
    DOC.write_text(render_doc())
    print(f"wrote {DOC}")
