"""The PLR level buffer and curricula (plr, accel, gacl_plr): prioritisation against NumPy,
buffer invariants, insertion against a sequential reference, replay of a high-regret level,
ACCEL's edits, and tiny make_train runs (slow: each compiles a whole training program).

The fast tests drive `PLRCurriculum` on toy levels: a task is a point-mass goal (tests/toy_env.py)
and the "VAE" decodes a 2-d latent to the goal itself, so that scores can be functions of the
level and every compiled function stays small.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import gacl_jax as gj
from gacl_jax import ConfigError
from gacl_jax.curriculum import base, plr
from gacl_jax.curriculum.regret import AgentScores
from toy_env import PointTask

L = 2  # latent size = goal size
NUM_REFERENCE = 10
REFERENCE = PointTask(goal=jnp.stack([jnp.arange(NUM_REFERENCE, dtype=jnp.float32) / NUM_REFERENCE,
                                      jnp.zeros(NUM_REFERENCE)], axis=1))
REFERENCE_LATENTS = REFERENCE.goal


def toy_decode(z, key):
    none = jnp.zeros(z.shape[0], bool)
    return PointTask(goal=z), {"repaired": none, "replaced": none}


def toy_curriculum(method="plr", num_slots=4, **settings):
    return plr.PLRCurriculum(plr.PLRSettings(**settings), REFERENCE, REFERENCE_LATENTS, num_slots, latent_bound=3.0,
                             edits=method == "accel", decode=toy_decode)


def toy_results(goals, key):
    """Scores of a level from its goal: pvl = x-coordinate (level i of the reference: i / 10),
    max_return noisy around it, first_value noise."""
    k_ret, k_val = jax.random.split(key)
    n = goals.shape[0]
    scores = AgentScores(mean_return=goals[:, 0], max_return=goals[:, 0] + jax.random.normal(k_ret, (n,)),
                         first_value=jax.random.normal(k_val, (n,)), positive_value_loss=goals[:, 0])
    return base.Results(student=scores, antagonist=scores, student_return_norm=jnp.zeros(n))


def step_fn(curriculum):
    def step(state, key):
        k_prop, k_res, k_obs = jax.random.split(key, 3)
        _, proposal = curriculum.propose(state, k_prop)
        new_state, metrics = curriculum.observe(state, proposal, toy_results(proposal.levels.tasks.goal, k_res), k_obs)
        return new_state, proposal, metrics

    return jax.jit(step)


# One compiled step per curriculum shape, shared by the tests below.
CURATED = toy_curriculum(new_levels="reference", capacity=6)          # dedup, robust
UNCURATED = toy_curriculum(new_levels="reference", capacity=6, deduplicate=False, robust=False, score="max_mc")
STEP_CURATED, STEP_UNCURATED = step_fn(CURATED), step_fn(UNCURATED)


def run(curriculum, step, seed, num_steps):
    state = curriculum.init(jax.random.key(seed))
    history = []
    for key in jax.random.split(jax.random.key(seed + 1), num_steps):
        new_state, proposal, metrics = step(state, key)
        history.append((state, proposal, new_state, metrics))
        state = new_state
    return history


# ---- config --------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("capacity", 0), ("replay_prob", 1.5), ("min_fill", -0.1),
                                          ("temperature", 0.0), ("staleness", 2.0), ("score", "l1"),
                                          ("robust", 1), ("deduplicate", "yes"), ("new_levels", "dr"),
                                          ("edit_std", 0.0)])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"curriculum.plr.{field}"):
        plr.PLRSettings(**{field: value})


def test_config_fields_read_from_strings_and_round_trip():
    cfg = gj.Config.preset("nav", "tiny").override({"method": "accel", "curriculum.plr.robust": "false",
                                                    "curriculum.plr.capacity": "64", "curriculum.plr.score": "max_mc"})
    assert (cfg.curriculum.plr.robust, cfg.curriculum.plr.capacity, cfg.curriculum.plr.score) == (False, 64, "max_mc")
    assert gj.Config.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="curriculum.plr.capacity"):
        cfg.override({"curriculum.plr.capacity": "0"})


def test_settings_under_their_old_names_load_from_files_and_are_refused_as_overrides():
    """config.json files written before the PLR settings moved into curriculum.plr still load;
    an override under an old name is an error that names the new one."""
    cfg = gj.Config.preset("nav", "tiny", **{"curriculum.plr.capacity": 64, "curriculum.plr.edit_std": 0.2})
    old = cfg.to_dict()
    settings = old["curriculum"].pop("plr")
    old["curriculum"].update({("accel_edit_std" if k == "edit_std" else f"plr_{k}"): x for k, x in settings.items()})
    assert gj.Config.from_dict(old) == cfg
    with pytest.raises(ConfigError, match="curriculum.plr_capacity: moved to curriculum.plr.capacity"):
        cfg.override({"curriculum.plr_capacity": 8})
    with pytest.raises(ConfigError, match="plr_capacity: is given twice"):
        gj.Config.from_dict({**old, "curriculum": {**old["curriculum"], "plr": {"capacity": 8}}})


def test_curricula_without_a_decoder_are_refused():
    with pytest.raises(ConfigError, match="needs the VAE decoder"):
        plr.PLRCurriculum(plr.PLRSettings(new_levels="reference"), REFERENCE, REFERENCE_LATENTS, 4, latent_bound=3.0,
                          edits=True)


# ---- fingerprints and prioritisation ---------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(a=st.lists(st.integers(0, 1), min_size=9, max_size=9), flip=st.integers(0, 8))
def test_fingerprints_equal_exactly_for_equal_tasks(a, flip):
    grid = np.array(a, np.uint8).reshape(1, 3, 3)
    other = grid.copy()
    other.reshape(-1)[flip] ^= 1
    tasks = {"grid": jnp.asarray(np.concatenate([grid, grid, other])), "x": jnp.float32([[0.5], [0.5], [0.5]])}
    f = np.asarray(plr.fingerprint(tasks))
    assert f.shape == (3, 2) and f.dtype == np.uint32
    np.testing.assert_array_equal(f[0], f[1])
    assert not np.array_equal(f[0], f[2])
    moved = dict(tasks, x=jnp.float32([[0.5], [-0.5], [0.5]]))  # a float leaf counts too (sign bit)
    assert not np.array_equal(np.asarray(plr.fingerprint(moved))[1], f[1])


def numpy_probabilities(scores, staleness, filled, temperature, rho):
    """PLR's replay distribution in float64: rank among the filled entries (ties by index)."""
    p = np.zeros(len(scores))
    idx = np.flatnonzero(filled)
    if len(idx) == 0:
        return p
    order = idx[np.argsort(-scores[idx], kind="stable")]
    rank = np.zeros(len(scores))
    rank[order] = np.arange(1, len(idx) + 1)
    h = np.zeros(len(scores))
    h[idx] = (1.0 / rank[idx]) ** (1.0 / temperature)
    stale = np.where(filled, staleness, 0).astype(np.float64)
    by_staleness = stale / stale.sum() if stale.sum() > 0 else filled / filled.sum()
    return (1 - rho) * h / h.sum() + rho * by_staleness


_probabilities = jax.jit(plr.replay_probabilities)
C_PROB = 7


@settings(max_examples=40, deadline=None)
@given(scores=st.lists(st.integers(-3, 3), min_size=C_PROB, max_size=C_PROB),  # small ints: many ties
       staleness=st.lists(st.integers(0, 5), min_size=C_PROB, max_size=C_PROB),
       filled=st.lists(st.booleans(), min_size=C_PROB, max_size=C_PROB),
       temperature=st.floats(0.1, 3.0), rho=st.floats(0.0, 1.0))
def test_replay_probabilities_match_numpy(scores, staleness, filled, temperature, rho):
    scores = np.array(scores, np.float32) / 3
    buffer = plr.empty_buffer(plr.Levels(PointTask(goal=jnp.zeros((1, 2))), jnp.zeros((1, L)), jnp.zeros(1, bool)),
                              C_PROB)
    buffer = buffer.replace(scores=jnp.asarray(scores), staleness=jnp.asarray(staleness, jnp.int32),
                            filled=jnp.asarray(filled))
    got = np.asarray(_probabilities(buffer, jnp.float32(temperature), jnp.float32(rho)))
    want = numpy_probabilities(scores.astype(np.float64), np.array(staleness), np.array(filled), temperature, rho)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    assert np.isclose(got.sum(), 1.0 if any(filled) else 0.0, atol=1e-5)


# ---- insertion against a sequential reference ------------------------------------------------

C_REC, S_REC = 5, 6
_record = jax.jit(plr.record)


def sequential_record(buffer, fps, visit, candidate, scores, max_returns):
    """Visits first (mean score, best return, staleness 0; the rest age), then each candidate in
    slot order replaces the lowest-scoring entry when higher (or takes an empty one)."""
    entries = {}
    for c in np.flatnonzero(buffer["filled"]):
        visitors = [s for s in range(len(visit)) if visit[s] == c]
        entries[c] = dict(fp=tuple(buffer["fps"][c]),
                          score=np.mean([scores[s] for s in visitors]) if visitors else buffer["scores"][c],
                          max_return=max([buffer["max_returns"][c]] + [max_returns[s] for s in visitors]),
                          staleness=0 if visitors else buffer["staleness"][c] + 1)
    kept = list(entries.values())
    for s in np.flatnonzero(candidate):
        new = dict(fp=tuple(fps[s]), score=scores[s], max_return=max_returns[s], staleness=0)
        if len(kept) < C_REC:
            kept.append(new)
        else:
            low = int(np.argmin([e["score"] for e in kept]))
            if new["score"] > kept[low]["score"]:
                kept[low] = new
    return {e["fp"]: (e["score"], e["max_return"], e["staleness"]) for e in kept}


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_record_matches_sequential_insertion(seed):
    rng = np.random.default_rng(seed)
    buffer = dict(fps=np.stack([np.arange(C_REC), np.full(C_REC, 7)], 1).astype(np.uint32),
                  scores=rng.normal(size=C_REC).astype(np.float32),
                  max_returns=rng.normal(size=C_REC).astype(np.float32),
                  staleness=rng.integers(0, 9, C_REC).astype(np.int32), filled=rng.random(C_REC) < 0.7)
    fps = np.stack([100 + np.arange(S_REC), np.full(S_REC, 7)], 1).astype(np.uint32)
    visit = np.where(rng.random(S_REC) < 0.4, rng.choice(np.flatnonzero(buffer["filled"]), S_REC), -1) \
        if buffer["filled"].any() else np.full(S_REC, -1)
    candidate = (visit < 0) & (rng.random(S_REC) < 0.8)
    scores = rng.normal(size=S_REC).astype(np.float32)
    max_returns = rng.normal(size=S_REC).astype(np.float32)

    levels = plr.Levels(PointTask(goal=jnp.zeros((C_REC, 2))), jnp.zeros((C_REC, L)), jnp.zeros(C_REC, bool))
    start = plr.LevelBuffer(levels=levels, fingerprints=jnp.asarray(buffer["fps"]),
                            scores=jnp.asarray(buffer["scores"]), max_returns=jnp.asarray(buffer["max_returns"]),
                            staleness=jnp.asarray(buffer["staleness"]), filled=jnp.asarray(buffer["filled"]))
    arrivals = plr.Levels(PointTask(goal=jnp.zeros((S_REC, 2))), jnp.zeros((S_REC, L)), jnp.zeros(S_REC, bool))
    out, inserted = _record(start, arrivals, jnp.asarray(fps), jnp.asarray(visit, jnp.int32), jnp.asarray(candidate),
                            jnp.asarray(scores), jnp.asarray(max_returns))
    f = np.asarray(out.filled)
    got = {tuple(fp): (s, m, t) for fp, s, m, t in zip(np.asarray(out.fingerprints)[f], np.asarray(out.scores)[f],
                                                       np.asarray(out.max_returns)[f], np.asarray(out.staleness)[f])}
    want = sequential_record(buffer, fps, visit, candidate, scores, max_returns)
    assert got.keys() == want.keys()
    for fp, (score, max_return, staleness) in want.items():
        np.testing.assert_allclose(got[fp][:2], (score, max_return), rtol=1e-5, atol=1e-6)
        assert got[fp][2] == staleness
    in_buffer = {tuple(fp) for fp in np.asarray(out.fingerprints)[f]}
    np.testing.assert_array_equal(np.asarray(inserted), [tuple(fp) in in_buffer for fp in fps])


@pytest.mark.parametrize("score", ["pvl", "max_mc"])
def test_level_scores_use_the_entry_record_for_max_mc(score):
    rng = np.random.default_rng(0)
    levels = plr.Levels(PointTask(goal=jnp.zeros((C_REC, 2))), jnp.zeros((C_REC, L)), jnp.zeros(C_REC, bool))
    record_ = rng.normal(size=C_REC).astype(np.float32)
    buffer = plr.empty_buffer(levels, C_REC).replace(max_returns=jnp.asarray(record_))
    visit = np.array([-1, 0, 2, 2, -1, 4])
    student = AgentScores(*(jnp.asarray(rng.normal(size=S_REC), jnp.float32) for _ in range(4)))
    scores, best = plr.level_scores(score, buffer, jnp.asarray(visit), student)
    window = np.asarray(student.max_return)
    want_best = np.where(visit >= 0, np.maximum(record_[visit], window), window)
    np.testing.assert_allclose(np.asarray(best), want_best)
    want = np.asarray(student.positive_value_loss) if score == "pvl" else want_best - np.asarray(student.first_value)
    np.testing.assert_allclose(np.asarray(scores), want, rtol=1e-6)


# ---- buffer invariants over curriculum runs --------------------------------------------------


def entries(buffer):
    """{fingerprint: (score, staleness)} of the filled entries, and how many there are."""
    f = np.asarray(buffer.filled)
    fps = [tuple(x) for x in np.asarray(buffer.fingerprints)[f]]
    return dict(zip(fps, zip(np.asarray(buffer.scores)[f], np.asarray(buffer.staleness)[f]))), len(fps)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2 ** 20))
def test_buffer_invariants_with_deduplication(seed):
    capacity = CURATED.settings.capacity
    for before, proposal, after, metrics in run(CURATED, STEP_CURATED, seed, 12):
        old, _ = entries(before.buffer)
        new, size = entries(after.buffer)
        assert size <= capacity
        assert len(new) == size, "two filled entries hold the same level"
        np.testing.assert_array_equal(np.asarray(after.buffer.fingerprints)[np.asarray(after.buffer.filled)],
                                      np.asarray(plr.fingerprint(after.buffer.levels.tasks))[
                                          np.asarray(after.buffer.filled)])
        ran = {tuple(x) for x in np.asarray(plr.fingerprint(proposal.levels.tasks))}
        for fp, (_, staleness) in new.items():
            if fp in ran:
                assert staleness == 0, "a level that ran keeps its staleness"
            else:
                assert fp in old and staleness == old[fp][1] + 1, "a level that did not run must age by one"
        # robust PLR: the student learns exactly from the replayed slots; replays need a filled buffer
        np.testing.assert_array_equal(np.asarray(proposal.student_mask), np.asarray(proposal.replay))
        if len(old) < CURATED.min_fill:
            assert not np.asarray(proposal.replay).any()
        assert float(metrics["plr/buffer_size"]) == size


def test_without_deduplication_duplicates_appear_and_every_slot_trains():
    duplicates = 0
    for _, proposal, after, _ in run(UNCURATED, STEP_UNCURATED, 3, 12):
        new, size = entries(after.buffer)
        duplicates += size - len(new)
        assert np.asarray(proposal.student_mask).all()
        assert np.isfinite(np.asarray(after.buffer.scores)[np.asarray(after.buffer.filled)]).all()
    assert duplicates > 0, "10 reference levels drawn into 6 entries without a check should repeat"


# ---- the high-regret level is replayed most --------------------------------------------------


def test_one_high_regret_level_is_replayed_far_more_than_the_others():
    """Eight reference levels, score i/10 for level i, except level 3 scores 10: after filling,
    level 3 (rank 1) should take about (1 - rho) * 0.87 + its staleness share of the replays."""
    goals = REFERENCE.goal[:8]
    reference = PointTask(goal=goals)
    curriculum = plr.PLRCurriculum(plr.PLRSettings(new_levels="reference", capacity=8), reference, goals, 8,
                                   latent_bound=3.0)

    def step(state, key):
        k_prop, k_res, k_obs = jax.random.split(key, 3)
        _, proposal = curriculum.propose(state, k_prop)
        results = toy_results(proposal.levels.tasks.goal, k_res)
        hot = proposal.levels.tasks.goal[:, 0] == goals[3, 0]
        results = results.replace(student=results.student.replace(
            positive_value_loss=jnp.where(hot, 10.0, results.student.positive_value_loss)))
        return curriculum.observe(state, proposal, results, k_obs)[0], proposal

    step = jax.jit(step)
    state = curriculum.init(jax.random.key(0))
    counts = np.zeros(8)
    for key in jax.random.split(jax.random.key(1), 80):
        state, proposal = step(state, key)
        level = np.rint(np.asarray(proposal.levels.tasks.goal[:, 0]) * NUM_REFERENCE).astype(int)
        np.add.at(counts, level[np.asarray(proposal.replay)], 1)
    assert counts.sum() > 200
    others = np.delete(counts, 3)
    assert counts[3] > 0.5 * counts.sum(), counts
    assert counts[3] > 4 * others.max(), counts


# ---- ACCEL's edits ---------------------------------------------------------------------------

ACCEL = toy_curriculum("accel", num_slots=8, capacity=16, min_fill=0.25, edit_std=0.05)
STEP_ACCEL = step_fn(ACCEL)


def test_accel_children_are_small_edits_of_replayed_latents_and_plr_makes_none():
    history = run(ACCEL, STEP_ACCEL, 0, 10)
    children = 0
    for (_, proposal, after, _), (_, next_proposal, _, _) in zip(history, history[1:]):
        np.testing.assert_array_equal(np.asarray(after.has_child), np.asarray(proposal.replay))
        child = np.asarray(next_proposal.child)
        assert not (child & np.asarray(next_proposal.replay)).any()
        assert (child == (np.asarray(proposal.replay) & ~np.asarray(next_proposal.replay))).all()
        parent = np.asarray(proposal.levels.latents)[child]
        ran = np.asarray(next_proposal.levels.latents)[child]
        np.testing.assert_array_equal(ran, np.asarray(next_proposal.levels.tasks.goal)[child])  # decoded child
        step = np.abs(ran - parent)
        assert np.all(step < 0.05 * 6) and (len(step) == 0 or 0.005 < step.mean() < 0.1)
        children += child.sum()
    assert children > 5
    # plr differs from accel only in its state (edits off): accel's compiled step, given plr's
    # state, never runs a child
    plain = toy_curriculum("plr", num_slots=8, capacity=16, min_fill=0.25, edit_std=0.05)
    state = plain.init(jax.random.key(0))
    assert bool(ACCEL.init(jax.random.key(0)).edits) and not bool(state.edits)
    for key in jax.random.split(jax.random.key(1), 6):
        state, proposal, _ = STEP_ACCEL(state, key)
        assert np.asarray(proposal.replay).any() or not np.asarray(state.buffer.filled).all()
        assert not np.asarray(proposal.child).any()


# ---- make_train on nav (each compiles a training program: slow) --------------------------------

MAY_BE_NAN = ("student_return_norm_teacher", "student_return_norm_grounded", "decode_repaired", "decode_replaced")


def _tiny_nav(method):
    return gj.Config.preset("nav", "tiny", reference_size=16, method=method,
                            **{"curriculum.plr.capacity": 8})


@pytest.fixture(scope="module")
def nav_reference():
    return gj.tasks.reference.generated_reference(jax.random.PRNGKey(3), 16, _tiny_nav("plr").barn)


def _run_in_steps(method, reference, num_steps=3):
    train = gj.make_train(_tiny_nav(method), reference=reference)
    state = jax.jit(train.init)(jax.random.PRNGKey(0))
    one_step = jax.jit(functools.partial(train.run, num_outer_steps=1))
    out = []
    for _ in range(num_steps):
        new, metrics = jax.block_until_ready(one_step(state))
        out.append((state, new, jax.tree.map(lambda x: np.asarray(x)[0], metrics)))
        state = new
    return out


def _check_finite(metrics):
    for k, x in metrics.items():
        if k not in MAY_BE_NAN:
            assert np.isfinite(x), f"{k} = {x}"


def _actor_unchanged(before, after):
    a = before.params["params"]
    b = after.params["params"]
    same = [np.array_equal(a[k]["kernel"], b[k]["kernel"]) for k in a if k.startswith("actor")]
    critic = [np.array_equal(a[k]["kernel"], b[k]["kernel"]) for k in a if k.startswith("critic")]
    return all(same), not any(critic)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["plr", "accel"])  # one program: edits are data in the state
def test_plr_and_accel_train_on_nav(method, nav_reference):
    steps = _run_in_steps(method, nav_reference)
    for _, _, metrics in steps:
        _check_finite(metrics)
    before, after, metrics = steps[0]
    # the first step has nothing to replay: robust PLR leaves the student's policy untouched
    assert metrics["plr/replay_share"] == 0.0 and metrics["plr/buffer_size"] > 0
    actor_same, critic_moved = _actor_unchanged(before.student, after.student)
    assert actor_same and critic_moved
    assert after.antagonist is None
    assert any(m["plr/replay_share"] > 0 for _, _, m in steps[1:])


@pytest.mark.slow
def test_gacl_plr_trains_on_nav(nav_reference):
    steps = _run_in_steps("gacl_plr", nav_reference)
    for _, _, metrics in steps:
        _check_finite(metrics)
        assert "regret" in metrics and "antagonist/value_loss" in metrics
    before, after, _ = steps[0]
    assert _actor_unchanged(before.antagonist, after.antagonist)[0]
    assert bool(after.curriculum.teacher.switches.mask_grounded)
