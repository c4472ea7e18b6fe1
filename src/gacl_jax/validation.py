"""Errors and checks shared by configs and public entry points (no JAX here: runs before jit)."""
from __future__ import annotations

import math


class GaclError(Exception):
    """Base of the library's own errors (bad input, a bad file or run folder, a failed run): the
    message says what is wrong, so a command line shows it as one line (`gacl_jax.cli`)."""


class ConfigError(GaclError, ValueError):
    """A config value is wrong; the message names the field."""


class TaskError(GaclError, ValueError):
    """A task (map or heightmap) given to the library is malformed; the message says how."""


def require(condition: bool, field: str, message: str) -> None:
    """Raise `ConfigError` naming `field` unless `condition` holds."""
    if not condition:
        raise ConfigError(f"{field}: {message}")


def positive(field: str, value, integer: bool = False) -> None:
    """`value` must be a finite number > 0 (an int when `integer`)."""
    if integer:
        require(isinstance(value, int) and not isinstance(value, bool), field, f"must be an integer, got {value!r}")
    else:
        require(isinstance(value, (int, float)) and not isinstance(value, bool), field, f"must be a number, got {value!r}")
        require(math.isfinite(value), field, f"must be finite, got {value!r}")
    require(value > 0, field, f"must be > 0, got {value!r}")


def non_negative(field: str, value) -> None:
    """`value` must be a finite number >= 0."""
    require(isinstance(value, (int, float)) and not isinstance(value, bool), field, f"must be a number, got {value!r}")
    require(math.isfinite(value) and value >= 0, field, f"must be finite and >= 0, got {value!r}")


def in_range(field: str, value, low: float, high: float) -> None:
    """`value` must be a number in the closed interval [low, high]."""
    require(isinstance(value, (int, float)) and not isinstance(value, bool), field, f"must be a number, got {value!r}")
    require(low <= value <= high, field, f"must be in [{low}, {high}], got {value!r}")


def one_of(field: str, value, choices) -> None:
    """`value` must be one of `choices`."""
    require(value in choices, field, f"must be one of {tuple(choices)}, got {value!r}")
