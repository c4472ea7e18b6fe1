"""Exact 2D LiDAR ray casting against the navigation scene's obstacles and walls, in JAX.

What collides in the navigation world is a MuJoCo heightfield whose vertices are either low or
high (0 or 1 in `hfield_data`), and the LiDAR scans in the plane at its half height. A horizontal
ray in that plane first meets the surface where the surface crosses half height, so the exact
scan geometry is the half-height level set of MuJoCo's triangulated heightfield: per grid square,
MuJoCo (C and MJX alike) splits along the diagonal from vertex (r, c) to (r + 1, c + 1) into the
triangles T1 = {(r, c), (r + 1, c + 1), (r + 1, c)} and T2 = {(r, c), (r, c + 1), (r + 1, c + 1)}.
With binary heights every triangle with mixed vertices holds one segment joining the midpoints of
its two mixed edges ("marching triangles"): half-square pieces along the square's horizontal or
vertical mid line, or a chamfer along the split diagonal. Collinear touching half pieces are
merged into runs, which turns the ~10^4 half pieces of a map into a few hundred segments
(77 to 435 on the 250 real BARN maps, 3307 on a checkerboard).

`mjx.ray` cannot do this (it ignores heightfields), and a horizontal ray against a 3D triangle
soup would be far more work than this 2D level set; so the cross section and the ray casting
below are written by hand. The scan equals `mujoco.mj_ray` against the heightfield (tests:
real maps and random heightfields, within 1 cm; measured up to 2e-5 m) except for beams that
graze a corner of the cross section within ~10 um, where hit or miss is a matter of rounding.

Two scans give the same ranges: `scan_reference` tests every beam against every segment (brute
force), `scan` (the env's) tests each segment only against the beams of its angular interval as
seen from the pose, which leaves out nearly all of the reference's pairs (a beam can hit only a
few segments), and writes its hits into the ranges with a scatter-min; under vmap it pools the
rows of the whole batch, so that its work follows the batch's mean need. Both use one beam-segment test
(`_hit_distances`) on the same beam table, and `scan`'s pairs hold every pair that hits, so the
two agree to rounding; the tests hold `scan` to `scan_reference`, and the benchmarks time it
against it (NavEnvConfig.lidar_scan).
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

NUM_BEAMS = 720
FIELD_OF_VIEW = 1.5 * np.pi  # 270 degrees
# Beam directions relative to the heading, right (clockwise) to left, both ends included.
BEAM_ANGLES = np.linspace(-0.5 * FIELD_OF_VIEW, 0.5 * FIELD_OF_VIEW, NUM_BEAMS).astype(np.float32)
DEFAULT_RANGE = 5.0  # metres
# Segments are extended by this much (m) at both ends, so that a beam through the common end of
# two segments (a corner) cannot slip between them by rounding.
ENDPOINT_SLACK = 1e-5
SEGMENT_CHUNK = 128  # segments per step of the scan's running minimum
# Chunks that every scan takes as a fixed-length loop before its while loop (512 segments:
# above every real map's 435 and the generator's 487 of 1250 maps). On a GPU each iteration of
# a data-dependent while loop copies its predicate to the host, a sync that drains the stream;
# under vmap the loop runs as many chunks as the batch's most cluttered scene needs, which at
# >= 128 generated maps is 4 anyway. So the first HEAD_CHUNKS cost no sync and, for such a
# batch, no extra work; a lone sparse scene (1-3 chunks of valid rows) now scans 4, and only a
# scene beyond them pays for its further chunks.
HEAD_CHUNKS = 4


# Segment kinds: the level set of a binary heightfield under MuJoCo's triangulation only has
# horizontal, vertical and diagonal (along the split diagonal, x - y = const) segments.
HORIZONTAL, VERTICAL, DIAGONAL = 0, 1, 2


@struct.dataclass
class Scene:
    """The 2D obstacle geometry one scan sees (add a leading axis for a batch).

    Segment i lies on the line {y, x, x - y}[kind[i]] = offset[i] and spans lo[i] <= x <= hi[i]
    (y for VERTICAL), in metres, world frame; N is a fixed budget.

    kind:    int32 [N], HORIZONTAL, VERTICAL or DIAGONAL.
    offset:  float32 [N].
    lo, hi:  float32 [N].
    valid:   bool [N], which rows are real (the rest is padding).
    dropped: int32 [], segments of the geometry that did not fit into the budget (0 unless the
             map is more cluttered than the budget was sized for; then the scan misses them).
    """

    kind: jax.Array
    offset: jax.Array
    lo: jax.Array
    hi: jax.Array
    valid: jax.Array
    dropped: jax.Array

    def endpoints(self) -> jax.Array:
        """float32 [..., N, 4]: (x0, y0, x1, y1) of every segment."""
        horizontal = jnp.stack([self.lo, self.offset, self.hi, self.offset], axis=-1)
        vertical = jnp.stack([self.offset, self.lo, self.offset, self.hi], axis=-1)
        diagonal = jnp.stack([self.lo, self.lo - self.offset, self.hi, self.hi - self.offset], axis=-1)
        kind = self.kind[..., None]
        return jnp.where(kind == HORIZONTAL, horizontal, jnp.where(kind == VERTICAL, vertical, diagonal))


def hfield_cross_section(high: jax.Array, origin, spacing: float, max_segments: int) -> Scene:
    """The half-height level set of a binary MuJoCo heightfield, as merged segments.

    high:         bool [nrow, ncol], vertex heights (True = high), MuJoCo's layout: vertex (i, j)
                  at (origin[0] + j * spacing, origin[1] + i * spacing) (rows along y).
    origin:       (x, y) of vertex (0, 0), metres.
    spacing:      vertex spacing, metres (the same along x and y).
    max_segments: the budget N of the returned Scene. Jittable (static shapes and budget).
    """
    chex.assert_rank(high, 2)
    high = jnp.asarray(high, bool)
    nrow, ncol = high.shape
    a, e = high[:-1, :-1], high[:-1, 1:]  # (r, c), (r, c + 1)
    d, b = high[1:, :-1], high[1:, 1:]  # (r + 1, c), (r + 1, c + 1)
    # T1 = (a, b, d): the odd vertex out says which two edges are mixed.
    left_half = (a != b) & (b == d)  # a odd: horizontal mid line, left half of the square
    chamfer_1 = (d != a) & (a == b)  # d odd: (x_c, y_mid) -- (x_mid, y_r+1)
    upper_half = (b != a) & (a == d)  # b odd: vertical mid line, upper half
    # T2 = (a, e, b)
    lower_half = (a != e) & (e == b)  # a odd: vertical mid line, lower half
    chamfer_2 = (e != a) & (a == b)  # e odd: (x_mid, y_r) -- (x_c+1, y_mid)
    right_half = (b != a) & (a == e)  # b odd: horizontal mid line, right half

    # Half pieces in order along each mid line: [nrow - 1, 2 (ncol - 1)] and [ncol - 1, 2 (nrow - 1)].
    h_pieces = jnp.stack([left_half, right_half], axis=-1).reshape(nrow - 1, 2 * (ncol - 1))
    v_pieces = jnp.stack([lower_half.T, upper_half.T], axis=-1).reshape(ncol - 1, 2 * (nrow - 1))
    h_start, h_end = _runs(h_pieces)
    v_start, v_end = _runs(v_pieces)

    candidates = [h_start.ravel(), v_start.ravel(), chamfer_1.ravel(), chamfer_2.ravel()]
    sizes = np.array([c.shape[0] for c in candidates])
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    mask = jnp.concatenate(candidates)
    count = jnp.sum(mask, dtype=jnp.int32)
    (idx,) = jnp.nonzero(mask, size=max_segments, fill_value=0)
    group = jnp.searchsorted(jnp.asarray(offsets[1:]), idx, side="right")  # h-run, v-run, chamfer 1, 2
    local = idx - jnp.asarray(offsets)[group]

    x0, y0 = jnp.float32(origin[0]), jnp.float32(origin[1])
    s, half = jnp.float32(spacing), jnp.float32(0.5 * spacing)
    # a run on mid line l from half piece k0 to k1 (h: along x, v: along y)
    h_local, v_local = jnp.minimum(local, sizes[0] - 1), jnp.minimum(local, sizes[1] - 1)
    h_line, h_k0 = jnp.divmod(h_local, h_pieces.shape[1])
    v_line, v_k0 = jnp.divmod(v_local, v_pieces.shape[1])
    h_k1, v_k1 = h_end.ravel()[h_local], v_end.ravel()[v_local]
    # a chamfer in square (r, c), on x - y = const
    c_r, c_c = jnp.divmod(local, ncol - 1)
    xc, yr = x0 + c_c * s, y0 + c_r * s
    c1 = (xc - yr - half, xc, xc + half)
    c2 = (xc + half - yr, xc + half, xc + s)
    h = (y0 + (h_line + 0.5) * s, x0 + h_k0 * half, x0 + (h_k1 + 1) * half)
    v = (x0 + (v_line + 0.5) * s, y0 + v_k0 * half, y0 + (v_k1 + 1) * half)
    offset, lo, hi = (jnp.select([group == 0, group == 1, group == 2], [h[i], v[i], c1[i]], c2[i]) for i in range(3))

    valid = jnp.arange(max_segments) < count
    kind = jnp.minimum(group, DIAGONAL).astype(jnp.int32)
    return Scene(kind=jnp.where(valid, kind, HORIZONTAL), offset=jnp.where(valid, offset, 0.0).astype(jnp.float32),
                 lo=jnp.where(valid, lo, 0.0).astype(jnp.float32), hi=jnp.where(valid, hi, 0.0).astype(jnp.float32),
                 valid=valid, dropped=jnp.maximum(count - max_segments, 0))


def _runs(pieces: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Runs of True along the last axis of bool [L, K]: (starts bool [L, K], int32 [L, K] index of
    the last piece of the run that starts at or after each position)."""
    k = pieces.shape[1]
    before = jnp.pad(pieces[:, :-1], ((0, 0), (1, 0)))
    after = jnp.pad(pieces[:, 1:], ((0, 0), (0, 1)))
    starts = pieces & ~before
    ends = pieces & ~after
    last = jax.lax.cummin(jnp.where(ends, jnp.arange(k, dtype=jnp.int32), k), axis=1, reverse=True)
    return starts, last


def union(*scenes: Scene) -> Scene:
    """One scene holding the segments of all `scenes` (budgets add up)."""
    fields = ("kind", "offset", "lo", "hi", "valid")
    rows = {f: jnp.concatenate([getattr(s, f) for s in scenes], axis=-1) for f in fields}
    return Scene(**rows, dropped=sum(s.dropped for s in scenes))


# metres: endpoints nearer than this to the other segment's line do not straddle it. Collinear
# segments' cross products come out of float32 (and XLA's fused multiply-adds) a few 1e-9 m to
# 1e-7 m off zero, of either sign, which read as a crossing (a false collision at distance 0);
# a real crossing missed this way is within about this distance of an endpoint, which the
# endpoint distances then give.
STRADDLE_TOLERANCE = 1e-6


def clearance(scene: Scene, p0: jax.Array, p1: jax.Array, radius: float) -> jax.Array:
    """float32 []: distance from the segment p0-p1 (float32 [2] each) to the nearest valid segment
    of `scene`, minus `radius`: negative when a capsule of that axis and radius overlaps the
    scene's geometry (zero distance where the segments cross). Jittable; padding rows are skipped.

    Two segments that do not cross are as far apart as the nearest of their four endpoints is
    from the other segment; they cross when each one's endpoints lie strictly on both sides of
    the other's line, farther than STRADDLE_TOLERANCE (touching is an endpoint at distance 0).
    Everything per row is products, compares and clamps on squared distances, with one square
    root at the end: the divisions (by the rows' squared lengths) depend on the scene alone, so
    a vmap over several capsules (the nav env's substep poses) computes them once.
    """
    # x and y apart, [N] each (arrays of trailing size 2 vectorise poorly)
    ends = scene.endpoints()
    ax, ay, bx, by = ends[..., 0], ends[..., 1], ends[..., 2], ends[..., 3]
    p0, p1 = jnp.asarray(p0, jnp.float32), jnp.asarray(p1, jnp.float32)
    (px, py), (qx, qy) = p0, p1
    dx, dy, ex, ey = qx - px, qy - py, bx - ax, by - ay  # the axis, the rows
    inverse_d = 1.0 / jnp.maximum(dx * dx + dy * dy, 1e-12)
    inverse_e = 1.0 / jnp.maximum(ex * ex + ey * ey, 1e-12)

    def squared_to_rows(x, y):  # a point -> squared distance to every row [N]
        t = jnp.clip(((x - ax) * ex + (y - ay) * ey) * inverse_e, 0.0, 1.0)
        gx, gy = ax + t * ex - x, ay + t * ey - y
        return gx * gx + gy * gy

    def squared_to_axis(x, y):  # points [N] -> squared distance to p0-p1 [N]
        t = jnp.clip(((x - px) * dx + (y - py) * dy) * inverse_d, 0.0, 1.0)
        gx, gy = px + t * dx - x, py + t * dy - y
        return gx * gx + gy * gy

    nearest = jnp.minimum(jnp.minimum(squared_to_rows(px, py), squared_to_rows(qx, qy)),
                          jnp.minimum(squared_to_axis(ax, ay), squared_to_axis(bx, by)))
    # each segment's endpoints strictly on both sides of the other's line: the product of their
    # signed distances to it (cross product x cross product / squared length) below -tolerance^2
    tolerance2 = STRADDLE_TOLERANCE ** 2
    rows_straddle = (dx * (ay - py) - dy * (ax - px)) * (dx * (by - py) - dy * (bx - px)) * inverse_d < -tolerance2
    axis_straddles = (ex * (py - ay) - ey * (px - ax)) * (ex * (qy - ay) - ey * (qx - ax)) * inverse_e < -tolerance2
    squared = jnp.where(scene.valid, jnp.where(rows_straddle & axis_straddles, 0.0, nearest), jnp.inf)
    return (jnp.sqrt(jnp.min(squared)) - radius).astype(jnp.float32)


def _beam_table(pose: jax.Array) -> jax.Array:
    """float32 [NUM_BEAMS, 5]: per beam (dx, dy, 1 / dy, 1 / dx, 1 / (dx - dy)) at `pose`'s yaw,
    the reciprocals NaN for a beam parallel to the kind's lines (no hit): what a beam-segment
    test needs of the beam, computed once per scan (both scans use the same values)."""
    angles = pose[2] + jnp.asarray(BEAM_ANGLES)
    dx, dy = jnp.cos(angles), jnp.sin(angles)

    def reciprocal(x):
        return jnp.where(x != 0, 1.0 / jnp.where(x != 0, x, 1.0), jnp.nan)

    return jnp.stack([dx, dy, reciprocal(dy), reciprocal(dx), reciprocal(dx - dy)], axis=-1)


def _hit_distances(beams: jax.Array, origin: tuple, kind, offset, lo, hi, valid) -> jax.Array:
    """float32: distance along each beam to each segment, inf where it misses, broadcast over
    beams (`beams`: _beam_table rows, [..., 5]) against segments (the rest, broadcastable). A
    beam meets a segment's line at t = (offset - the origin's normal coordinate) x (the
    reciprocal of the direction's normal coordinate): a few selects, a multiply, a fused
    multiply-add and compares per pair (no division)."""
    ox, oy = origin
    dx, dy, inverse_h, inverse_v, inverse_d = (beams[..., i] for i in range(5))
    horizontal, vertical = kind == HORIZONTAL, kind == VERTICAL
    to_line = offset - jnp.where(horizontal, oy, jnp.where(vertical, ox, ox - oy))
    along_origin = jnp.where(vertical, oy, ox)
    t = to_line * jnp.where(horizontal, inverse_h, jnp.where(vertical, inverse_v, inverse_d))
    along = along_origin + t * jnp.where(vertical, dy, dx)
    hit = valid & (t >= 0) & (along >= lo - ENDPOINT_SLACK) & (along <= hi + ENDPOINT_SLACK)
    return jnp.where(hit, t, jnp.inf)


def scan_reference(scene: Scene, pose: jax.Array, max_range: float = DEFAULT_RANGE) -> jax.Array:
    """`scan` by brute force: every beam against every segment of the scene. The reference the
    tests hold `scan` to, and the benchmarks' baseline (NavEnvConfig.lidar_scan="reference").

    Same contract as `scan`. Vectorised over beams x segments, SEGMENT_CHUNK segments at a time
    with a running minimum, which keeps the intermediate at [NUM_BEAMS, SEGMENT_CHUNK]: the
    first HEAD_CHUNKS always (a fixed-length loop), the rest in a `lax.while_loop` that stops
    after the last chunk holding a valid segment (a batch under vmap runs as many as its most
    cluttered scene needs, not the whole budget). Every valid row is scanned wherever it sits;
    the saving comes from the valid rows coming first, as `hfield_cross_section` (and the nav
    env's union of the fixed corridor with it) gives them.
    """
    chex.assert_shape(pose, (3,))
    pose = jnp.asarray(pose, jnp.float32)
    beams = _beam_table(pose)[:, None, :]  # [B, 1, 5]

    def nearest(best, chunk):
        return jnp.minimum(best, jnp.min(_hit_distances(beams, (pose[0], pose[1]), *chunk), axis=-1))

    pad = -scene.kind.shape[-1] % SEGMENT_CHUNK
    chunks = tuple(jnp.pad(getattr(scene, f), (0, pad)).reshape(-1, SEGMENT_CHUNK)
                   for f in ("kind", "offset", "lo", "hi", "valid"))  # padding: valid False
    # chunks up to the last one holding a valid row
    needed = jnp.max(jnp.where(jnp.any(chunks[-1], axis=1), jnp.arange(chunks[-1].shape[0]) + 1, 0))

    def body(carry):
        i, best = carry
        return i + 1, nearest(best, tuple(c[i] for c in chunks))

    num_chunks = chunks[0].shape[0]
    head = min(HEAD_CHUNKS, num_chunks)  # static bounds: a fixed-length loop
    _, best = jax.lax.fori_loop(0, head, lambda _, carry: body(carry),
                                (jnp.int32(0), jnp.full(NUM_BEAMS, jnp.inf, jnp.float32)))
    if head < num_chunks:
        _, best = jax.lax.while_loop(lambda carry: carry[0] < needed, body, (jnp.int32(head), best))
    return jnp.minimum(best, jnp.float32(max_range)).astype(jnp.float32)


BEAM_STEP = float(FIELD_OF_VIEW / (NUM_BEAMS - 1))  # radians between neighbouring beams
# Beams a row of `scan` tests: SPAN consecutive beams against one segment.
SPAN = 16
# Rows that a `scan` of one pose (not vmapped) tests in one loop-free step (more than nearly all
# collision-free poses on real and generated maps need), and the rows per iteration of the while
# loop that takes any rest; under vmap, POOLED_HEAD_ROWS and POOLED_CHUNK_ROWS per pose instead.
# One step, not a fixed-length loop, keeps the kernels per scan few, which matters where a small
# batch is bound by launches.
HEAD_ROWS = 512
ROW_CHUNK = 128
# metres: a segment this near the origin gets every beam (its angular interval is ill-conditioned
# there); collision-free poses of the nav robot are at least its chassis radius from every segment.
NEAR = 0.05
# Beams of slack on both sides of a segment's angular interval: it covers `_atan2`'s error (about
# 1e-5 rad), the float32 rounding of the beam angles (yaw + BEAM_ANGLES, growing with |yaw|: added
# per scan) and of the hit test's intersection point near a segment end (ENDPOINT_SLACK, and
# t's rounding at grazing incidence: < 1e-3 rad at NEAR).
SPAN_MARGIN = 1.0


def _atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """atan2 within about 1e-5 rad (a minimax polynomial: ~40x cheaper than `jnp.arctan2` on a
    CPU), 0 at the origin. Only `_beam_spans`'s angular intervals use it, with SPAN_MARGIN beams
    of slack; the ranges themselves never do."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = small / jnp.where(big > 0, big, 1.0)
    s = a * a
    r = ((-0.0464964749 * s + 0.15931422) * s - 0.327622764) * s * a + a
    r = jnp.where(ay > ax, 0.5 * np.pi - r, r)
    r = jnp.where(x < 0, np.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _beam_spans(scene: Scene, pose: jax.Array, max_range: float) -> tuple[jax.Array, jax.Array]:
    """(first, count), int32 [2 N] each: the beams first .. first + count - 1 are the only ones
    that can hit segment i % N (two runs per segment: its angular interval seen from the pose,
    less the blind sector, can wrap from the last beam to the first through the back).

    Conservative by construction: the interval between the segment's end directions, widened
    by SPAN_MARGIN beams (plus the rounding of yaw + BEAM_ANGLES), every beam for a segment
    within NEAR of the origin, none for an invalid one or one farther than `max_range` (a hit
    there would be clipped to `max_range` anyway)."""
    ox, oy, yaw = pose[0], pose[1], pose[2]
    ends = scene.endpoints()
    ax, ay, bx, by = ends[..., 0] - ox, ends[..., 1] - oy, ends[..., 2] - ox, ends[..., 3] - oy
    ex, ey = bx - ax, by - ay
    t = jnp.clip(-(ax * ex + ay * ey) / jnp.maximum(ex * ex + ey * ey, 1e-12), 0.0, 1.0)
    gx, gy = ax + t * ex, ay + t * ey
    squared = gx * gx + gy * gy  # squared distance from the origin to the segment
    turn = _atan2(ax * by - ay * bx, ax * bx + ay * by)  # signed angle from end a to end b, (-pi, pi]
    start = _atan2(ay, ax) - yaw + jnp.minimum(turn, 0.0) - float(BEAM_ANGLES[0])
    start = start - 2 * np.pi * jnp.floor(start / (2 * np.pi))  # [0, 2 pi) from beam 0
    # float32 rounding of yaw + BEAM_ANGLES[k] (half an ulp of |yaw| + 3 pi / 4) and of `start`
    margin = SPAN_MARGIN + (jnp.abs(yaw) + 2 * np.pi) * 2.4e-7 / BEAM_STEP
    low = jnp.where(jnp.isfinite(start), start / BEAM_STEP - margin, 0.0)
    high = low + jnp.where(jnp.isfinite(turn), jnp.abs(turn) / BEAM_STEP + 2 * margin, NUM_BEAMS)
    period = 2 * np.pi / BEAM_STEP  # beam-index units per turn

    def run(low, high):
        first = jnp.clip(jnp.ceil(low), 0, NUM_BEAMS)
        last = jnp.clip(jnp.floor(high), -1, NUM_BEAMS - 1)
        return first.astype(jnp.int32), jnp.maximum(last - first + 1, 0).astype(jnp.int32)

    first, count = run(low, high)
    wrapped_first, wrapped_count = run(low - period, high - period)
    near = ~(squared >= NEAR ** 2)  # NaN (a non-finite pose) counts as near: every beam
    seen = scene.valid & ~(squared > max_range ** 2)
    first = jnp.where(near, 0, first)
    count = jnp.where(seen, jnp.where(near, NUM_BEAMS, count), 0)
    wrapped_count = jnp.where(seen & ~near, wrapped_count, 0)
    return jnp.concatenate([first, wrapped_first], -1), jnp.concatenate([count, wrapped_count], -1)


def scan(scene: Scene, pose: jax.Array, max_range: float = DEFAULT_RANGE) -> jax.Array:
    """Ranges of the 720 beams from `pose` (float32 [3]: x, y, yaw), clipped at `max_range`.

    Returns float32 [NUM_BEAMS] in metres, beam k at yaw + BEAM_ANGLES[k]; `max_range` is
    static. The same ranges as `scan_reference` (the same per-pair arithmetic, over a subset of
    pairs that holds every hit), at a fraction of its beam-segment pairs: each segment is
    tested against the beams of its angular interval only (`_beam_spans`), which hold a few
    beams per segment on average where the reference tests all 720. The intervals are cut into
    rows of SPAN consecutive beams (a segment gets ceil(count / SPAN) rows); a row gathers its
    beams' table entries, and its hits are written into the 720 ranges by a scatter-min.

    Rows are tested in a fixed-size first step (loop-free: no host sync on a GPU), any further
    ones in chunks of a `lax.while_loop` only while rows remain, so no hit is ever dropped.
    Under `jax.vmap` the rows of the whole batch are pooled (a custom batching rule): the first
    step tests POOLED_HEAD_ROWS rows per pose of the batch's rows, in whichever poses they
    fall, so its size follows the batch's mean need, where vmapping one pose's program would
    size every pose's work by the busiest pose's (on generated maps at collision-free poses
    the mean need is under half of the maximum). One pose alone tests HEAD_ROWS first, then
    ROW_CHUNK at a time.
    """
    chex.assert_shape(pose, (3,))
    return _pooled_scan(max_range)(scene, jnp.asarray(pose, jnp.float32))


# Rows per pose of a batch's first step under vmap, and per pose of each further chunk: above
# the mean need of collision-free poses on real and generated maps, so that a batch of a few
# dozen poses or more rarely takes the loop (its rows' sum concentrates about the mean).
POOLED_HEAD_ROWS = 256
POOLED_CHUNK_ROWS = 32


@functools.lru_cache(maxsize=None)
def _pooled_scan(max_range: float):
    """`scan` at a static `max_range`: one pose through `_scan_rows` with HEAD_ROWS, a vmapped
    batch through it with the batch's rows pooled (shared by every pose of the batch)."""

    @jax.custom_batching.custom_vmap
    def one(scene, pose):
        return _scan_rows(jax.tree.map(lambda x: x[None], scene), pose[None], max_range, HEAD_ROWS, ROW_CHUNK)[0]

    @one.def_vmap
    def batch(axis_size, in_batched, scene, pose):
        scene_batched, pose_batched = in_batched
        scene = jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size, *x.shape)),
                             scene, scene_batched)
        pose = pose if pose_batched else jnp.broadcast_to(pose, (axis_size, *pose.shape))
        return _scan_rows(scene, pose, max_range, axis_size * POOLED_HEAD_ROWS, axis_size * POOLED_CHUNK_ROWS), True

    return one


def _scan_rows(scenes: Scene, poses: jax.Array, max_range: float, head_rows: int, chunk_rows: int) -> jax.Array:
    """float32 [B, NUM_BEAMS]: `scan` of B scenes (leading axis) from B poses [B, 3], their rows
    in one list: `head_rows` in a first step, then `chunk_rows` per loop iteration while any
    remain. Run g = b * 2N + r is pose b's run r of `_beam_spans`; each row finds its run by a
    running maximum of the runs' start marks (loop-free, no searchsorted)."""
    batch, segments = poses.shape[0], scenes.kind.shape[-1]
    width = NUM_BEAMS + SPAN  # each pose's ranges and table, padded: rows may run past the last beam
    beams = jnp.pad(jax.vmap(_beam_table)(poses), ((0, 0), (0, SPAN), (0, 0))).reshape(batch * width, 5)
    first, count = (x.reshape(-1) for x in jax.vmap(lambda s, p: _beam_spans(s, p, max_range))(scenes, poses))
    rows_of = (count + SPAN - 1) // SPAN  # [B 2N]
    rows_end = jnp.cumsum(rows_of)  # rows of runs 0 .. g
    rows_start = rows_end - rows_of
    total = rows_end[-1]
    runs = jnp.arange(batch * 2 * segments, dtype=jnp.int32)
    fields = tuple(getattr(scenes, f).reshape(-1) for f in ("kind", "offset", "lo", "hi"))  # [B N]

    def test_rows(best, row0, size: int):
        """best with the rows row0 .. row0 + size - 1 tested and written in."""
        row = row0 + jnp.arange(size)
        # the run of each row: the run holding row0, each run that starts after it marked where
        # it starts, and a running maximum
        here = jnp.where((rows_of > 0) & (rows_start >= row0), rows_start - row0, size)
        marks = jnp.full(size, -1, jnp.int32).at[here].max(runs, mode="drop")
        marks = marks.at[0].max(jnp.minimum(jnp.sum(rows_end <= row0, dtype=jnp.int32), runs.shape[0] - 1))
        run = jax.lax.cummax(marks)
        within = row - rows_start[run]  # the row's place in its run
        used = row < total
        pose = run // (2 * segments)
        beam = jnp.where(used, first[run] + within * SPAN, 0)  # [R], the row's first beam
        left = jnp.where(used, count[run] - within * SPAN, 0)  # beams of its run from there on
        segment = pose * segments + run % segments  # run b 2N + r: segment r % N of pose b
        kind, offset, lo, hi = (f[segment][:, None] for f in fields)
        window = jax.vmap(lambda k: jax.lax.dynamic_slice_in_dim(beams, k, SPAN))(pose * width + beam)  # [R, SPAN, 5]
        valid = jnp.arange(SPAN) < left[:, None]
        origin = (poses[pose, 0][:, None], poses[pose, 1][:, None])
        distance = _hit_distances(window, origin, kind, offset, lo, hi, valid)  # [R, SPAN]
        return best.at[(pose * width + beam)[:, None] + jnp.arange(SPAN)].min(_ordered_bits(distance))

    best = test_rows(jnp.full(batch * width, _ordered_bits(jnp.float32(jnp.inf))), 0, head_rows)
    _, best = jax.lax.while_loop(lambda carry: carry[0] < total,
                                 lambda carry: (carry[0] + chunk_rows, test_rows(carry[1], carry[0], chunk_rows)),
                                 (jnp.int32(head_rows), best))
    ranges = jax.lax.bitcast_convert_type(best.reshape(batch, width)[:, :NUM_BEAMS], jnp.float32)
    return jnp.minimum(ranges, jnp.float32(max_range)).astype(jnp.float32)


def _ordered_bits(distance: jax.Array) -> jax.Array:
    """int32 bit patterns of non-negative float32 distances (+inf included), in the same order:
    the scan's scatter-min runs on these. On a GPU XLA emits a scatter with repeated indices as
    atomics, and its emitter has a native atomic min for integers but a compare-and-swap loop
    for floats (MaybeEmitDirectAtomicOperation in its GPU IR emitter). -0.0 (a hit at
    distance 0) becomes +0.0, whose pattern is 0."""
    return jnp.maximum(jax.lax.bitcast_convert_type(jnp.asarray(distance, jnp.float32), jnp.int32), 0)
