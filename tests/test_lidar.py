"""The LiDAR against C MuJoCo's `mj_ray` on the same heightfields (real BARN maps, random grids)."""
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import gacl_jax as gj
from gacl_jax.envs import lidar, navigation
from gacl_jax.tasks import barn

MAPS = (0, 50, 120, 199, 249)  # indices into the real BARN file
TOLERANCE = 0.01  # metres
SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def mj_scan(model, data, origin, yaw, max_range):
    """Reference ranges: one `mj_ray` per beam, against geom group 0 (the heightfield) only."""
    out = np.empty(lidar.NUM_BEAMS)
    geomid = np.zeros(1, np.int32)
    groups = np.array([1, 0, 0, 0, 0, 0], np.uint8)
    for k, angle in enumerate(lidar.BEAM_ANGLES.astype(np.float64) + yaw):
        direction = np.array([np.cos(angle), np.sin(angle), 0.0])
        dist = mujoco.mj_ray(model, data, origin, direction, groups, 1, -1, geomid)
        out[k] = max_range if dist < 0 else min(dist, max_range)
    return out


def grazes(scene, origin, yaw, ranges, within=1e-4):
    """bool [NUM_BEAMS]: beams passing within `within` m of a segment end before their hit. Where a
    beam grazes a corner of the cross section, hit or miss is decided by rounding (in mj_ray as
    here): such beams are left out of the comparison."""
    valid = np.asarray(scene.valid)
    ends = np.asarray(scene.endpoints(), np.float64)[valid].reshape(-1, 2) - origin[:2]
    angles = lidar.BEAM_ANGLES.astype(np.float64) + yaw
    u = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # [B, 2]
    along = u @ ends.T  # [B, M]
    across = np.abs(u[:, :1] * ends[:, 1] - u[:, 1:] * ends[:, 0])
    ahead = (along > -within) & (along < ranges[:, None] + within)
    return np.any(ahead & (across < within), axis=1)


def surface_height(model, data, x, y):
    """Height of the heightfield surface under (x, y) from a downward `mj_ray` (-inf off the field)."""
    top = 10.0
    dist = mujoco.mj_ray(model, data, np.array([x, y, top]), np.array([0.0, 0.0, -1.0]),
                         np.array([1, 0, 0, 0, 0, 0], np.uint8), 1, -1, np.zeros(1, np.int32))
    return -np.inf if dist < 0 else top - dist


@pytest.fixture(scope="module")
def nav_env():
    return gj.envs.make("nav")


@pytest.fixture(scope="module")
def world(nav_env, barn_real):
    """The env, the scenes of all real maps, one C model per map of MAPS (heightfield written in)."""
    env = nav_env
    scenes = jax.jit(jax.vmap(env.scene))(jnp.asarray(barn_real["grids"]))
    models = []
    for grid in barn_real["grids"][list(MAPS)]:
        model = navigation._build_model(env.layout, env.mj_model.opt.timestep)
        model.hfield_data[:] = np.asarray(env.hfield_data(grid))
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        models.append((model, data))
    return env, scenes, models, jax.jit(lidar.scan, static_argnames="max_range")


@SETTINGS
@given(which=st.integers(0, len(MAPS) - 1), x=st.floats(-5.4, 9.0), y=st.floats(-0.8, 5.3),
       yaw=st.floats(-np.pi, np.pi), far=st.booleans())
def test_scan_matches_mj_ray_on_real_maps(world, which, x, y, yaw, far):
    env, scenes, models, scan = world
    model, data = models[which]
    assume(surface_height(model, data, x, y) < navigation.SCAN_HEIGHT - 1e-3)  # free space at scan height
    max_range = 30.0 if far else env.config.lidar_range
    scene = jax.tree.map(lambda a: a[MAPS[which]], scenes)
    assert int(scene.dropped) == 0
    ours = np.asarray(scan(scene, jnp.array([x, y, yaw]), max_range=max_range))
    ref = mj_scan(model, data, np.array([x, y, navigation.SCAN_HEIGHT]), yaw, max_range)
    assert ours.shape == (lidar.NUM_BEAMS,) and ours.dtype == np.float32
    graze = grazes(scene, np.array([x, y]), yaw, ref)
    assert graze.mean() < 0.05
    err = np.where(graze, 0.0, np.abs(ours - ref))
    k = err.argmax()
    assert err.max() < TOLERANCE, f"beam {k}: ours {ours[k]:.4f} m, mj_ray {ref[k]:.4f} m"


# ---- random binary heightfields: every 2 x 2 pattern, saddles included ----------------------

SMALL_ROWS, SMALL_COLS, SMALL_SPACING = 8, 10, 0.1


@pytest.fixture(scope="module")
def small_world():
    """A bare heightfield geom, its mid height at z = 0, vertex (0, 0) at (-0.3, 0.2)."""
    rx, ry = 0.5 * (SMALL_COLS - 1) * SMALL_SPACING, 0.5 * (SMALL_ROWS - 1) * SMALL_SPACING
    xml = f"""<mujoco><asset><hfield name="h" nrow="{SMALL_ROWS}" ncol="{SMALL_COLS}" size="{rx} {ry} 1 0.1"/></asset>
      <worldbody><geom type="hfield" hfield="h" pos="{-0.3 + rx} {0.2 + ry} -0.5"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    section = jax.jit(functools.partial(lidar.hfield_cross_section, origin=(-0.3, 0.2), spacing=SMALL_SPACING),
                      static_argnames="max_segments")
    return model, mujoco.MjData(model), section, jax.jit(lidar.scan, static_argnames="max_range")


def random_high(seed, density):
    rng = np.random.default_rng(seed)
    high = rng.random((SMALL_ROWS, SMALL_COLS)) < density
    high[[0, -1], :] = False  # a low ring, as the env pads its heightfield
    high[:, [0, -1]] = False
    return high


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), density=st.sampled_from([0.2, 0.5, 0.8]),
       u=st.floats(0.0, 1.0), w=st.floats(0.0, 1.0), yaw=st.floats(-np.pi, np.pi))
def test_scan_matches_mj_ray_on_random_heightfields(small_world, seed, density, u, w, yaw):
    model, data, section, scan = small_world
    high = random_high(seed, density)
    model.hfield_data[:] = high.ravel().astype(np.float32)
    mujoco.mj_forward(model, data)
    x, y = -0.5 + u * 1.3, 0.0 + w * 1.1  # over the field and around it
    assume(surface_height(model, data, x, y) < -1e-3)
    scene = section(jnp.asarray(high), max_segments=512)
    assert int(scene.dropped) == 0
    ours = np.asarray(scan(scene, jnp.array([x, y, yaw]), max_range=3.0))
    ref = mj_scan(model, data, np.array([x, y, 0.0]), yaw, 3.0)
    graze = grazes(scene, np.array([x, y]), yaw, ref)
    assert graze.mean() < 0.05
    err = np.where(graze, 0.0, np.abs(ours - ref))
    assert err.max() < TOLERANCE, f"beam {err.argmax()}: ours {ours[err.argmax()]:.4f}, mj_ray {ref[err.argmax()]:.4f}"


def test_budget_overflow_is_counted(small_world):
    """A checkerboard needs more segments than a small budget: the rest is counted as dropped."""
    _, _, section, scan = small_world
    high = (np.indices((SMALL_ROWS, SMALL_COLS)).sum(0) % 2).astype(bool)
    high[[0, -1], :] = False
    high[:, [0, -1]] = False
    full = section(jnp.asarray(high), max_segments=512)
    count = int(full.valid.sum())
    assert int(full.dropped) == 0 and count > 8
    small = section(jnp.asarray(high), max_segments=8)
    assert int(small.dropped) == count - 8 and bool(small.valid.all())
    np.testing.assert_array_equal(np.asarray(small.endpoints()), np.asarray(full.endpoints())[:8])
    ranges = np.asarray(scan(small, jnp.array([0.15, 0.55, 0.3]), max_range=3.0))
    assert np.all(np.isfinite(ranges)) and np.all(ranges <= 3.0)


def test_real_maps_fit_the_default_budget(world):
    """All 250 real maps' level sets fit the default `nav.lidar_segments` (sized on them, with margin)."""
    scenes = world[1]
    assert scenes.kind.shape[0] == 250
    assert int(jnp.max(scenes.dropped)) == 0


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 249), seed=st.integers(0, 2**31 - 1))
def test_both_scans_read_every_valid_row_wherever_it_sits(world, spans_and_reference, which, seed):
    """The reference stops after the last chunk that holds a valid row, `scan` takes rows by the
    segments' beam intervals: shuffling a scene's rows (valid ones now behind padding, in late
    chunks) gives both the same ranges as the compact scene."""
    scenes = world[1]
    scene = jax.tree.map(lambda a: a[which], scenes)
    order = jnp.asarray(np.random.default_rng(seed).permutation(scene.kind.shape[0]))
    shuffled = scene.replace(**{f: getattr(scene, f)[order] for f in ("kind", "offset", "lo", "hi", "valid")})
    pose = jnp.array([0.3 + 3.9 * (seed % 97) / 97, 0.5 + 3.5 * (seed % 89) / 89, seed % 628 / 100.0])
    for scan in spans_and_reference:
        np.testing.assert_array_equal(np.asarray(scan(shuffled, pose)), np.asarray(scan(scene, pose)))


def _while_loops(scene) -> int:
    jaxpr = jax.make_jaxpr(lidar.scan_reference)(scene, jnp.zeros(3))
    return str(jaxpr).count("while[")


def test_the_reference_scans_first_chunks_need_no_data_dependent_loop(world):
    """The reference's first HEAD_CHUNKS chunks run as a fixed-length loop (no host sync per
    iteration on a GPU); only a budget beyond them adds the early-exit while loop, and both give
    the same ranges."""
    scene = jax.tree.map(lambda a: a[0], world[1])
    head = lidar.HEAD_CHUNKS * lidar.SEGMENT_CHUNK
    assert scene.kind.shape[0] > head, "the default budget must exceed the head for this test"
    within = scene.replace(**{f: getattr(scene, f)[:head] for f in ("kind", "offset", "lo", "hi", "valid")})
    assert int(scene.valid[head:].sum()) == 0
    assert _while_loops(within) == 0 and _while_loops(scene) == 1
    pose = jnp.array([1.0, 2.0, 0.3])
    np.testing.assert_array_equal(np.asarray(lidar.scan_reference(within, pose)),
                                  np.asarray(lidar.scan_reference(scene, pose)))


# ---- the fast scan against the brute-force reference ---------------------------------------

EQUAL = 1e-5  # metres: |scan - scan_reference| on every beam that does not graze a segment end
POSES_PER_EXAMPLE = 64
SCENE_FIELDS = ("kind", "offset", "lo", "hi", "valid")


@pytest.fixture(scope="module")
def spans_and_reference():
    """jit(lidar.scan), jit(lidar.scan_reference): one pose, max_range static."""
    return tuple(jax.jit(s, static_argnames="max_range") for s in (lidar.scan, lidar.scan_reference))


@pytest.fixture(scope="module")
def batched_scans():
    """max_range -> (vmapped scan, vmapped scan_reference), jitted once per range."""
    cache = {}

    def get(max_range):
        if max_range not in cache:
            cache[max_range] = tuple(jax.jit(jax.vmap(functools.partial(s, max_range=max_range)))
                                     for s in (lidar.scan, lidar.scan_reference))
        return cache[max_range]

    return get


def random_poses(rng, n):
    """float32 [n, 3]: over the corridor, the field, past it and around the walls; a quarter of
    the headings wound up to +-1000 turns (the env never wraps its yaw)."""
    poses = np.stack([rng.uniform(-5.4, 9.0, n), rng.uniform(-0.8, 5.3, n), rng.uniform(-np.pi, np.pi, n)], -1)
    poses[: n // 4, 2] *= rng.choice([10.0, 1000.0], n // 4)
    return poses.astype(np.float32)


def assert_scans_agree(batched_scans, scenes, poses, max_range):
    """`scan` equals `scan_reference` within EQUAL at every pose, on every beam but those that pass
    within 1e-4 m of a segment end before their hit (there, as for mj_ray, hit or miss is the
    rounding's: the two scans' programs may round a grazing pair differently); returns the
    largest error seen."""
    spans, reference = batched_scans(max_range)
    ours, ref = np.asarray(spans(scenes, poses)), np.asarray(reference(scenes, poses))
    assert ours.shape == ref.shape == (len(poses), lidar.NUM_BEAMS) and ours.dtype == np.float32
    worst = 0.0
    for i in range(len(poses)):
        err = np.abs(ours[i] - ref[i])
        if err.max() > EQUAL:
            scene = jax.tree.map(lambda a: a[i], scenes)
            graze = grazes(scene, np.asarray(poses[i, :2], np.float64), float(poses[i, 2]), ref[i])
            assert graze.mean() < 0.05
            err = np.where(graze, 0.0, err)
            k = err.argmax()
            assert err[k] <= EQUAL, f"pose {poses[i]}, beam {k}: scan {ours[i, k]:.6f} m, reference {ref[i, k]:.6f} m"
        worst = max(worst, float(err.max()))
    return worst


@pytest.fixture(scope="module")
def clear_of(world):
    """jit(vmap(high, scene, pose) -> chassis clearance), the env's collision test."""
    return jax.jit(jax.vmap(world[0].chassis_clearance))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), far=st.booleans())
def test_scan_equals_the_reference_on_real_maps(world, batched_scans, clear_of, barn_real, seed, far):
    """On the 250 real maps, at random collision-free poses of the robot (chassis clear of every
    obstacle) in the corridor, the field and past it, with the env's range and a 30 m one."""
    env, scenes = world[0], world[1]
    rng = np.random.default_rng(seed)
    which = rng.integers(0, 250, POSES_PER_EXAMPLE)
    picked = jax.tree.map(lambda a: a[which], scenes)
    poses = random_poses(rng, POSES_PER_EXAMPLE)
    high = jax.vmap(env.hfield_high)(jnp.asarray(barn_real["grids"][which]))
    free = np.asarray(clear_of(high, picked, jnp.asarray(poses))) > 0
    assert free.sum() >= POSES_PER_EXAMPLE // 2
    # the rest is moved onto a free pose of the same batch, keeping the batch's shape
    poses = np.where(free[:, None], poses, poses[np.flatnonzero(free)[0]])
    assert_scans_agree(batched_scans, picked, jnp.asarray(poses), 30.0 if far else env.config.lidar_range)


@pytest.fixture(scope="module")
def generated_scenes(nav_env):
    """Scenes of 48 maps of the env's generator and 16 i.i.d. random maps up to 50 % obstacles
    (denser than any real map: more segments, more rows per scan)."""
    env = nav_env
    grids = jnp.concatenate([barn.generate(jax.random.key(0), 48, env.barn_config, return_grids=True),
                             barn.random_grids(jax.random.key(1), 16, max_density=0.5)])
    return jax.jit(jax.vmap(env.scene))(grids)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31 - 1), far=st.booleans())
def test_scan_equals_the_reference_on_generated_maps_anywhere(generated_scenes, batched_scans, seed, far):
    """On generated and random maps, at any pose: inside obstacles, on and near segments too
    (`scan` is exact there as well, not only where the robot can be)."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(POSES_PER_EXAMPLE)
    picked = jax.tree.map(lambda a: a[order], generated_scenes)
    poses = random_poses(rng, POSES_PER_EXAMPLE)
    # a few poses exactly on a segment or its end
    ends = np.asarray(picked.endpoints())[np.arange(8), rng.integers(0, 100, 8)]
    poses[:8, :2] = np.where(rng.random((8, 1)) < 0.5, ends[:, :2], 0.5 * (ends[:, :2] + ends[:, 2:]))
    assert_scans_agree(batched_scans, picked, jnp.asarray(poses), 30.0 if far else 5.0)


@jax.jit
def _hits_outside_spans(scene, pose):
    """bool [NUM_BEAMS, N]: beam-segment pairs that hit by the reference's pair test (all 720 x N
    pairs, nearest or occluded) but lie outside the segment's beam runs of `_beam_spans`."""
    first, count = lidar._beam_spans(scene, pose, 30.0)
    hits = jnp.isfinite(lidar._hit_distances(lidar._beam_table(pose)[:, None, :], (pose[0], pose[1]),
                                             *(getattr(scene, f)[None, :] for f in SCENE_FIELDS)))
    n = scene.kind.shape[0]
    beam = jnp.arange(lidar.NUM_BEAMS)[:, None]
    covered = ((beam >= first[:n]) & (beam < first[:n] + count[:n])) | ((beam >= first[n:]) & (beam < first[n:] + count[n:]))
    return hits & ~covered


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.integers(0, 249), seed=st.integers(0, 2 ** 31 - 1))
def test_beam_spans_hold_every_hit_of_the_brute_force(world, which, seed):
    """Every beam-segment pair that hits, nearest or occluded, lies in that segment's beam runs:
    `scan` cannot drop a hit, whatever the pose (random over the world, on real maps)."""
    scene = jax.tree.map(lambda a: a[which], world[1])
    for pose in random_poses(np.random.default_rng(seed), 4):
        outside = np.asarray(_hits_outside_spans(scene, jnp.asarray(pose)))
        assert not outside.any(), f"pose {pose}: (beam, segment) {np.argwhere(outside)[:5].tolist()}"


def test_scan_runs_further_row_chunks_when_a_pose_needs_them(nav_env, batched_scans, spans_and_reference):
    """A checkerboard field (3307 segments, all in the budget) needs more rows than the first
    step tests, alone (HEAD_ROWS) and pooled under vmap (POOLED_HEAD_ROWS per pose): the while
    loop takes the rest, and the ranges still equal the reference's. Also a batch of one
    cluttered pose beside sparse ones, whose rows the pool spreads over the batch's budget."""
    env = nav_env
    checker = jnp.asarray(np.indices((30, 30)).sum(0) % 2, jnp.uint8)
    section = jax.jit(functools.partial(lidar.hfield_cross_section, origin=env.layout.origin,
                                        spacing=env.layout.spacing, max_segments=3328))
    scene = section(env.hfield_high(checker))
    assert int(scene.dropped) == 0
    poses = jnp.asarray(random_poses(np.random.default_rng(0), 4))
    rows = jax.vmap(lambda p: jnp.sum((lidar._beam_spans(scene, p, 5.0)[1] + lidar.SPAN - 1) // lidar.SPAN))(poses)
    assert int(rows.max()) > lidar.HEAD_ROWS + lidar.ROW_CHUNK  # two iterations at least, alone
    assert int(rows.sum()) > 4 * (lidar.POOLED_HEAD_ROWS + lidar.POOLED_CHUNK_ROWS)  # and pooled
    scenes = jax.tree.map(lambda a: jnp.broadcast_to(a, (4,) + a.shape), scene)
    assert_scans_agree(batched_scans, scenes, poses, 5.0)
    spans, reference = spans_and_reference
    busiest = int(rows.argmax())
    np.testing.assert_allclose(spans(scene, poses[busiest], max_range=5.0),
                               reference(scene, poses[busiest], max_range=5.0), atol=EQUAL)
    # one checkerboard pose among 15 on an empty field (corridor walls only): 16 x 256 rows hold them all
    empty = section(env.hfield_high(jnp.zeros((30, 30), jnp.uint8)))
    mixed = jax.tree.map(lambda a, b: jnp.concatenate([a[None], jnp.broadcast_to(b, (15,) + b.shape)]), scene, empty)
    mixed_poses = jnp.concatenate([poses[busiest][None], jnp.tile(jnp.array([[2.0, 2.25, 0.3]]), (15, 1))])
    assert_scans_agree(batched_scans, mixed, mixed_poses, 5.0)


def segment_distance_reference(p0, p1, q0, q1):
    """float64 brute force: the minimum over a dense sampling of p0-p1 of the exact point-to-
    segment distance to q0-q1 (distance to a segment is convex along a line, so golden-section
    refinement of the sampled minimum is exact to float64 rounding)."""
    p0, p1, q0, q1 = (np.asarray(a, np.float64) for a in (p0, p1, q0, q1))

    def to_q(s):
        p = p0 + s * (p1 - p0)
        e = q1 - q0
        t = np.clip(np.dot(p - q0, e) / max(np.dot(e, e), 1e-300), 0.0, 1.0)
        return np.linalg.norm(q0 + t * e - p)

    lo, hi = 0.0, 1.0
    for _ in range(200):
        a, b = lo + (hi - lo) * 0.382, lo + (hi - lo) * 0.618
        if to_q(a) < to_q(b):
            hi = b
        else:
            lo = a
    return min(to_q(0.0), to_q(1.0), to_q(0.5 * (lo + hi)))


@settings(max_examples=100, deadline=None)
@given(rows=st.lists(st.tuples(st.sampled_from([lidar.HORIZONTAL, lidar.VERTICAL, lidar.DIAGONAL]),
                               st.sampled_from([-0.3, 0.0, 0.15, 0.3]) | st.floats(-0.5, 0.5),
                               st.floats(-0.6, 0.6), st.floats(0.0, 0.6)), min_size=1, max_size=6),
       axis=st.tuples(st.sampled_from([-0.3, 0.0, 0.15, 0.3]) | st.floats(-0.5, 0.5),
                      st.sampled_from([-0.3, 0.0, 0.15, 0.3]) | st.floats(-0.5, 0.5),
                      st.sampled_from([0.0, np.pi / 2, np.pi / 4, np.pi]) | st.floats(-np.pi, np.pi),
                      st.sampled_from([0.0, 0.055]) | st.floats(0.0, 0.3)),
       padding=st.integers(0, 3))
# a diagonal row collinear with the axis, 0.26 m beyond its end: float32 rounding read a crossing
@example(rows=[(lidar.HORIZONTAL, -0.3, 0.0, 0.0), (lidar.HORIZONTAL, -0.3, 0.0, 0.0),
               (lidar.DIAGONAL, 0.0, 0.5, 0.2578125)], axis=(0.0, 0.0, np.pi / 4, 0.055), padding=0)
def test_clearance_is_the_exact_segment_distance(rows, axis, padding):
    """`clearance` (+ radius) equals the float64 segment-to-segment distance to the nearest valid
    row, for all three kinds, crossing, touching, collinear and parallel cases (the offsets and
    axis sampled on a coarse lattice as well as at random), and padding rows are ignored."""
    x, y, yaw, half = axis
    p0 = np.array([x - half * np.cos(yaw), y - half * np.sin(yaw)])
    p1 = np.array([x + half * np.cos(yaw), y + half * np.sin(yaw)])
    kind, offset, lo, length = (np.array(c) for c in zip(*rows))
    n = len(rows) + padding
    pad = lambda a, fill: np.concatenate([a, np.full(padding, fill, a.dtype)])
    scene = lidar.Scene(kind=jnp.asarray(pad(kind.astype(np.int32), 0)),
                        offset=jnp.asarray(pad(offset.astype(np.float32), 0.0)),
                        lo=jnp.asarray(pad(lo.astype(np.float32), -1.0)),
                        hi=jnp.asarray(pad((lo + length).astype(np.float32), 1.0)),
                        valid=jnp.asarray(np.arange(n) < len(rows)), dropped=jnp.int32(0))
    ends = np.asarray(scene.endpoints(), np.float64)[:len(rows)]
    expected = min(segment_distance_reference(p0, p1, e[:2], e[2:]) for e in ends)
    got = float(jax.jit(lidar.clearance, static_argnums=3)(scene, jnp.asarray(p0, jnp.float32),
                                                          jnp.asarray(p1, jnp.float32), 0.1)) + 0.1
    np.testing.assert_allclose(got, expected, atol=2e-6)


@settings(max_examples=50, deadline=None)
@given(values=st.lists(st.floats(0.0, None, width=32, allow_nan=False), min_size=2, max_size=40))
def test_the_scans_integer_min_orders_distances_as_floats(values):
    """`scan` takes its scatter-min over int32 bit patterns: non-negative float32 distances
    (+inf and -0.0 included) keep their order, and the bits of the min are the min."""
    distances = jnp.asarray(values + [-0.0, float("inf")], jnp.float32)
    bits = lidar._ordered_bits(distances)
    order = np.asarray(distances)[:, None] < np.asarray(distances)[None, :]
    np.testing.assert_array_equal(np.asarray(bits)[:, None] < np.asarray(bits)[None, :], order)
    smallest = jax.lax.bitcast_convert_type(jnp.min(bits), jnp.float32)
    assert float(smallest) == float(jnp.min(distances)) and not np.signbit(np.asarray(smallest))
