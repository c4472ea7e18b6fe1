"""The task VAE: quality on held-out real BARN maps, always-valid decoding, checkpoints.

Independent references: a SciPy C-space flood fill for solvability (the (2r+1)-square
footprint, 4-connected reachability: BARN's rule, see barn.py) and a float64 heapq Dijkstra
for the repair's cheapest path.
"""
import heapq
import pathlib
import shutil
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gacl_jax as gj
from gacl_jax import domains
from gacl_jax.domains import nav
from gacl_jax.tasks import barn, terrain, vae

RADIUS = 2
HELD_OUT = 50


def space(cfg):
    """(VAEConfig, codec) of `cfg`: what the VAE functions take."""
    return vae.training_config(cfg), domains.make_codec(cfg)

# The CPU quality run: small enough to train in well under a minute on two cores.
QUICK = {"vae.widths": (16, 32, 64), "vae.hidden": 256, "vae.batch_size": 32, "vae.steps": 500,
         "vae.log_every": 250, "vae.kl_warmup_steps": 200, "vae.beta": 0.3, "vae.data": "reference"}
# The slow quality run (~8 min on two idle cores): 20000 generated maps beside the 200 real ones
# (192k draws, 10 passes over the set: see VAEConfig.data).
SLOW = {**QUICK, "vae.steps": 6000, "vae.log_every": 1000, "vae.kl_warmup_steps": 500, "vae.beta": 0.1,
        "vae.data": "reference+generator", "vae.extra_tasks": 20_000}
TINY = {"vae.widths": (4, 8), "vae.hidden": 16, "vae.latent_dim": 8, "vae.batch_size": 4, "vae.steps": 3,
        "vae.log_every": 3, "vae.kl_warmup_steps": 0, "vae.data": "reference"}


def np_solvable(grid, radius=RADIUS):
    """NumPy/SciPy reference: a robot of `radius` cells crosses from column 0 to column 29."""
    blocked = scipy.ndimage.maximum_filter(np.asarray(grid), size=2 * radius + 1, mode="constant", cval=0) > 0
    labels, _ = scipy.ndimage.label(~blocked)  # 4-connectivity
    left = set(labels[:, 0][labels[:, 0] > 0])
    return bool(left & set(labels[:, -1][labels[:, -1] > 0]))


def np_cheapest_from_left(cost):
    """float64 Dijkstra: cheapest 4-connected path cost to each cell from column 0 (ends included)."""
    h, w = cost.shape
    dist = np.full((h, w), np.inf)
    heap = []
    for r in range(h):
        if np.isfinite(cost[r, 0]):
            dist[r, 0] = cost[r, 0]
            heap.append((cost[r, 0], r, 0))
    heapq.heapify(heap)
    while heap:
        d, r, c = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and d + cost[rr, cc] < dist[rr, cc]:
                dist[rr, cc] = d + cost[rr, cc]
                heapq.heappush(heap, (dist[rr, cc], rr, cc))
    return dist


def assert_valid_nav(grids):
    grids = np.asarray(grids)
    lo, hi = nav.start_goal_rows(RADIUS)
    assert grids.dtype == np.uint8 and set(np.unique(grids)) <= {0, 1}
    assert (grids[:, [0, -1]] == 1).all(), "walls"
    assert (grids[:, lo:hi, :RADIUS + 1] == 0).all() and (grids[:, lo:hi, -RADIUS - 1:] == 0).all(), "start/goal"
    assert all(np_solvable(g) for g in grids), "solvable"


@pytest.fixture(scope="module")
def split(barn_real):
    perm = np.random.default_rng(0).permutation(len(barn_real["grids"]))
    grids = barn_real["grids"]
    return grids[perm[HELD_OUT:]], grids[perm[:HELD_OUT]]


@pytest.fixture(scope="module")
def reference(split):
    return barn.make_tasks(jnp.asarray(split[0]))


@pytest.fixture(scope="module")
def quick(reference):
    cfg = gj.Config().override(QUICK)
    params, curve = vae.train_vae(*space(cfg), reference, jax.random.key(0), return_curve=True)
    return cfg, params, curve


@pytest.fixture(scope="module")
def tiny(reference):
    cfg = gj.Config().override(TINY)
    return cfg, vae.train_vae(*space(cfg), reference, jax.random.key(1))


# ---- quality ----------------------------------------------------------------------------------


def held_out_iou(cfg, params, heldout):
    """Obstacle IoU of reconstructions (p > vae.threshold) of held-out maps, interior rows,
    pooled over the maps."""
    pred = np.asarray(vae.reconstruct(*space(cfg), params, barn.make_tasks(jnp.asarray(heldout))))
    assert pred.shape == heldout.shape and pred.dtype == np.float32
    assert ((pred >= 0) & (pred <= 1)).all()
    p, t = pred[:, 1:-1] > cfg.vae.threshold, heldout[:, 1:-1] == 1
    return (p & t).sum() / (p | t).sum()


def prior_decodes(cfg, params, reference):
    """Decodes of 256 z ~ N(0, I): share solvable before repair, share kept (not replaced),
    density and grids of the kept ones."""
    z = jax.random.normal(jax.random.key(5), (256, cfg.vae.latent_dim))
    tasks, stats = vae.decode(*space(cfg), params, z, reference=reference, key=jax.random.key(6))
    assert_valid_nav(tasks.grid)
    kept = ~np.asarray(stats["replaced"])
    return {"raw_solvable": np.mean(~np.asarray(stats["repaired"])), "kept": kept.mean(),
            "density": np.asarray(tasks.grid)[kept, 1:-1].mean(), "grids": tasks.grid[kept]}


def test_training_lowers_the_loss(quick):
    _, _, curve = quick
    assert set(curve) == {"loss", "recon", "kl"} and curve["loss"].shape == (QUICK["vae.steps"],)
    assert np.isfinite(curve["loss"]).all()
    assert curve["recon"][-100:].mean() < 0.7 * curve["recon"][:20].mean()


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), scale=st.floats(0.0, 30.0), density=st.floats(0.0, 1.0))
def test_soft_jaccard_matches_numpy(seed, scale, density):
    """soft_jaccard_loss against a float64 NumPy reference, empty and saturated maps included."""
    rng = np.random.default_rng(seed)
    logits = (rng.normal(size=(5, 6, 7, 1)) * scale).astype(np.float32)
    target = (rng.random((5, 6, 7, 1)) < density).astype(np.float32)
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    inter = (p * target).sum((1, 2, 3))
    union = p.sum((1, 2, 3)) + target.sum((1, 2, 3)) - inter
    want = 1.0 - np.where(union > 0, inter / np.maximum(union, 1e-300), 1.0)
    got = np.asarray(nav.soft_jaccard_loss(jnp.asarray(logits), jnp.asarray(target)))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert ((got >= -1e-6) & (got <= 1 + 1e-6)).all()


def test_iou_loss_term_enters_the_objective():
    """The training loss's reconstruction term: the Bernoulli NLL, plus vae.iou_loss_weight
    times the soft-Jaccard loss when the weight is set."""
    rng = np.random.default_rng(0)
    logits = jnp.asarray(rng.normal(size=(3, 30, 30, 1)) * 3, jnp.float32)
    target = jnp.asarray(rng.random((3, 30, 30, 1)) < 0.2, jnp.float32)
    cfg = gj.Config()
    codec = domains.make_codec(cfg)
    nll = np.asarray(codec.nll(logits, target))
    np.testing.assert_allclose(codec.loss(logits, target), nll, rtol=1e-6)
    weighted = domains.make_codec(cfg.override({"vae.iou_loss_weight": 1000.0}))
    jaccard = np.asarray(nav.soft_jaccard_loss(logits, target))
    assert (jaccard > 0.5).all()
    np.testing.assert_allclose(weighted.loss(logits, target), nll + 1000.0 * jaccard, rtol=1e-5)


def test_quick_quality(quick, reference, split):
    """QUICK (500 steps on the 200 real maps, ~30 s of CPU). Measured: held-out IoU 0.29;
    prior decodes solvable before repair 1.00, after 1.00 (none replaced); density 0.095
    (real 0.128); D_nav -0.10 +- 0.12 (reference 0.13 +- 0.16): too few steps to place the
    obstacles (sparse, easy maps), hence the slow test."""
    cfg, params, _ = quick
    assert held_out_iou(cfg, params, split[1]) >= 0.24
    prior = prior_decodes(cfg, params, reference)
    assert prior["kept"] >= 0.95
    assert prior["density"] > 0.02


@pytest.mark.slow
def test_slow_quality(reference, split):
    """SLOW (6000 steps, 20000 generated maps beside the 200 real, ~8 min of CPU). Measured:
    held-out IoU 0.42; prior decodes solvable before repair 0.80, after 1.00 (none replaced);
    density 0.151 (real 0.128); D_nav 0.09 +- 0.16 (reference 0.13 +- 0.16).
    The 0.85 IoU target is out of reach at latent 32 (benchmarks/vae_quality.py, CPU, 2000
    steps, best threshold): BARN maps are CA-smoothed noise whose variance spreads over
    hundreds of principal components (PCA of 32 reaches IoU 0.35, of 256 0.84). Beta 0.01-0.1,
    widths x2, residual decoder blocks, a soft-IoU loss term or optimising z per map
    (the encoder's amortisation gap) move held-out IoU by at most 0.02 from 0.39-0.40;
    latent 16 / 64 / 128 give 0.31 / 0.47 / 0.49. Real maps alone are memorised (training
    maps 0.66, held-out 0.27), hence the generated ones."""
    cfg = gj.Config().override(SLOW)
    params = vae.train_vae(*space(cfg), reference, jax.random.key(0))
    assert held_out_iou(cfg, params, split[1]) >= 0.40
    prior = prior_decodes(cfg, params, reference)
    assert prior["raw_solvable"] >= 0.65 and prior["kept"] >= 0.99
    assert abs(prior["density"] - split[0][:, 1:-1].mean()) < 0.04
    d_nav = np.asarray(jax.vmap(barn.difficulty)(prior["grids"])["D_nav"])
    d_ref = np.asarray(jax.vmap(barn.difficulty)(reference.grid)["D_nav"])
    assert np.isfinite(d_nav).all()
    assert abs(np.mean(d_nav) - np.mean(d_ref)) < 0.6 * np.std(d_ref)
    assert np.std(d_nav) > 0.3 * np.std(d_ref)


# ---- decoding is always valid -----------------------------------------------------------------


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), log_scale=st.floats(-2.0, 8.0))
def test_decode_always_valid(quick, reference, seed, log_scale):
    """Any latent, from near zero to norm ~1e8, decodes to a solvable map with walls and clear
    start and goal areas; a replaced decode is a reference task."""
    cfg, params, _ = quick
    z = jax.random.normal(jax.random.key(seed), (8, cfg.vae.latent_dim)) * 10.0 ** log_scale
    tasks, stats = vae.decode(*space(cfg), params, z, reference=reference, key=jax.random.key(seed))
    assert_valid_nav(tasks.grid)
    replaced = np.asarray(stats["replaced"])
    ref = {tuple(g.ravel()) for g in np.asarray(reference.grid)}
    assert all(tuple(g.ravel()) in ref for g in np.asarray(tasks.grid)[replaced])
    assert not (np.asarray(stats["replaced"]) & ~np.asarray(stats["repaired"])).any()


def test_decode_repairs_non_finite_latents(quick, reference):
    """NaN -> 0 and +-inf -> +-1e6 before decoding (same batch size as above: no new compile)."""
    cfg, params, _ = quick
    z = jnp.zeros((8, cfg.vae.latent_dim)).at[0, 0].set(jnp.nan).at[1].set(jnp.inf).at[2, :4].set(-jnp.inf)
    z = z.at[3, 1:].set(1e6).at[3, 0].set(jnp.inf).at[4, 0].set(jnp.nan)
    tasks, _ = vae.decode(*space(cfg), params, z, reference=reference, key=jax.random.key(0))
    assert_valid_nav(tasks.grid)
    np.testing.assert_array_equal(tasks.grid[0], tasks.grid[5])  # NaN -> 0: row 5 is all zeros
    np.testing.assert_array_equal(tasks.grid[4], tasks.grid[5])


_repair = jax.jit(nav.repair_grids, static_argnums=1)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.floats(0.0, 0.9))
def test_repair_makes_any_map_solvable(seed, density):
    """repair_grids on random maps of any density: solvable after, untouched if it already was,
    and carving only removes obstacles."""
    grids = (np.random.default_rng(seed).random((6, 30, 30)) < density).astype(np.uint8)
    fixed = np.asarray(nav.clear_start_goal(jnp.asarray(grids), RADIUS))
    out, repaired, valid = (np.asarray(a) for a in _repair(jnp.asarray(grids), RADIUS))
    assert valid.all()
    assert_valid_nav(out)
    np.testing.assert_array_equal(repaired, [not np_solvable(g) for g in fixed])
    np.testing.assert_array_equal(out[~repaired], fixed[~repaired])
    assert (out <= fixed).all()


_to_tasks = jax.jit(nav.tasks_from_grids, static_argnums=0, static_argnames="carve")


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_unsolvable_maps_become_reference_tasks_without_carving(reference, seed):
    """vae.unsolvable = "reference" (carve=False): a map no robot can cross becomes one of the
    reference tasks, whole, and is never carved; a solvable one is kept as carving would keep it.
    With carving the same map stays the decoded one, carved."""
    rng = np.random.default_rng(seed)
    grids = (rng.random((6, 30, 30)) < rng.choice([0.1, 0.6], (6, 1, 1))).astype(np.uint8)
    fixed = np.asarray(nav.clear_start_goal(jnp.asarray(grids), RADIUS))
    unsolvable = np.array([not np_solvable(g) for g in fixed])
    key = jax.random.key(seed)
    tasks, stats = _to_tasks(RADIUS, jnp.asarray(grids), reference, key, carve=False)
    carved, carved_stats = _to_tasks(RADIUS, jnp.asarray(grids), reference, key, carve=True)
    out, real = np.asarray(tasks.grid), np.asarray(reference.grid)
    assert not np.asarray(stats["repaired"]).any()
    np.testing.assert_array_equal(np.asarray(stats["replaced"]), unsolvable)
    np.testing.assert_array_equal(np.asarray(carved_stats["repaired"]), unsolvable)
    assert not np.asarray(carved_stats["replaced"]).any()
    for i in range(len(grids)):
        if unsolvable[i]:
            assert any(np.array_equal(out[i], r) for r in real), "a replaced map is a reference task"
        else:
            np.testing.assert_array_equal(out[i], fixed[i])
            np.testing.assert_array_equal(np.asarray(carved.grid)[i], fixed[i])


def test_vae_unsolvable_picks_the_codecs_repair():
    for value, carve in (("carve", True), ("reference", False)):
        cfg = gj.Config.preset("nav", "tiny", **{"vae.unsolvable": value})
        assert domains.get("nav").codec(cfg).carve is carve
    with pytest.raises(ValueError, match="vae.unsolvable"):
        gj.Config.preset("nav", "tiny", **{"vae.unsolvable": "widen"})


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_repair_keeps_real_maps(split, seed):
    grids = jnp.asarray(split[0][np.random.default_rng(seed).choice(len(split[0]), 6, replace=False)])
    out, repaired, valid = _repair(grids, RADIUS)
    assert np.asarray(valid).all() and not np.asarray(repaired).any()
    np.testing.assert_array_equal(out, nav.clear_start_goal(grids, RADIUS))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_cheapest_path_matches_dijkstra(seed):
    rng = np.random.default_rng(seed)
    cost = rng.integers(1, 50, (30, 30)).astype(np.float32)
    cost[rng.random((30, 30)) < 0.2] = np.inf
    got = np.asarray(jax.jit(nav._cheapest_from_left)(jnp.asarray(cost)))
    want = np_cheapest_from_left(cost.astype(np.float64))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    finite = np.isfinite(want[:, -1])
    if finite.any():
        path = np.asarray(nav._backtrack(jnp.asarray(got), jnp.argmin(jnp.asarray(got[:, -1]))))
        assert path[:, 0].any() and path[:, -1].any()
        assert np.isclose(cost[path].sum(), want[:, -1].min(), rtol=1e-6)


# ---- shapes, jit, vmap ------------------------------------------------------------------------


def test_shapes_jit_and_vmap(quick, reference):
    cfg, params, _ = quick
    n, latent = 8, cfg.vae.latent_dim
    sub = jax.tree.map(lambda x: x[:n], reference)
    mean, logvar = vae.encode(*space(cfg), params, sub)
    assert mean.shape == logvar.shape == (n, latent)
    jit_mean, _ = jax.jit(lambda p, t: vae.encode(*space(cfg), p, t))(params, sub)
    np.testing.assert_allclose(jit_mean, mean, rtol=1e-5, atol=1e-5)
    z = jax.random.normal(jax.random.key(0), (2, n, latent)) * jnp.array([1.0, 30.0])[:, None, None]
    keys = jax.random.split(jax.random.key(1), 2)
    decode = lambda z, k: vae.decode(*space(cfg), params, z, reference=reference, key=k)  # noqa: E731
    tasks, stats = jax.jit(jax.vmap(decode))(z, keys)
    assert tasks.grid.shape == (2, n, 30, 30) and tasks.path.shape == (2, n, barn.MAX_PATH, 2)
    assert stats["repaired"].shape == stats["replaced"].shape == (2, n)
    one, one_stats = decode(z[1], keys[1])  # the n = 8 decode compiled above
    np.testing.assert_array_equal(tasks.grid[1], one.grid)
    np.testing.assert_array_equal(tasks.path[1], one.path)
    np.testing.assert_array_equal(stats["replaced"][1], one_stats["replaced"])


def test_bad_inputs(tiny, reference):
    cfg, params = tiny
    with pytest.raises(gj.TaskError, match="z: expected shape"):
        vae.decode(*space(cfg), params, jnp.zeros((2, cfg.vae.latent_dim + 1)))
    with pytest.raises(gj.TaskError, match="key"):
        vae.decode(*space(cfg), params, jnp.zeros((2, cfg.vae.latent_dim)), reference=reference)
    with pytest.raises(gj.TaskError, match=r"tasks.grid: expected shape \[n, 30, 30\]"):
        vae.encode(*space(cfg), params, reference.replace(grid=reference.grid[0]))
    with pytest.raises(gj.TaskError, match="values must be 0"):
        vae.train_vae(*space(cfg), reference.replace(grid=reference.grid * 2), jax.random.key(0))
    with pytest.raises(gj.TaskError, match="NavTask"):
        vae.encode(*space(cfg), params, reference.grid)


@pytest.mark.parametrize("field,value", [("vae.latent_dim", 0), ("vae.widths", ()), ("vae.beta", -1.0),
                                         ("vae.extra_tasks", -1), ("vae.data", "generator"), ("vae.threshold", 1.0),
                                         ("vae.learning_rate", float("nan")), ("vae.iou_loss_weight", -1.0)])
def test_config_validation(field, value):
    with pytest.raises(gj.ConfigError, match=field.replace(".", r"\.")):
        gj.Config().override({field: value})


def test_replaced_share_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert vae.replaced_share_warning({"replaced": np.array([True, False, False, False, False])}) == 0.2
    with pytest.warns(UserWarning, match="25%"):
        assert vae.replaced_share_warning({"replaced": jnp.array([True, False, False, False])}) == 0.25


# ---- checkpoints ------------------------------------------------------------------------------


def test_save_load_round_trip(tiny, tmp_path):
    cfg, params = tiny
    vae.save_vae(tmp_path / "v", *space(cfg), params)
    vae.save_vae(tmp_path / "v", *space(cfg), params)  # overwriting works
    loaded = vae.load_vae(tmp_path / "v", *space(cfg))
    assert jax.tree.structure(loaded) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params)):
        assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))
    # training settings may differ; the network may not
    vae.load_vae(tmp_path / "v", *space(cfg.override({"vae.steps": 7, "vae.beta": 0.1})))


def test_load_errors(tiny, tmp_path):
    cfg, params = tiny
    path = vae.save_vae(tmp_path / "v", *space(cfg), params)
    with pytest.raises(gj.ConfigError, match=r"vae\.latent_dim"):
        vae.load_vae(path, *space(cfg.override({"vae.latent_dim": 4})))
    with pytest.raises(gj.ConfigError, match=r"^env"):
        vae.load_vae(path, *space(cfg.replace(env="quadruped")))
    with pytest.raises(FileNotFoundError, match="no VAE checkpoint"):
        vae.load_vae(tmp_path / "missing", *space(cfg))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(path, corrupt)
    for f in (p for p in corrupt.rglob("*") if p.is_file() and "meta" not in str(p.relative_to(corrupt))):
        f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        vae.load_vae(corrupt, *space(cfg))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="corrupt"):
        vae.load_vae(tmp_path / "empty", *space(cfg))


def test_pretrained_vae_cache(tiny, reference, tmp_path):
    cfg, params = tiny
    key = jax.random.key(1)
    trained = vae.pretrained_vae(*space(cfg), reference, key, cache_dir=tmp_path)
    saved = list(tmp_path.iterdir())
    assert len(saved) == 1
    for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(params)):  # same key, same VAE
        np.testing.assert_array_equal(a, b)
    marker = saved[0] / "loaded_from_cache"
    marker.write_text("")
    again = vae.pretrained_vae(*space(cfg), reference, key, cache_dir=tmp_path)
    assert marker.exists() and len(list(tmp_path.iterdir())) == 1
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, b)
    mirrored = reference.replace(grid=reference.grid[:, ::-1])  # other data of the same shape: no new compile
    vae.pretrained_vae(*space(cfg), mirrored, key, cache_dir=tmp_path)
    assert len(list(tmp_path.iterdir())) == 2


def test_checkpoint_paths_are_plain_folders(tiny, tmp_path):
    cfg, params = tiny
    path = vae.save_vae(tmp_path / "a" / "b", *space(cfg), params)
    assert isinstance(path, pathlib.Path) and path.is_dir() and path.is_absolute()
    assert not [p for p in tmp_path.rglob("*tmp*")]


# ---- terrain ----------------------------------------------------------------------------------


def assert_valid_terrain(out, tc):
    floor, ceiling = terrain.check_heightmaps(out.floor, out.ceiling, tc)  # raises if invalid
    gap = ceiling - floor
    assert (gap >= tc.min_clearance - 1e-6).all() and (gap <= tc.free_gap + 1e-6).all()


def test_terrain_vae_decodes_valid_tasks():
    """The quadruped half with fresh parameters (training it is the slow test below): shapes,
    and valid tasks from any latent, huge and non-finite ones included."""
    cfg = gj.Config(env="quadruped").override(TINY)
    tc = cfg.terrain
    tasks = terrain.generate(jax.random.key(0), 8, tc)
    params = vae.init_params(*space(cfg), jax.random.key(1))
    heights = np.asarray(vae.reconstruct(*space(cfg), params, tasks))  # encode, then decode the means
    assert heights.shape == (8, 2, *tc.grid_shape) and heights.dtype == np.float32
    z = jax.random.normal(jax.random.key(2), (6, cfg.vae.latent_dim)) * jnp.array([0, 1, 10, 1e3, 1e6, jnp.nan])[:, None]
    out, stats = vae.decode(*space(cfg), params, z)
    assert out.floor.shape == out.ceiling.shape == (6, *tc.grid_shape)
    assert_valid_terrain(out, tc)
    assert not np.asarray(stats["replaced"]).any() and np.asarray(stats["repaired"]).dtype == bool
    with pytest.raises(gj.TaskError, match="tasks.floor"):
        vae.encode(*space(cfg), params, tasks.replace(floor=tasks.floor[:, :10]))


@pytest.mark.slow
def test_terrain_vae_trains():
    cfg = gj.Config(env="quadruped").override({**QUICK, "vae.steps": 300,
                                                   "vae.data": "reference+generator", "vae.extra_tasks": 200})
    tasks = terrain.generate(jax.random.key(0), 64, cfg.terrain)
    params, curve = vae.train_vae(*space(cfg), tasks, jax.random.key(1), return_curve=True)
    assert curve["recon"][-50:].mean() < 0.5 * curve["recon"][:10].mean()
    heights = np.asarray(vae.reconstruct(*space(cfg), params, tasks))
    truth = np.stack([tasks.floor, tasks.ceiling], 1)
    assert np.abs(heights - truth).mean() < 0.1  # metres
    out, _ = vae.decode(*space(cfg), params, jax.random.normal(jax.random.key(2), (16, cfg.vae.latent_dim)))
    assert_valid_terrain(out, cfg.terrain)
