"""The trained students committed under benchmarks/data/policies (issue 26's item 4) stay loadable
by the current code, however its config grew since they were saved, and still drive."""
import json

import jax
import numpy as np
import pytest

import gacl_jax as gj
import scripts

POLICIES = scripts.ROOT / "benchmarks" / "data" / "policies"
FOLDERS = sorted(p for p in POLICIES.iterdir() if (p / "config.json").is_file()) if POLICIES.is_dir() else []


@pytest.mark.parametrize("folder", FOLDERS, ids=[p.name for p in FOLDERS])
def test_every_committed_policy_loads_its_three_seeds_and_acts_in_bounds(folder):
    record = json.loads((folder / "config.json").read_text())
    assert record["kept_seeds"] == [0, 1, 2]
    policy = gj.load_policy(folder, seed=2)  # the last kept seed: the file holds all three
    obs = jax.random.uniform(jax.random.PRNGKey(0), (5, policy.observation_size), minval=0.0, maxval=1.0)
    action = np.asarray(policy(obs))
    assert action.shape == (5, policy.action_size) and np.all(np.isfinite(action)) and np.all(np.abs(action) <= 1.0)
    with pytest.raises(ValueError, match="seed must be in"):
        gj.load_policy(folder, seed=3)


def test_a_committed_nav_student_still_crosses_held_out_maps(tmp_path):
    """The 50-map GACL students (0.93 success on 1000 held-out maps when trained) evaluated
    through experiments/evaluate.py as a user would: they must still succeed on most of a few."""
    out = tmp_path / "eval.json"
    assert scripts.load("evaluate").main([str(POLICIES / "nav-barn50-student-gacl"), "--tasks", "3",
                                          "--json", str(out)]) == 0
    per_seed = json.loads(out.read_text())["results"][str(POLICIES / "nav-barn50-student-gacl")]["per_seed"]
    assert len(per_seed["success"]) == 3 and np.mean(per_seed["success"]) >= 0.5, per_seed["success"]
    assert max(per_seed["nan_actions"]) == 0
