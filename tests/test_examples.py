"""examples/quickstart.py runs as a user runs it (tiny preset, two vmapped seeds) and leaves its
figure and its evaluation."""
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_quickstart_runs_end_to_end(tmp_path):
    env = dict(os.environ, GACL_QUICKSTART_PRESET="tiny", GACL_QUICKSTART_OUT=str(tmp_path), JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "quickstart.py")], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "quickstart_curves.png").stat().st_size > 0
    lines = [line for line in done.stdout.splitlines() if line.startswith("success: per seed")]
    assert len(lines) == 1 and lines[0].count(".") >= 2, done.stdout[-2000:]  # one value per seed
