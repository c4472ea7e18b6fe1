"""`mujoco`, `mujoco.mjx` and `brax.math` (which imports both), imported on first use: the env
modules name them at the top, and `gacl_jax.config` imports those modules for their config
sections, so `import gacl_jax` loads no physics engine until an env is built.

MJX's import probes for the optional warp backend and, where warp is not installed, prints
"Failed to import warp: No module named 'warp'" (and the same for mujoco_warp) to stdout in every
process; those two lines are dropped, anything else MJX prints (a warp that is installed but
fails, say) passes through.
"""
from __future__ import annotations

import contextlib
import importlib
import io
import sys
import types


def _import_mjx_quietly() -> types.ModuleType:
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        module = importlib.import_module("mujoco.mjx")
    for line in printed.getvalue().splitlines(keepends=True):
        if not line.rstrip().endswith("No module named 'warp'"):
            sys.stdout.write(line)
    return module


class _OnFirstUse(types.ModuleType):
    """Stands for the module `target`, imported by `load` at the first attribute read."""

    def __init__(self, target: str, load):
        super().__init__(target)
        self._load = load

    def __getattr__(self, name):
        module = self._load()
        value = getattr(module, name)
        setattr(self, name, value)  # later reads skip __getattr__
        return value


mjx = _OnFirstUse("mujoco.mjx", _import_mjx_quietly)


def _after_mjx(target: str):
    """A loader of `target` that imports MJX quietly first (`target` imports it too)."""
    def load():
        _import_mjx_quietly()
        return importlib.import_module(target)

    return load


mujoco = _OnFirstUse("mujoco", _after_mjx("mujoco"))
brax_math = _OnFirstUse("brax.math", _after_mjx("brax.math"))
