"""benchmarks/ scripts run end to end at tiny sizes (their numbers are not checked: speed is
never asserted), called in-process through their `main(argv)`."""
import importlib.util
import json
import pathlib

import pytest

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_throughput_compare_plain_needs_devices():
    with pytest.raises(SystemExit):
        _load("train_throughput").main(["--compare-plain"])


@pytest.mark.slow
def test_train_throughput_times_the_one_device_mesh_beside_the_plain_program(tmp_path):
    """--devices 1 --compare-plain: one row of the plain program, one of the sharded one, in
    that order, and the sharded row's chunk-time ratio to the plain one."""
    out = tmp_path / "rows.json"
    _load("train_throughput").main(["--env", "nav", "--methods", "base", "--envs", "4", "--rollout-steps", "4",
                                    "--outer-steps", "1", "--repeats", "1", "--devices", "1", "--compare-plain",
                                    "--json", str(out)])
    plain, sharded = json.loads(out.read_text())
    assert (plain["num_devices"], sharded["num_devices"]) == (None, 1)
    assert sharded["vs_plain"] == pytest.approx(sharded["chunk_s_median"] / plain["chunk_s_median"])
    assert sharded["sps_student"] == pytest.approx(4 * 4 / sharded["chunk_s_median"])


@pytest.mark.slow
def test_ppo_vs_brax_runs_both_trainers_on_the_same_batch(tmp_path):
    """Both sides evaluated at the same env-step counts; the target return is reached by both."""
    out = tmp_path / "side_by_side.json"
    _load("ppo_vs_brax").main(["--env", "nav", "--preset", "tiny", "--outer-steps", "2", "--evals", "3",
                               "--eval-tasks", "4", "--json", str(out)])
    result = json.loads(out.read_text())
    steps = [[pt["env_steps"] for pt in result[side]["curve"]] for side in ("ours", "brax")]
    assert steps[0] == steps[1] and len(steps[0]) == 3 and steps[0][0] == 0
    for side in ("ours", "brax"):
        assert result[side]["sps"] > 0 and result[side]["time_to_target_s"] is not None
