"""benchmarks/ scripts run end to end at tiny sizes (their numbers are not checked: speed is
never asserted), called in-process through their `main(argv)`."""
import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gacl_jax as gj
import scripts
from gacl_jax.envs import lidar


def test_train_throughput_compare_plain_needs_devices():
    with pytest.raises(SystemExit):
        scripts.load("train_throughput", "benchmarks").main(["--compare-plain"])


@pytest.mark.parametrize("item", ["nav.collision=bogus", "nav.no_such_field=1", "nav.collision"])
def test_train_throughput_rejects_bad_overrides_before_compiling(item, capsys):
    with pytest.raises(SystemExit):
        scripts.load("train_throughput", "benchmarks").main(["--set", item])
    err = capsys.readouterr().err
    assert item.split("=")[0] in err or "FIELD=VALUE" in err


@pytest.mark.slow
def test_train_throughput_times_the_one_device_mesh_beside_the_plain_program(tmp_path):
    """--devices 1 --compare-plain: one row of the plain program, one of the sharded one, in
    that order, and the sharded row's chunk-time ratio to the plain one; --trace profiles each."""
    out = tmp_path / "rows.json"
    scripts.load("train_throughput", "benchmarks").main([
        "--env", "nav", "--methods", "base", "--envs", "4", "--rollout-steps", "4", "--outer-steps", "1",
        "--repeats", "1", "--devices", "1", "--compare-plain", "--set", "nav.collision=scene", "--json", str(out),
        "--trace", str(tmp_path / "traces")])
    plain, sharded = json.loads(out.read_text())
    for row in (plain, sharded):  # one traced chunk each, in its own folder
        assert row["profile"]["ops_per_unit"] == row["profile"]["ops"] > 100
    assert sorted(p.name for p in (tmp_path / "traces").iterdir()) == ["base_4_1", "base_4_plain"]
    assert plain["overrides"] == sharded["overrides"] == {"nav.collision": "scene"}
    assert (plain["num_devices"], sharded["num_devices"]) == (None, 1)
    assert sharded["vs_plain"] == pytest.approx(sharded["chunk_s_median"] / plain["chunk_s_median"])
    assert sharded["sps_student"] == pytest.approx(4 * 4 / sharded["chunk_s_median"])


@pytest.mark.slow
def test_train_throughput_program_memory_is_each_rows_own_and_grows_with_seeds():
    """program_gib (XLA's memory analysis of the chunk) holds at least the train state it is
    given, and two seeds need more than one. (Not at most twice: on the CPU at this size the
    vmapped program keeps about one more copy of each seed's train state as temporaries than
    the one-seed program, which updates it in place: 2.7 MiB temporaries for one seed, 15.1
    for two, 30.2 for four.)"""
    import gacl_jax as gj
    from gacl_jax.experiment import over_seeds

    bench = scripts.load("train_throughput", "benchmarks")
    rows = [bench.measure("nav", "base", 4, 4, 1, 1, seeds) for seeds in (2, 1)]  # the larger first
    train = gj.make_train(gj.Config.preset("nav", "paper", method="base", num_envs=4, rollout_steps=4))
    for row, seeds in zip(rows, (2, 1)):
        state = jax.eval_shape(over_seeds(train.init, seeds), jax.random.split(jax.random.PRNGKey(0), seeds))
        state_gib = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state)) / 2**30
        assert row["program_gib"] >= state_gib, (row["program_gib"], state_gib)
    assert rows[1]["program_gib"] < rows[0]["program_gib"]


@pytest.mark.slow
def test_ppo_vs_brax_runs_both_trainers_on_the_same_batch(tmp_path):
    """Both sides evaluated at the same env-step counts; the target return is reached by both."""
    out = tmp_path / "side_by_side.json"
    scripts.load("ppo_vs_brax", "benchmarks").main([
        "--env", "nav", "--preset", "tiny", "--outer-steps", "2", "--evals", "3", "--eval-tasks", "4",
        "--json", str(out)])
    result = json.loads(out.read_text())
    steps = [[pt["env_steps"] for pt in result[side]["curve"]] for side in ("ours", "brax")]
    assert steps[0] == steps[1] and len(steps[0]) == 3 and steps[0][0] == 0
    for side in ("ours", "brax"):
        assert result[side]["sps"] > 0 and result[side]["time_to_target_s"] is not None


def test_env_throughput_variants_parse_against_the_env_config():
    bench = scripts.load("env_throughput", "benchmarks")
    assert bench.parse_variant("substeps=4", "nav") == {"substeps": 4}
    assert bench.parse_variant("contacts=feet,kp=30.5", "quadruped") == {"contacts": "feet", "kp": 30.5}
    for text, env, match in (("contacts=feet", "nav", "NavEnvConfig"),
                             ("substeps=2", "nav", "nav.substeps"),
                             ("ls_iterations=1.5", "quadruped", "quadruped.ls_iterations"),
                             ("kp", "quadruped", "FIELD=VALUE")):
        with pytest.raises(argparse.ArgumentTypeError, match=match):
            bench.parse_variant(text, env)


@pytest.mark.slow
def test_env_throughput_times_each_quadruped_variant(tmp_path):
    bench = scripts.load("env_throughput", "benchmarks")
    out = tmp_path / "env.json"
    bench.main(["--env", "quadruped", "--variant", "contacts=feet,solver_iterations=1", "--batch", "2",
                "--steps", "1", "--json", str(out)])
    (row,) = json.loads(out.read_text())["results"]
    assert row["env"] == "quadruped[contacts=feet,solver_iterations=1]" and row["n_contacts"] == 24
    assert row["env_steps_per_s"] > 0 and row["physics_env_steps_per_s"] > 0
    for bad in (["--env", "nav", "--variant", "contacts=feet"], ["--env", "quadruped", "--variant", "contact=feet"],
                ["--env", "quadruped", "--variant", "solver_iterations=0"]):
        with pytest.raises(SystemExit):
            bench.main(bad)


def test_vae_quality_sweep(barn_npz, tmp_path, capsys):
    """vae_quality: two settings of a --sweep on top of --set overrides give one line and one
    result each, with the overrides applied and every score in range."""
    vq = scripts.load("vae_quality", "benchmarks")
    out = tmp_path / "vq.json"
    results = vq.main(["--set", "steps=2", "log_every=2", "widths=4/8", "hidden=16", "latent_dim=8", "batch_size=4",
                       "kl_warmup_steps=0", "data=reference+generator", "extra_tasks=4", "--sweep", "beta=0.5,0.05", "--prior", "4",
                       "--held-out", "4", "--data", str(barn_npz), "--json", str(out)])
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("beta=")]
    assert [line.split(":")[0] for line in lines] == ["beta=0.5", "beta=0.05"]
    saved = json.loads(out.read_text())["results"]
    assert [r["vae"]["beta"] for r in saved] == [0.5, 0.05] == [r["setting"]["beta"] for r in results]
    for r in saved:
        assert r["vae"]["widths"] == [4, 8] and r["vae"]["steps"] == 2
        for name in ("iou", "iou_best", "iou_train", "prior_solvable", "prior_replaced", "prior_density", "d_nav_ks"):
            assert 0.0 <= r[name] <= 1.0, name
        assert r["iou_best"] >= r["iou"]  # the default threshold is on the searched grid
        assert r["prior_replaced"] <= 1.0 - r["prior_solvable"] + 1e-9
    with pytest.raises(SystemExit, match="unknown VAEConfig field 'betta'"):
        vq.parse_assignments(["betta=0.1"], many=True)


def test_env_throughput_times_the_lidar_it_reports():
    """The nav row's LiDAR column times exactly the env's scans: the timed program's total equals
    720-beam scans of the same scenes from the same jittered poses, done directly."""
    bench = scripts.load("env_throughput", "benchmarks")
    env = gj.envs.make("nav")
    tasks = env.sample_target_tasks(jax.random.key(0), 2)
    scenes, poses = jax.jit(jax.vmap(env.scene))(tasks.grid), tasks.start
    key = jax.random.key(2)
    total = bench.lidar_rollout(env, 2)(scenes, poses, key)
    scan = jax.jit(jax.vmap(lidar.scan))
    expected = sum(float(jnp.sum(scan(scenes, poses + jax.random.uniform(k, poses.shape, minval=-0.05, maxval=0.05))))
                   for k in jax.random.split(key, 2))
    np.testing.assert_allclose(float(total), expected, rtol=1e-5)


@pytest.mark.slow
def test_env_throughput_nav_row_has_the_lidar_column_and_its_profiles(tmp_path):
    """The nav row times the LiDAR alone; --trace profiles the env and LiDAR rollouts, and the
    LiDAR's device time is found in lidar.py's lines, the env's in the env's and MJX's."""
    out = tmp_path / "nav.json"
    scripts.load("env_throughput", "benchmarks").main(["--env", "nav", "--batch", "2", "--steps", "1", "--json", str(out),
                                                       "--trace", str(tmp_path / "traces")])
    (row,) = json.loads(out.read_text())["results"]
    assert row["lidar_scans_per_s"] > 0 and row["env_steps_per_s"] > 0 and row["physics_env_steps_per_s"] > 0
    lidar_lines = [t for t in row["lidar_profile"]["top_sources"] if t["source"].startswith("envs/lidar.py:")]
    assert sum(t["share"] for t in lidar_lines) > 0.5
    env_files = {t["source"].split(":")[0] for t in row["env_profile"]["top_sources"]}
    assert "envs/lidar.py" in env_files and env_files & {"envs/navigation.py", "_src/smooth.py", "_src/forward.py"}


def test_device_stack_imports_without_the_gl_wheels_left_out_of_the_carry():
    """device_prelude.sh's wheels lack pyopengl, glfw, and TFP's NumPy substrate and TF modules
    (device_wheels.py): mujoco, mjx, brax's PPO, distrax and both envs must import and build
    without them (mujoco's renderer imports are optional)."""
    import subprocess
    import sys

    code = ("import sys\nsys.modules['OpenGL'] = sys.modules['glfw'] = None\n"
            "for gone in ('substrates.numpy', 'python.distributions', 'python.bijectors', 'python.math'):\n"
            "    sys.modules['tensorflow_probability.' + gone] = None\n"  # stripped too
            "import distrax, mujoco, brax.training.agents.ppo.train\nfrom mujoco import mjx\n"
            "import gacl_jax as gj\nfrom gacl_jax import envs\n"
            "for name in ('nav', 'quadruped'): envs.make(name)\nprint('ok')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]


def _tracked_size() -> int:
    """Bytes of the checkout's tracked files (what the device copies besides the carried paths);
    skips the test outside a git checkout."""
    import subprocess

    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=scripts.ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return sum((scripts.ROOT / n).stat().st_size for n in names.decode().split("\0") if n and (scripts.ROOT / n).is_file())


def test_tracked_tree_leaves_room_for_the_device_wheels():
    """What travels to the device (tracked files plus the carried wheels and maps: 14.6 MiB once
    benchmarks/device_wheels.py has slimmed them) must stay under its 64 MiB: the committed data and
    kept policies may use at most 48 MiB."""
    size = _tracked_size()
    assert size < 48 * 2**20, f"tracked files take {size / 2**20:.1f} MiB: gzip data or keep fewer policies"


def test_every_rows_kept_students_to_come_still_fit_the_tracked_tree_limit():
    """protocol.keeps_students: the committed tree, plus the kept students of every planned row
    still to run (each the size of a committed folder of its env), stays under the limit above."""
    protocol = scripts.load("protocol")
    size = _tracked_size()
    policies = scripts.ROOT / "benchmarks" / "data" / "policies"
    per_env = {env: max(sum(f.stat().st_size for f in folder.iterdir()) for folder in policies.glob(f"{env}-*"))
               for env in ("nav", "quadruped")}
    to_come = [(env, method) for env, reference, budget, method in protocol.planned_runs()
               if protocol.keeps_students(budget, method) and not (policies / f"{env}-{reference}-{budget}-{method}").is_dir()]
    assert ("quadruped", "gacl") in to_come or (policies / "quadruped-generated250-student-gacl").is_dir()
    assert not any(method in protocol.OTHERS for _, method in to_come)
    total = size + sum(per_env[env] for env, _ in to_come)
    assert total < 48 * 2**20, f"with the students of {to_come} the tree would take {total / 2**20:.1f} MiB"


def test_kept_students_are_tables_i_and_ii_rows_at_equal_student_steps():
    protocol = scripts.load("protocol")
    for method in protocol.MAIN + protocol.ABLATIONS:
        assert protocol.keeps_students("student", method)
        assert not protocol.keeps_students("total", method)
        assert not protocol.keeps_students("student", method, base_seed=1)
        assert not protocol.keeps_students("student", method, tag="kl005")
    assert not any(protocol.keeps_students("student", method) for method in protocol.OTHERS)


def _wheel(folder, name, files):
    """A minimal wheel `name` (dist-version) holding `files` {path: text}, with METADATA, WHEEL and a
    RECORD listing every file, as pip builds them."""
    import zipfile

    dist, version = name.split("-")
    info = f"{dist}-{version}.dist-info"
    files = {**files, f"{info}/METADATA": f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n",
             f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n"}
    record = "".join(f"{path},,\n" for path in files) + f"{info}/RECORD,,\n"
    path = folder / f"{name}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as wheel:
        for member, text in {**files, f"{info}/RECORD": record}.items():
            wheel.writestr(member, text)
    return path


def test_device_wheels_strips_only_what_the_device_never_imports_and_pip_installs_the_rest(tmp_path):
    import subprocess
    import sys
    import zipfile

    device_wheels = scripts.load("device_wheels", "benchmarks")
    house = tmp_path / "whl"
    house.mkdir()
    mjx = _wheel(house, "mujoco_mjx-4.2.0", {"mujoco/mjx/__init__.py": "X = 1\n",
                                             "mujoco/mjx/test_data/model.xml": "<mujoco/>",
                                             "mujoco/mjx/test_data/assets/mesh.stl": "solid"})
    core = _wheel(house, "mujoco_core-4.2.0", {"mujoco/__init__.py": "", "mujoco/doc/index.rst": "",
                                               "mujoco/include/mujoco/mujoco.h": "", "mujoco/specs_test.py": "",
                                               "mujoco/plugin/libelasticity.so": "", "mujoco/rendering/a_test.py": ""})
    tfp = _wheel(house, "tfp_nightly-0.26.0", {
        "tensorflow_probability/__init__.py": "", "tensorflow_probability/python/__init__.py": "",
        "tensorflow_probability/python/version.py": "", "tensorflow_probability/python/internal/backend/jax/ops.py": "",
        "tensorflow_probability/python/distributions/normal.py": "",
        "tensorflow_probability/python/experimental/util/deferred_module.py": "",
        "tensorflow_probability/substrates/jax/__init__.py": "",
        "tensorflow_probability/substrates/jax/distributions/normal.py": "",
        "tensorflow_probability/substrates/numpy/__init__.py": ""})
    kept = _wheel(house, "brax-0.14.2", {"brax/__init__.py": "", "brax/test_data/keep.xml": "<x/>"})
    for gl in ("glfw-2.9.0", "mujoco_studio-4.2.0", "pyopengl-3.1.9"):
        _wheel(house, gl, {f"{gl.split('-')[0]}/__init__.py": ""})
    untouched = kept.read_bytes()

    device_wheels.main([str(house)])
    assert sorted(p.name.split("-")[0] for p in house.glob("*.whl")) == ["brax", "mujoco_core", "mujoco_mjx", "tfp_nightly"]
    assert kept.read_bytes() == untouched  # a wheel with nothing to strip is left as it was
    with zipfile.ZipFile(mjx) as wheel:
        names = wheel.namelist()
        record = wheel.read("mujoco_mjx-4.2.0.dist-info/RECORD").decode()
    assert "mujoco/mjx/__init__.py" in names and not any("test_data" in n for n in names)
    assert "test_data" not in record and "mujoco/mjx/__init__.py,," in record
    with zipfile.ZipFile(core) as wheel:  # docs, headers and top-level tests go; plugins and nested names stay
        assert sorted(n for n in wheel.namelist() if not n.startswith("mujoco_core")) == [
            "mujoco/__init__.py", "mujoco/plugin/libelasticity.so", "mujoco/rendering/a_test.py"]
    with zipfile.ZipFile(tfp) as wheel:  # the JAX substrate and the internals it imports stay
        assert sorted(n for n in wheel.namelist() if not n.startswith("tfp_nightly")) == [
            "tensorflow_probability/__init__.py", "tensorflow_probability/python/__init__.py",
            "tensorflow_probability/python/internal/backend/jax/ops.py", "tensorflow_probability/python/version.py",
            "tensorflow_probability/substrates/jax/__init__.py",
            "tensorflow_probability/substrates/jax/distributions/normal.py"]
    slimmed = {p: p.read_bytes() for p in house.glob("*.whl")}
    device_wheels.main([str(house)])
    assert {p: p.read_bytes() for p in house.glob("*.whl")} == slimmed  # again: nothing changes

    site = tmp_path / "site"  # device_prelude.sh's install of the stripped wheels
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--no-compile",
                    "--target", str(site), *map(str, slimmed)], check=True, capture_output=True)
    assert (site / "mujoco/mjx/__init__.py").read_text() == "X = 1\n"
    assert not (site / "mujoco/mjx/test_data").exists() and (site / "brax/test_data/keep.xml").exists()


def test_device_wheels_names_the_missing_wheelhouse(tmp_path, capsys):
    device_wheels = scripts.load("device_wheels", "benchmarks")
    with pytest.raises(SystemExit, match="no wheels.*gpu-wheelhouse.sh"):
        device_wheels.main([str(tmp_path)])
