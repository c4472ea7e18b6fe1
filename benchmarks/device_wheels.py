"""Slims the wheelhouse of ../shared/tools/gpu-wheelhouse.sh to what device calls import.

Usage (repo root, the package installed; .whl is git-ignored and carried by every device call):
    bash ../shared/tools/gpu-wheelhouse.sh .whl && python benchmarks/device_wheels.py .whl

Everything that travels to the device (tracked files, the carried wheels and maps) must fit its
64 MiB, and the committed data and kept policies grow with every protocol row. Nothing on the
device renders or runs MuJoCo's own tests, so this drops:
- the wheels of the viewer and GL bindings (mujoco-studio*, pyopengl, glfw): `import mujoco`, mjx,
  brax and distrax need none of them (tests/test_benchmarks.py checks it);
- MuJoCo's documentation, C headers, test models and tests (mujoco/doc, include, testdata,
  *_test.py), and MJX's test models and meshes (mujoco/mjx/test_data/, read only by its test
  utilities);
- TensorFlow Probability's NumPy substrate and its TensorFlow modules: distrax imports the JAX
  substrate, which imports tensorflow_probability.python.internal alone (the package's other
  modules load lazily, on first use; tests/test_benchmarks.py imports the stack with them gone).
Stripped wheels keep their name and version and get a RECORD without the dropped files, so pip
installs them as before. Running it again changes nothing.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import sys
import tempfile
import zipfile
from pathlib import Path

from gacl_jax import cli

DROPPED_WHEELS = ("mujoco_studio", "pyopengl", "PyOpenGL", "glfw")
TFP_TENSORFLOW = ("bijectors", "debugging", "distributions", "experimental", "glm", "layers", "math", "mcmc",
                  "monte_carlo", "optimizer", "random", "stats", "sts", "util", "vi")  # tfp/python/'s, TF only
STRIPPED = {  # project: the paths inside its wheel that go ('*' within a segment; a folder ends in '/')
    "mujoco_core": ("mujoco/doc/", "mujoco/include/", "mujoco/testdata/", "mujoco/*_test.py"),
    "mujoco_mjx": ("mujoco/mjx/test_data/",),
    "tfp_nightly": ("tensorflow_probability/substrates/numpy/",
                    *(f"tensorflow_probability/python/{name}/" for name in TFP_TENSORFLOW)),
}


def dropped(name: str, patterns: tuple[str, ...]) -> bool:
    """Whether the wheel member `name` matches one of `patterns`, segment by segment: a file
    pattern matches a member of as many segments, a folder pattern every member below it."""
    parts = name.split("/")
    for pattern in patterns:
        folder = pattern.endswith("/")
        segments = pattern.rstrip("/").split("/")
        if (len(parts) > len(segments) if folder else len(parts) == len(segments)) and all(
                fnmatch.fnmatchcase(part, segment) for part, segment in zip(parts, segments)):
            return True
    return False


def strip_wheel(wheel: Path, patterns: tuple[str, ...]) -> int:
    """Rewrites `wheel` without the members that `patterns` match (and their RECORD lines);
    returns the number of files dropped (0 leaves the wheel untouched)."""
    with zipfile.ZipFile(wheel) as source:
        infos = source.infolist()
        dropped_infos = [i for i in infos if dropped(i.filename, patterns)]
        if not dropped_infos:
            return 0
        gone = {i.filename for i in dropped_infos}
        fd, temporary = tempfile.mkstemp(dir=wheel.parent, suffix=".whl.part")
        os.close(fd)
        try:
            with zipfile.ZipFile(temporary, "w", zipfile.ZIP_DEFLATED) as target:
                for info in infos:
                    if info.filename in gone:
                        continue
                    data = source.read(info)
                    if info.filename.endswith(".dist-info/RECORD"):
                        lines = data.decode().splitlines(keepends=True)
                        data = "".join(line for line in lines if line.split(",", 1)[0] not in gone).encode()
                    target.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
            os.replace(temporary, wheel)  # atomic: an interrupted run leaves the old wheel
        finally:
            if os.path.exists(temporary):
                os.remove(temporary)
    return len(gone)


def slim(folder: Path) -> None:
    wheels = sorted(folder.glob("*.whl"))
    if not wheels:
        raise SystemExit(f"{folder}: no wheels; make them with ../shared/tools/gpu-wheelhouse.sh {folder}")
    before = sum(w.stat().st_size for w in wheels)
    for wheel in wheels:
        if wheel.name.startswith(DROPPED_WHEELS):
            wheel.unlink()
            print(f"dropped {wheel.name}")
            continue
        for project, patterns in STRIPPED.items():
            if wheel.name.startswith(project + "-"):
                count = strip_wheel(wheel, patterns)
                if count:
                    print(f"stripped {count} files from {wheel.name}")
    after = sum(w.stat().st_size for w in folder.glob("*.whl"))
    print(f"{folder}: {before / 2**20:.1f} MiB -> {after / 2**20:.1f} MiB")


@cli.entry_point
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", nargs="?", default=".whl", type=Path, help="the wheelhouse (default .whl)")
    slim(parser.parse_args(argv).folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
