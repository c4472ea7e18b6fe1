"""Soak: a long run at a small size keeps host memory flat and leaves a tidy run folder.

GACL at the tiny preset runs CHUNKS chunks of one outer step in a subprocess (the driver of
test_faults.py), checkpointing every CHECKPOINT_EVERY chunks. The child's resident memory is
sampled each time it reports a chunk; after a warm-up third (compilation, first allocations,
orbax's first saves) it may grow by at most RSS_GROWTH_LIMIT over the remaining two thirds.
Measured: training, metrics.csv and snapshots alone are flat to 0.1 MiB over 160 chunks; each
orbax save keeps about 0.25 MiB more (for this state's 161 arrays; tracemalloc points into
orbax's tensorstore spec building), hence checkpoints every 5 chunks here, not every chunk. Slow.
"""
import os
import re
import subprocess

import numpy as np
import pytest

import gacl_jax as gj
from gacl_jax import checkpoint, experiment
from test_faults import start_driver

CHUNKS = 30
WARMUP = CHUNKS // 3
CHECKPOINT_EVERY = 5
KEEP = 3  # checkpoint.save's default, which experiment.run uses
# Over the last 20 chunks: 8 saves (measured 3 MiB in all) plus allocator noise. A leak of 0.35
# MiB per chunk (under a third of the 1.2 MiB train state) would exceed it.
RSS_GROWTH_LIMIT = 10 * 2**20
SOAK_CFG = gj.Config.preset("nav", "tiny", reference_size=8, num_outer_steps=CHUNKS)


def resident_bytes(pid: int) -> int:
    """Resident set size of process `pid` (psutil when installed, else /proc/<pid>/statm)."""
    try:
        import psutil
    except ImportError:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    return psutil.Process(pid).memory_info().rss


@pytest.mark.slow
def test_a_long_run_keeps_memory_flat_and_its_folder_tidy(tmp_path):
    out = tmp_path / "soak"
    child = start_driver("run", out, SOAK_CFG, checkpoint_every=CHECKPOINT_EVERY, stdout=subprocess.PIPE)
    samples, lines = [], []
    try:
        for line in child.stdout:
            lines.append(line)
            if re.match(r"outer step \d+/\d+", line):  # the driver's one progress line per chunk
                samples.append(resident_bytes(child.pid))
        assert child.wait(timeout=900) == 0, "".join(lines[-30:])
    finally:
        if child.poll() is None:
            child.kill()
    assert len(samples) == CHUNKS
    rss = np.asarray(samples[WARMUP:], np.float64)
    growth = np.median(rss[-5:]) - np.median(rss[:5])
    assert growth < RSS_GROWTH_LIMIT, (f"resident memory grew {growth / 2**20:.1f} MiB over chunks "
                                       f"{WARMUP + 1}..{CHUNKS}: {np.round(rss / 2**20, 1).tolist()} MiB")

    assert gj.Config.from_dict(experiment.load_run_config(out)["config"]) == SOAK_CFG
    rows = experiment.read_metrics(out / experiment.METRICS_FILE)
    np.testing.assert_array_equal(rows["step"], np.arange(1, CHUNKS + 1))
    np.testing.assert_array_equal(rows["seed"], np.zeros(CHUNKS))
    np.testing.assert_array_equal(rows["env_steps_student"],
                                  SOAK_CFG.num_envs * SOAK_CFG.rollout_steps * np.arange(1, CHUNKS + 1))
    kept = list(range(CHUNKS - (KEEP - 1) * CHECKPOINT_EVERY, CHUNKS + 1, CHECKPOINT_EVERY))  # 20, 25, 30
    for folder in (experiment.CHECKPOINT_DIR, experiment.POLICY_DIR):
        assert checkpoint.steps(out / folder) == kept, folder
        assert sorted(p.name for p in (out / folder).iterdir()) == [str(k) for k in kept], f"{folder}: leftovers"
    assert sorted(experiment.load_snapshots(out)) == list(range(1, CHUNKS + 1))
    assert callable(gj.load_policy(out))
