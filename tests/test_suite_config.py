"""The test suite's own settings (pyproject.toml's [tool.pytest.ini_options])."""
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_the_summary_gives_the_reason_of_every_skip(tmp_path):
    """A test that skips (the rendering tests without OSMesa, say) is listed with its reason in
    the summary of a plain `python -m pytest`, without -rs on the command line."""
    (tmp_path / "test_skips.py").write_text("import pytest\n\n\ndef test_it():\n    pytest.skip('no offscreen GL')\n")
    done = subprocess.run([sys.executable, "-m", "pytest", "-c", str(ROOT / "pyproject.toml"), "--rootdir",
                           str(tmp_path), "-p", "no:cacheprovider", "test_skips.py"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert "SKIPPED [1] test_skips.py:5: no offscreen GL" in done.stdout, done.stdout
