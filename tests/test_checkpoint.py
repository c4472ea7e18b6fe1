"""Checkpoints: round trip, atomicity, checksums, the fallback to the newest good step, and
clear errors for missing, damaged or foreign folders."""
import logging
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gacl_jax import checkpoint


def _state(seed=0, n=3):
    k = jax.random.PRNGKey(seed)
    return {"w": jax.random.normal(k, (n, 4)), "step": jnp.int32(seed), "nested": {"key": k}}


def test_round_trip_is_bit_identical(tmp_path):
    s = _state(1)
    checkpoint.save(tmp_path / "ck", 7, s, {"config": {"a": 1}})
    r, meta = checkpoint.restore(tmp_path / "ck", _state(0))
    assert meta == {"config": {"a": 1}}
    for a, b in zip(jax.tree.leaves(s), jax.tree.leaves(r)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert checkpoint.steps(tmp_path / "ck") == [7]


def test_newest_step_restored_and_old_ones_kept(tmp_path):
    for step in (1, 2, 3):
        checkpoint.save(tmp_path, step, _state(step), keep=2)
    assert checkpoint.steps(tmp_path) == [2, 3]
    r, _ = checkpoint.restore(tmp_path, _state(0))
    assert int(r["step"]) == 3
    r, _ = checkpoint.restore(tmp_path, _state(0), step=2)
    assert int(r["step"]) == 2


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
        checkpoint.restore(tmp_path / "nope", _state())
    (tmp_path / "empty").mkdir()
    with pytest.raises(checkpoint.CheckpointError, match="no complete checkpoint"):
        checkpoint.restore(tmp_path / "empty", _state())


def test_other_config_is_a_clear_error(tmp_path):
    checkpoint.save(tmp_path, 1, _state(0, n=3))
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.restore(tmp_path, _state(0, n=5))


def test_damaged_checkpoint_is_a_clear_error_and_older_one_survives(tmp_path):
    checkpoint.save(tmp_path, 1, _state(1))
    checkpoint.save(tmp_path, 2, _state(2))
    # damage every data file of step 2
    for f in pathlib.Path(tmp_path, "2", "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and f.name not in ("_METADATA",):
            f.write_bytes(f.read_bytes()[: max(1, f.stat().st_size // 3)])
    with pytest.raises(checkpoint.CheckpointError, match="step 2 is damaged: state/.* does not match its checksum"):
        checkpoint.restore(tmp_path, _state(0), step=2)
    r, _ = checkpoint.restore(tmp_path, _state(0), step=1)
    assert int(r["step"]) == 1


def test_unfinished_save_is_not_a_checkpoint(tmp_path):
    """Orbax writes into a temporary folder first: one left behind by a killed save is ignored."""
    checkpoint.save(tmp_path, 1, _state(1))
    (tmp_path / "2.orbax-checkpoint-tmp-123").mkdir()
    assert checkpoint.steps(tmp_path) == [1]
    r, _ = checkpoint.restore(tmp_path, _state(0))
    assert int(r["step"]) == 1


def _data_file(folder):
    """The largest array data file of a checkpoint step folder."""
    return max((f for f in (folder / "state").rglob("*") if f.is_file() and "d" in f.parent.parts[-1:]),
               key=lambda f: f.stat().st_size)


@pytest.mark.parametrize("how", ["same-size garbage", "one flipped bit"])
def test_damage_that_orbax_reads_silently_fails_the_checksum(tmp_path, how):
    """Garbage of the file's own size, or one flipped bit, in a data file: orbax alone loads other
    numbers without a word; the checksum written after the save names the file."""
    checkpoint.save(tmp_path, 1, _state(1, n=300))
    f = _data_file(tmp_path / "1")
    data = bytearray(f.read_bytes())
    if how == "same-size garbage":
        data[len(data) // 4: len(data) // 4 + 1024] = np.random.default_rng(0).bytes(1024)
    else:
        data[len(data) // 2] ^= 0x10
    f.write_bytes(bytes(data))
    with pytest.raises(checkpoint.CheckpointError, match=f"step 1 is damaged: {f.relative_to(tmp_path / '1')} does "
                                                         "not match its checksum"):
        checkpoint.restore(tmp_path, _state(0, n=300))


def test_newest_good_falls_back_and_says_what_it_skipped(tmp_path):
    """Step 3 damaged, step 2's save killed before its checksums: the newest good step is 1; the
    skipped ones are named newest first; setting them aside lets the steps be saved again."""
    for step in (1, 2, 3):
        checkpoint.save(tmp_path, step, _state(step))
    (tmp_path / "2" / checkpoint.CHECKSUM_FILE).unlink()
    f = _data_file(tmp_path / "3")
    f.write_bytes(f.read_bytes()[:-1])
    assert checkpoint.steps(tmp_path) == [1, 3]
    step, skipped = checkpoint.newest_good(tmp_path)
    assert step == 1
    assert [s for s, _ in skipped] == [3, 2]
    assert "does not match its checksum" in skipped[0][1] and "its save did not finish" in skipped[1][1]
    for step, _ in skipped:
        assert checkpoint.set_aside(tmp_path, step).name == f"{step}.damaged"
    checkpoint.save(tmp_path, 2, _state(2))
    assert checkpoint.steps(tmp_path) == [1, 2]
    (tmp_path / "1" / "meta" / "metadata").write_text("{ }")
    (tmp_path / "2" / "meta" / "metadata").write_text("{ }")
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint in .* passes its checksums"):
        checkpoint.newest_good(tmp_path)


def test_a_save_killed_before_its_checksums_is_redone(tmp_path):
    """Orbax committed step 2 but the checksums were never written (killed in between): step 2
    is not complete, and saving step 2 again replaces it instead of refusing it."""
    checkpoint.save(tmp_path, 1, _state(1))
    checkpoint.save(tmp_path, 2, _state(2))
    (tmp_path / "2" / checkpoint.CHECKSUM_FILE).unlink()
    assert checkpoint.steps(tmp_path) == [1]
    checkpoint.save(tmp_path, 2, _state(5))
    r, _ = checkpoint.restore(tmp_path, _state(0))
    assert int(r["step"]) == 5


def test_a_failed_save_is_one_error_without_orbax_logs(tmp_path, caplog):
    """A save into a folder that cannot be written (here: a file where the folder should be)
    raises one CheckpointError; orbax's worker threads log nothing."""
    (tmp_path / "ck").write_text("not a folder")
    with caplog.at_level(logging.DEBUG), pytest.raises(checkpoint.CheckpointError, match="saving checkpoint step 1"):
        checkpoint.save(tmp_path / "ck", 1, _state(1))
    assert [r for r in caplog.records if r.levelno >= logging.WARNING] == []
