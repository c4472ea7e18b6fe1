"""benchmarks/ scripts run end to end at tiny sizes (their numbers are not checked: speed is
never asserted), called in-process through their `main(argv)`."""
import argparse
import json
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
def test_env_throughput_nav_row_has_the_lidar_column(tmp_path):
    out = tmp_path / "nav.json"
    scripts.load("env_throughput", "benchmarks").main(["--env", "nav", "--batch", "2", "--steps", "1", "--json", str(out)])
    (row,) = json.loads(out.read_text())["results"]
    assert row["lidar_scans_per_s"] > 0 and row["env_steps_per_s"] > 0 and row["physics_env_steps_per_s"] > 0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 60), st.integers(0, 20)), min_size=0, max_size=12))
def test_trace_union_length_equals_a_brute_force_count(pairs):
    """Integer intervals [s, s + d): the union's length is the number of unit cells covered."""
    summary = scripts.load("trace_summary", "benchmarks")
    intervals = [(float(s), float(s + d)) for s, d in pairs]
    covered = {t for s, d in pairs for t in range(s, s + d)}
    assert summary.union_length(intervals) == len(covered)


def _gpu_like_trace():
    """A GPU process with two streams (a kernel on each overlapping by 2 us, a device-to-host
    copy) and a derived "XLA Ops" line that repeats the kernels; a host thread with a wrapper."""
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 10, "args": {"name": "Stream #14(Compute)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 11, "args": {"name": "Stream #15(MemcpyD2H)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 12, "args": {"name": "XLA Ops"}},
            {"ph": "M", "name": "thread_name", "pid": 2, "tid": 20, "args": {"name": "python"}}]
    x = lambda pid, tid, name, ts, dur: {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": ts, "dur": dur}
    ops = [x(1, 10, "loop_add_fusion_3", 100, 10), x(1, 10, "loop_add_fusion_4", 110, 5), x(1, 10, "gemm.7", 130, 20),
           x(1, 11, "MemcpyDtoH", 148, 4), x(1, 12, "fusion", 100, 10), x(1, 12, "gemm", 130, 20),
           x(2, 20, "PjitFunction", 0, 500)]
    return meta + ops


def test_trace_summary_counts_stream_ops_once_and_their_busy_union():
    summary = scripts.load("trace_summary", "benchmarks")
    s = summary.summarise(_gpu_like_trace(), per=2)
    assert s["devices"] == ["/device:GPU:0"] and s["ops"] == 4 and s["ops_per_unit"] == 2
    # kernels cover [100, 115) and [130, 150); the copy [148, 152) adds 2 us: 37 us of a 52 us span
    assert s["busy_s"] == pytest.approx(37e-6) and s["span_s"] == pytest.approx(52e-6)
    assert s["busy_share"] == pytest.approx(37 / 52) and s["host_syncs"] == 1
    assert [(t["op"], t["count"]) for t in s["top"]] == [("gemm", 1), ("loop_add_fusion", 2), ("MemcpyDtoH", 1)]


def test_trace_summary_counts_no_cpu_bookkeeping_as_ops():
    """The CPU backend's XLA threads also record their executor's and thread pool's bookkeeping
    (as the profiler writes them: a ThunkExecutor span around the ops, ThreadpoolListener
    regions of an op split over threads, a wait on the Slinky pool, "end: ..." markers): only
    the fusion and the dot are ops."""
    summary = scripts.load("trace_summary", "benchmarks")
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 5, "args": {"name": "tf_XLAEigen/123"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 6, "args": {"name": "python"}}]
    x = lambda tid, name, ts, dur: {"ph": "X", "pid": 1, "tid": tid, "name": name, "ts": ts, "dur": dur}
    events = meta + [x(5, "ThunkExecutor::Execute", 0, 100), x(5, "loop_add_fusion.3", 10, 10),
                     x(5, "ThreadpoolListener::StartRegion", 30, 1), x(5, "ThreadpoolListener::Record", 32, 1),
                     x(5, "dot.2", 40, 20), x(5, "ThreadpoolListener::StopRegion", 70, 1),
                     x(5, "SlinkyThreadPool::Await", 75, 3), x(5, "end: loop_add_fusion.3", 80, 1),
                     x(6, "PjitFunction", 0, 200)]
    s = summary.summarise(events)
    assert s["ops"] == 2 and [t["op"] for t in s["top"]] == ["dot", "loop_add_fusion"]
    assert s["busy_s"] == pytest.approx(30e-6)


def test_trace_summary_keeps_only_leaf_events_of_a_thread():
    summary = scripts.load("trace_summary", "benchmarks")
    evs = [{"ts": 0, "dur": 100, "name": "while"}, {"ts": 10, "dur": 5, "name": "a"},
           {"ts": 20, "dur": 50, "name": "inner_while"}, {"ts": 30, "dur": 5, "name": "b"},
           {"ts": 100, "dur": 5, "name": "c"}]
    assert [e["name"] for e in summary.leaves(evs)] == ["a", "b", "c"]


def test_trace_summary_reads_a_cpu_profile_of_a_jitted_loop(tmp_path):
    """The CPU backend has no device process: its XLA executor threads stand in; a 20-step loop
    of one matmul shows at least 20 dot ops."""
    summary = scripts.load("trace_summary", "benchmarks")
    f = jax.jit(lambda x: jax.lax.fori_loop(0, 20, lambda i, y: jnp.tanh(y @ y), x))
    x = jnp.ones((32, 32)) * 0.01
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        f(x).block_until_ready()
    s = summary.summarise(summary.load_events(tmp_path))
    dots = sum(t["count"] for t in s["top"] if "dot" in t["op"] or "fusion" in t["op"])
    assert s["ops"] >= 20 and dots >= 20 and 0 < s["busy_s"] <= s["span_s"] * len(s["devices"])
    with pytest.raises(FileNotFoundError, match="trace.json.gz"):
        summary.load_events(tmp_path / "nothing")


@pytest.mark.slow
def test_cost_split_times_and_counts_every_part(tmp_path):
    """Every part of the nav outer step is timed and traced: the gacl outer step is the 100 %
    the shares are of, and it executes more device ops than the env-step rollout it contains,
    which in turn executes more than its LiDAR scans alone."""
    out = tmp_path / "split.json"
    scripts.load("cost_split", "benchmarks").main([
        "--env", "nav", "--envs", "2", "--rollout-steps", "2", "--repeats", "1", "--preset", "tiny",
        "--trace", str(tmp_path / "traces"), "--json", str(out)])
    parts = {r["part"]: r for r in json.loads(out.read_text())["parts"]}
    assert set(parts) == {"physics", "env step", "sensing (LiDAR scans)", "policy", "ppo update", "vae decode",
                          "outer step (gacl)", "outer step (base)"}
    assert parts["outer step (gacl)"]["share_of_gacl_outer"] == pytest.approx(1.0)
    assert all(r["per_outer_s"] > 0 and r["device_ops"] > 0 for r in parts.values())
    ops = {name: r["device_ops"] for name, r in parts.items()}
    assert ops["outer step (gacl)"] > ops["env step"] > ops["sensing (LiDAR scans)"]


def _census_probe(x):
    """A 7-step scan whose body holds a 3-iteration fori_loop and a data-dependent while_loop."""
    def step(carry, _):
        carry = jax.lax.fori_loop(0, 3, lambda i, c: jnp.sin(c) * (1.0 + i), carry)
        carry = jax.lax.while_loop(lambda c: jnp.max(c) > 2.0, lambda c: c * 0.5, carry)
        return carry, jnp.sum(carry)
    return jax.lax.scan(step, x, None, length=7)


def test_loop_census_counts_the_loops_nested_in_the_rollout_scan():
    """A constructed program: the scan's own body, 3 fori iterations and one predicate check per
    step; every loop carries its call site from the HLO's stack frames."""
    census = scripts.load("loop_census", "benchmarks")
    hlo = jax.jit(_census_probe).lower(jnp.linspace(0.0, 1.0, 64)).compile().as_text()
    roots = census.loop_tree(hlo)
    assert [(loop.trip, sorted(c.trip or 0 for c in loop.children)) for loop in roots] == [(7, [0, 3])]
    assert all("test_benchmarks.py" in loop.source for loop in (roots[0], *roots[0].children))
    assert census.per_step(roots, 7) == {"body_runs": 4, "predicate_checks": 1, "random_bit_loops": 0}
    with pytest.raises(ValueError, match="trip count 5"):
        census.per_step(roots, 5)


@pytest.mark.slow
def test_loop_census_of_the_nav_loop_follows_the_substeps(tmp_path):
    """Base RL on nav: one env step runs the rollout's body, the substeps and the LiDAR's 4-chunk
    head, and checks 2 data-dependent loops (the LiDAR's tail, the episode-start rebuild)."""
    census = scripts.load("loop_census", "benchmarks")
    for substeps in (5, 8):
        out = tmp_path / f"census_{substeps}.json"
        census.main(["--env", "nav", "--method", "base", "--envs", "4", "--rollout-steps", "7",
                     "--set", f"nav.substeps={substeps}", "--json", str(out)])
        result = json.loads(out.read_text())
        assert (result["body_runs"], result["predicate_checks"]) == (1 + substeps + 4, 2)
        assert "navigation.py" in result["tree"] and "lidar.py" in result["tree"]


@pytest.mark.parametrize("patch", sorted(p.name for p in (scripts.ROOT / "benchmarks" / "patches").glob("*.patch")))
def test_benchmark_variant_patches_still_apply_to_the_tree(patch):
    """gpu_bench.sh measures each benchmarks/patches/NAME.patch applied to the working tree
    beside HEAD (`with_patch`): a patch that no longer applies would fail that stage on the card."""
    path = scripts.ROOT / "benchmarks" / "patches" / patch
    result = subprocess.run(["git", "apply", "--check", str(path)], cwd=scripts.ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
