"""The scripts' default XLA flags (the GPU fusion autotuner off and +WHILE command buffers,
`cli.set_xla_defaults`): set when absent, never overriding the user's XLA_FLAGS, skipped on
request and for jaxlib versions not known to have them, read by XLA as meant; on a GPU, training
under +WHILE is bitwise that under XLA's own list; and `import gacl_jax` itself sets nothing and
loads no physics engine or checkpoint library."""
import importlib.metadata
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from gacl_jax import cli

FLAG = "--xla_gpu_experimental_enable_fusion_autotuner"
GRAPHS = "--xla_gpu_enable_command_buffer"


def test_added_once_beside_the_users_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    cli.set_xla_defaults()
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {FLAG}=false {GRAPHS}=+WHILE"


def test_the_users_setting_and_the_opt_out_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"{FLAG}=true")
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"{FLAG}=true {GRAPHS}=+WHILE"
    monkeypatch.setenv("XLA_FLAGS", f"{GRAPHS}=-WHILE")
    cli.set_xla_defaults()
    assert os.environ["XLA_FLAGS"] == f"{GRAPHS}=-WHILE {FLAG}=false"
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


def _command_buffer_types(xla_flags: str) -> set[str]:
    """The command-buffer types XLA's debug options hold in a fresh interpreter under these
    XLA_FLAGS, after `cli.set_xla_defaults` (XLA parses the flags once per process, on any
    backend)."""
    code = ("from gacl_jax import cli; cli.set_xla_defaults(); from jax._src.lib import xla_client as xc; "
            "o = xc.CompileOptions(); print(o.executable_build_options.debug_options)")  # hold o: see RESULTS.md
    env = {**os.environ, "XLA_FLAGS": xla_flags, "JAX_PLATFORMS": "cpu"}
    env.pop("GACL_JAX_XLA_DEFAULTS", None)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    return {line.split(":")[1].strip() for line in out.splitlines() if line.startswith("xla_gpu_enable_command_buffer:")}


def test_xla_reads_while_added_to_its_own_list_and_minus_while_as_its_list():
    xla_own = _command_buffer_types(f"{GRAPHS}=-WHILE")
    assert "FUSION" in xla_own and "WHILE" not in xla_own
    assert _command_buffer_types("") == xla_own | {"WHILE"}


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="command buffers exist on GPUs alone "
                    "(benchmarks/perf_call.sh's stage while_unchanged runs this on the card)")
def test_while_command_buffers_leave_training_bitwise_unchanged(tmp_path):
    """GACL (student, antagonist, teacher, VAE decode: every loop kind the library has) for 3
    outer steps, under XLA's own command-buffer list twice (is the card reproducible at all?) and
    under +WHILE: every leaf of the final state and every metric the same, bit for bit."""
    code = ("import sys, jax, numpy as np, gacl_jax as gj; from gacl_jax import cli; cli.set_xla_defaults(); "
            "cfg = gj.Config.preset('nav', 'tiny', method='gacl', reference_size=16, num_outer_steps=3); "
            "ref = gj.tasks.reference.generated_reference(jax.random.PRNGKey(3), 16, cfg.barn); "
            "out = jax.jit(gj.make_train(cfg, reference=ref))(jax.random.PRNGKey(0)); "
            "np.savez(sys.argv[1], *[np.asarray(x) for x in jax.tree.leaves((out.state, out.metrics))])")
    runs = {}
    for name, graphs in (("xla_own", "-WHILE"), ("xla_own_again", "-WHILE"), ("while", "+WHILE")):
        env = {**os.environ, "XLA_FLAGS": f"{GRAPHS}={graphs}"}
        subprocess.run([sys.executable, "-c", code, str(tmp_path / name)], env=env, check=True)
        with np.load(tmp_path / f"{name}.npz") as f:
            runs[name] = [f[k] for k in sorted(f.files, key=lambda k: int(k.split("_")[1]))]
    for name in ("xla_own_again", "while"):
        assert len(runs[name]) == len(runs["xla_own"])
        differ = [i for i, (a, b) in enumerate(zip(runs["xla_own"], runs[name])) if not np.array_equal(a, b, equal_nan=True)]
        assert not differ, f"{name}: {len(differ)} of {len(runs[name])} leaves differ from XLA's own list's run"


def test_importing_the_package_sets_nothing_and_stays_light():
    """In a fresh interpreter: XLA_FLAGS untouched, and neither mujoco nor orbax imported by
    `import gacl_jax` and a Config (they come with the first env or checkpoint)."""
    code = ("import os, sys; import gacl_jax as gj; gj.Config.preset('quadruped', 'tiny'); "
            "print(os.environ.get('XLA_FLAGS', '<unset>')); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'mujoco', 'orbax', 'brax'}))")
    env = {k: x for k, x in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.splitlines() == ["<unset>", "[]"]
