"""The curriculum methods by name: what `Config.method` may be, and how train.py builds one.

    registry.get("gacl").build(cfg, domain, vae_params, verbose) -> Curriculum
    registry.names()                                             -> every registered name
    registry.register(base.Method("mine", build))                -> a method of one's own

The built-in methods are those of curriculum/methods.py and curriculum/plr.py, in that order.
A method registered later (a user's, or a test's) is a valid `Config.method` from then on in
this process; a config naming it cannot be loaded where it is not registered.
"""
from __future__ import annotations

from gacl_jax import validation as v
from gacl_jax.curriculum import base, methods, plr

_METHODS: dict[str, base.Method] = {}


def register(method: base.Method) -> base.Method:
    """Add `method` under method.name (ConfigError if the name is taken); returns it."""
    v.require(isinstance(method, base.Method), "method", f"must be a curriculum.base.Method, got {method!r}")
    v.require(isinstance(method.name, str) and method.name.isidentifier(), "method",
              f"a method's name must be an identifier, got {method.name!r}")
    v.require(method.name not in _METHODS, "method", f"{method.name!r} is registered already")
    _METHODS[method.name] = method
    return method


def get(name: str) -> base.Method:
    """The method registered as `name`; ConfigError naming `method` (and the known ones) otherwise."""
    v.one_of("method", name, names())
    return _METHODS[name]


def names() -> tuple[str, ...]:
    """Every registered method's name, built-ins first, in registration order."""
    return tuple(_METHODS)


for _method in (*methods.METHODS, *plr.METHODS):
    register(_method)
