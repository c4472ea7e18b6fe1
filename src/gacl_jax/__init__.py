"""gacl-jax: Grounded Adaptive Curriculum Learning for robots, end to end in JAX and MJX.

    import jax, gacl_jax as gj
    cfg = gj.Config.preset("nav", "quick")
    train = gj.make_train(cfg)
    out = jax.jit(train)(jax.random.key(0))
    report = gj.evaluate(cfg, out.state, jax.random.key(1))

Importing the package changes no global state (environment variables, jax settings) and loads
neither MuJoCo nor orbax: the training stack, the envs and the tasks are imported on first use.
The command-line scripts set the library's XLA defaults themselves (`cli.set_xla_defaults`).
"""
import importlib

from gacl_jax.config import Config
from gacl_jax.validation import ConfigError, GaclError, TaskError

__version__ = "0.1.0"

_LAZY = {"make_train": "gacl_jax.train", "TrainOutput": "gacl_jax.train", "TrainState": "gacl_jax.train",
         "evaluate": "gacl_jax.evaluation", "load_policy": "gacl_jax.experiment"}
_SUBMODULES = ("domains", "envs", "tasks")


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _SUBMODULES:
        return importlib.import_module(f"gacl_jax.{name}")
    raise AttributeError(f"module 'gacl_jax' has no attribute {name!r}")


__all__ = ["Config", "ConfigError", "GaclError", "TaskError", "TrainOutput", "TrainState", "domains", "envs",
           "evaluate", "load_policy", "make_train", "tasks", "__version__"]
