"""The scripts' default XLA flag (the GPU fusion autotuner off, `cli.set_xla_defaults`): set when
absent, never overriding the user's XLA_FLAGS, skipped on request and for jaxlib versions not
known to have the flag; and `import gacl_jax` itself sets nothing and loads no physics engine
or checkpoint library."""
import importlib.metadata
import os
import subprocess
import sys

from gacl_jax import cli

FLAG = "--xla_gpu_experimental_enable_fusion_autotuner"


def test_added_once_beside_the_users_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    cli.set_xla_defaults()
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {FLAG}=false"


def test_the_users_setting_and_the_opt_out_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"{FLAG}=true")
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"{FLAG}=true"
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("GACL_JAX_XLA_DEFAULTS", "0")
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == ""


def test_unknown_jaxlib_versions_are_left_alone(monkeypatch):
    """An unknown flag in XLA_FLAGS is fatal, so a jaxlib outside the checked range gets none."""
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.delenv("GACL_JAX_XLA_DEFAULTS", raising=False)
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.13.0")
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == ""


def test_importing_the_package_sets_nothing_and_stays_light():
    """In a fresh interpreter: XLA_FLAGS untouched, and neither mujoco nor orbax imported by
    `import gacl_jax` and a Config (they come with the first env or checkpoint)."""
    code = ("import os, sys; import gacl_jax as gj; gj.Config.preset('quadruped', 'tiny'); "
            "print(os.environ.get('XLA_FLAGS', '<unset>')); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'mujoco', 'orbax', 'brax'}))")
    env = {k: x for k, x in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.splitlines() == ["<unset>", "[]"]
