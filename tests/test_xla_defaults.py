"""gacl_jax's default XLA flag (the GPU fusion autotuner off): set when absent, never overriding
the user's XLA_FLAGS, skipped on request and for jaxlib versions not known to have the flag."""
import importlib.metadata
import os

import gacl_jax

FLAG = "--xla_gpu_experimental_enable_fusion_autotuner"


def test_added_once_beside_the_users_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    gacl_jax._set_xla_defaults()
    gacl_jax._set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {FLAG}=false"


def test_the_users_setting_and_the_opt_out_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"{FLAG}=true")
    gacl_jax._set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"{FLAG}=true"
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("GACL_JAX_XLA_DEFAULTS", "0")
    gacl_jax._set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == ""


def test_unknown_jaxlib_versions_are_left_alone(monkeypatch):
    """An unknown flag in XLA_FLAGS is fatal, so a jaxlib outside the checked range gets none."""
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.delenv("GACL_JAX_XLA_DEFAULTS", raising=False)
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.13.0")
    gacl_jax._set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == ""
