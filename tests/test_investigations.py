"""benchmarks/investigations/ tools (trace summary, cost split, loop census, variant patches):
investigation tooling, not what a user runs, so the whole module is -m slow."""
import json
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import scripts

pytestmark = pytest.mark.slow
FOLDER = "benchmarks/investigations"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 60), st.integers(0, 20)), min_size=0, max_size=12))
def test_trace_union_length_equals_a_brute_force_count(pairs):
    """Integer intervals [s, s + d): the union's length is the number of unit cells covered."""
    summary = scripts.load("trace_summary", FOLDER)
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
    summary = scripts.load("trace_summary", FOLDER)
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
    summary = scripts.load("trace_summary", FOLDER)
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
    summary = scripts.load("trace_summary", FOLDER)
    evs = [{"ts": 0, "dur": 100, "name": "while"}, {"ts": 10, "dur": 5, "name": "a"},
           {"ts": 20, "dur": 50, "name": "inner_while"}, {"ts": 30, "dur": 5, "name": "b"},
           {"ts": 100, "dur": 5, "name": "c"}]
    assert [e["name"] for e in summary.leaves(evs)] == ["a", "b", "c"]


def test_trace_summary_reads_a_cpu_profile_of_a_jitted_loop(tmp_path):
    """The CPU backend has no device process: its XLA executor threads stand in; a 20-step loop
    of one matmul shows at least 20 dot ops."""
    summary = scripts.load("trace_summary", FOLDER)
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


def _two_lines(x):
    y = jnp.tanh(x @ x)  # the matmul line
    return jnp.sum(jnp.sin(y) * y, axis=0)  # the elementwise-and-reduce line


def test_trace_summary_attributes_device_time_to_source_lines(tmp_path):
    """hlo_sources maps a compiled module's instructions to the Python lines that made them, and
    by_source sums a CPU profile's ops per line: both lines of `_two_lines` get time, and
    nearly all of it goes to lines of this file."""
    summary = scripts.load("trace_summary", FOLDER)
    x = jnp.ones((256, 256)) * 0.01
    compiled = jax.jit(_two_lines).lower(x).compile()
    sources = summary.hlo_sources(compiled.as_text())
    lines = {where.split(" ")[0] for where in sources.values()}
    here = {line for line in lines if line.startswith("tests/test_investigations.py:")}
    assert len(here) >= 2, sources
    compiled(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        compiled(x).block_until_ready()
    events = summary.load_events(tmp_path)
    ranked = summary.by_source(events, sources)
    ours = [r for r in ranked if r["source"].startswith("tests/test_investigations.py:")]
    assert len(ours) >= 2 and sum(r["share"] for r in ours) > 0.5
    assert summary.summarise(events, top=3, sources=sources)["top_sources"] == summary.by_source(events, sources, 3)
    assert "by source line" in summary.format_summary(summary.summarise(events, sources=sources))


def test_trace_summary_finds_gpu_kernels_by_their_fusion_names():
    """A GPU kernel is named after its fusion with '.' written '_' (or carries the instruction in
    its hlo_op argument): both find the instruction's line; unknown ops sum under "(other)"."""
    summary = scripts.load("trace_summary", FOLDER)
    sources = {"loop_add_fusion.3": "envs/lidar.py:10 (scan)", "gemm.7": "agents/ppo.py:20 (act)"}
    trace = _gpu_like_trace()
    for e in trace:
        if e.get("name") == "gemm.7":  # a library kernel: its own name, the instruction in hlo_op
            e["name"], e["args"] = "sm90_xmma_gemm_f32f32_tn", {"hlo_op": "gemm.7"}
    ranked = {r["source"]: (r["count"], r["s"]) for r in summary.by_source(trace, sources)}
    assert ranked["agents/ppo.py:20 (act)"] == (1, pytest.approx(20e-6))
    assert ranked["envs/lidar.py:10 (scan)"] == (1, pytest.approx(10e-6))  # loop_add_fusion_3
    assert ranked["(other)"] == (2, pytest.approx(9e-6))  # loop_add_fusion_4 and the copy


def test_cost_split_times_and_counts_every_part(tmp_path):
    """Every part of the nav outer step is timed and traced: the gacl outer step is the 100 %
    the shares are of, and it executes more device ops than the env-step rollout it contains,
    which in turn executes more than its LiDAR scans alone."""
    out = tmp_path / "split.json"
    scripts.load("cost_split", FOLDER).main([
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
    census = scripts.load("loop_census", FOLDER)
    hlo = jax.jit(_census_probe).lower(jnp.linspace(0.0, 1.0, 64)).compile().as_text()
    roots = census.loop_tree(hlo)
    assert [(loop.trip, sorted(c.trip or 0 for c in loop.children)) for loop in roots] == [(7, [0, 3])]
    assert all("test_investigations.py" in loop.source for loop in (roots[0], *roots[0].children))
    assert census.per_step(roots, 7) == {"body_runs": 4, "predicate_checks": 1, "random_bit_loops": 0}
    with pytest.raises(ValueError, match="trip count 5"):
        census.per_step(roots, 5)


def test_loop_census_of_the_nav_loop_follows_the_substeps(tmp_path):
    """Base RL on nav: one env step runs the rollout's body and the substeps (the LiDAR scan has
    no fixed-length loop), and checks 2 data-dependent loops (the LiDAR's tail, the episode-start
    rebuild)."""
    census = scripts.load("loop_census", FOLDER)
    for substeps in (5, 8):
        out = tmp_path / f"census_{substeps}.json"
        census.main(["--env", "nav", "--method", "base", "--envs", "4", "--rollout-steps", "7",
                     "--set", f"nav.substeps={substeps}", "--json", str(out)])
        result = json.loads(out.read_text())
        assert (result["body_runs"], result["predicate_checks"]) == (1 + substeps, 2)
        assert "navigation.py" in result["tree"] and "lidar.py" in result["tree"]


@pytest.mark.parametrize("patch", sorted(p.name for p in (scripts.ROOT / FOLDER / "patches").glob("*.patch")))
def test_benchmark_variant_patches_still_apply_to_the_tree(patch):
    """gpu_investigations.sh measures each patches/NAME.patch applied to the working tree
    beside HEAD (`with_patch`): a patch that no longer applies would fail that stage on the card."""
    path = scripts.ROOT / FOLDER / "patches" / patch
    result = subprocess.run(["git", "apply", "--check", str(path)], cwd=scripts.ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 2), st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=12),
       st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=12),
       st.floats(0.0, 0.3), st.floats(0.01, 0.3))
def test_carved_maps_pairs_are_within_tolerance_and_take_each_natural_map_once(columns, carved, natural, tol0, tol1):
    """Every pair is within the tolerance of every column, no natural map serves twice, and a
    carved map is left unpaired only when no free natural map was within them at its turn."""
    tool = scripts.load("carved_maps", FOLDER)
    carved, natural = np.asarray(carved)[:, :columns], np.asarray(natural)[:, :columns]
    tolerances = np.array([tol0, tol1])[:columns]
    i, j = tool.matched(carved, natural, tolerances)
    assert len(set(j)) == len(j) == len(i) and len(set(i)) == len(i)
    assert np.all(np.abs(carved[i] - natural[j]) <= tolerances + 1e-12)
    taken = set()
    for k in np.argsort(carved[:, 0], kind="stable"):
        if k in set(i):
            taken.add(int(j[list(i).index(k)]))
        else:
            free = [m for m in range(len(natural)) if m not in taken]
            assert all(np.any(np.abs(natural[m] - carved[k]) > tolerances + 1e-12) for m in free)


def test_carved_maps_writes_solvable_carved_maps_matched_in_difficulty(tmp_path):
    """The carved set: maps the repair carved, all solvable now; the natural set: generated maps
    whose D_nav and obstacle share match them pair by pair."""
    from gacl_jax.tasks import barn

    tool = scripts.load("carved_maps", FOLDER)
    assert tool.main(["--n", "6", "--pool", "60", "--tolerance", "0.05", "--density-tolerance", "0.05",
                      "--out", str(tmp_path)]) == 0
    carved, natural = (np.load(tmp_path / f"{name}.npz")["grids"] for name in ("carved", "natural"))
    assert 0 < len(carved) == len(natural) <= 6
    d_nav = jax.vmap(lambda g: barn.difficulty(g)["D_nav"])
    assert np.all(np.abs(np.asarray(d_nav(jnp.asarray(carved))) - np.asarray(d_nav(jnp.asarray(natural)))) <= 0.05)
    assert bool(jnp.all(jax.vmap(barn.is_solvable)(jnp.asarray(carved))))
    assert np.all(np.abs(carved[:, 1:-1].mean((1, 2)) - natural[:, 1:-1].mean((1, 2))) <= 0.05 + 1e-9)
