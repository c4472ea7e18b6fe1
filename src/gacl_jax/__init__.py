"""gacl-jax: Grounded Adaptive Curriculum Learning for robots, end to end in JAX and MJX.

    import jax, gacl_jax as gj
    cfg = gj.Config.preset("nav", "quick")
    train = gj.make_train(cfg)
    out = jax.jit(train)(jax.random.key(0))
    report = gj.evaluate(cfg, out.state, jax.random.key(1))
"""
import contextlib
import importlib
import importlib.metadata
import io
import os
import sys

__version__ = "0.1.0"

# XLA's GPU fusion autotuner (on by default) compiles the batched LiDAR reduction of the nav env
# for minutes at >= 1024 envs (measured on an H100, jax 0.11.2: the env step at 1024 envs did
# not compile within 80 s with it, and compiled in 6.7 s without it; benchmarks/RESULTS.md).
# Turned off here, before jax reads XLA_FLAGS (at its first computation), unless the user set
# the flag or GACL_JAX_XLA_DEFAULTS=0. Only for the jaxlib versions known to have the flag: an
# unknown flag in XLA_FLAGS is a fatal error.
_FUSION_AUTOTUNER = "--xla_gpu_experimental_enable_fusion_autotuner"


def _set_xla_defaults() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if _FUSION_AUTOTUNER in flags or os.environ.get("GACL_JAX_XLA_DEFAULTS") == "0":
        return
    try:
        jaxlib = tuple(int(x) for x in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return
    if (0, 10) <= jaxlib <= (0, 11):
        os.environ["XLA_FLAGS"] = f"{flags} {_FUSION_AUTOTUNER}=false".strip()


_set_xla_defaults()


def _import_mjx_quietly() -> None:
    """Import MJX with its probe for the optional warp backend kept quiet: where warp is not
    installed, that import prints "Failed to import warp: No module named 'warp'" (and the same
    for mujoco_warp) to stdout in every process. Those two lines are dropped; anything else MJX
    prints (a warp that is installed but fails, say) passes through."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import mujoco.mjx  # noqa: F401
    for line in printed.getvalue().splitlines(keepends=True):
        if not line.rstrip().endswith("No module named 'warp'"):
            sys.stdout.write(line)


_import_mjx_quietly()

from gacl_jax import envs, tasks  # noqa: E402
from gacl_jax.config import Config  # noqa: E402
from gacl_jax.validation import ConfigError, GaclError, TaskError  # noqa: E402

# The training stack is imported on first use, so `import gacl_jax` stays light.
_LAZY = {"make_train": "gacl_jax.train", "TrainOutput": "gacl_jax.train", "TrainState": "gacl_jax.train",
         "evaluate": "gacl_jax.evaluation", "load_policy": "gacl_jax.experiment"}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'gacl_jax' has no attribute {name!r}")


__all__ = ["Config", "ConfigError", "GaclError", "TaskError", "TrainOutput", "TrainState", "envs", "evaluate",
           "load_policy", "make_train", "tasks", "__version__"]
