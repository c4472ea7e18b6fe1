"""What the command-line scripts (experiments/*.py, benchmarks/*.py) share: the library's XLA
defaults, the library's errors as one line, and argparse types that check numbers while the
arguments are parsed, before any work starts.

    @cli.entry_point
    def main(argv=None) -> int: ...

    p.add_argument("--seeds", type=cli.positive_int, default=1)

    if __name__ == "__main__":
        cli.set_xla_defaults()
        sys.exit(main())
"""
from __future__ import annotations

import argparse
import functools
import importlib.metadata
import inspect
import math
import os
import pathlib
import sys

from gacl_jax.validation import GaclError

# The library's XLA defaults, each set only where the user's XLA_FLAGS leaves its flag out, and
# only for the jaxlib versions known to have the flags (an unknown flag in XLA_FLAGS is fatal):
# - XLA's GPU fusion autotuner (on by default) compiles the batched LiDAR reduction of the nav
#   env for minutes at >= 1024 envs (benchmarks/RESULTS.md), so it is turned off.
# - XLA runs straight-line fusions as CUDA graphs but leaves each `while` iteration to the host;
#   at the paper's 128 envs the loops are latency-bound, and whole loops as graphs (+WHILE, added
#   to XLA's own list) are faster for Base RL and GACL alike (RESULTS.md, issue 28). The graphs
#   launch the same kernels: on a GPU, tests/test_xla_defaults.py holds training to bitwise the
#   same results. `--xla_gpu_enable_command_buffer=-WHILE` in XLA_FLAGS keeps XLA's own list.
XLA_DEFAULTS = {
    "--xla_gpu_experimental_enable_fusion_autotuner": "false",
    "--xla_gpu_enable_command_buffer": "+WHILE",
}


def set_xla_defaults() -> None:
    """Add each of `XLA_DEFAULTS` (the fusion autotuner off, +WHILE command buffers) to
    $XLA_FLAGS whose flag the user did not set, unless GACL_JAX_XLA_DEFAULTS=0 or jaxlib is outside
    the versions known to have them. Scripts call it before their first computation (jax reads
    XLA_FLAGS once, when its backend starts); a notebook calls it before its first jax operation."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("GACL_JAX_XLA_DEFAULTS") == "0":
        return
    try:
        jaxlib = tuple(int(x) for x in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return
    if (0, 10) <= jaxlib <= (0, 11):
        added = [f"{flag}={value}" for flag, value in XLA_DEFAULTS.items() if flag not in flags]
        os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()


def entry_point(main):
    """`main(argv)` of a script, with the library's own errors (`gacl_jax.GaclError`: a bad config,
    task, file, checkpoint or run folder, a run that went non-finite) ending it as one line on
    stderr, `<script>: <error class>: <message>`, and exit status 1 (`SystemExit`). Any other
    exception keeps its traceback: it is a bug. Output piped into a reader that stops early
    (`| head`) ends the script quietly."""
    script = pathlib.Path(inspect.getfile(main)).name

    @functools.wraps(main)
    def wrapped(argv=None):
        try:
            return main(argv)
        except GaclError as e:
            raise SystemExit(f"{script}: {type(e).__name__}: {e}") from None
        except BrokenPipeError:  # its reader left (`| head`): stop quietly, as a Unix tool does
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # (the Python docs' recipe)
            raise SystemExit(1) from None

    return wrapped


def _bounded_number(kind: type, allow_zero: bool):
    """argparse type: text -> kind (int, or a finite float) > 0, or >= 0 where allow_zero
    (argparse's error names the flag)."""
    bound = ">= 0" if allow_zero else "> 0"
    noun = "an integer" if kind is int else "a number"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {noun} {bound}, got {text!r}") from None
        if kind is int and not (value >= 0 if allow_zero else value > 0):
            raise argparse.ArgumentTypeError(f"must be an integer {bound}, got {value}")
        if kind is float and not (math.isfinite(value) and (value >= 0 if allow_zero else value > 0)):
            raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text}")
        return value

    parse.__name__ = ("non_negative_" if allow_zero else "positive_") + kind.__name__
    return parse


positive_int = _bounded_number(int, allow_zero=False)
non_negative_int = _bounded_number(int, allow_zero=True)
positive_float = _bounded_number(float, allow_zero=False)
non_negative_float = _bounded_number(float, allow_zero=True)
