"""`make_train(cfg)`: the whole of GACL (or a baseline) as one pure, jittable `lax.scan`.

One outer step ("epoch" in the paper), for S = `cfg.num_envs` task slots (one env each):

    tasks      <- curriculum.propose        (teacher latent -> VAE decode -> repair, or with
                                             probability epsilon a reference task; baselines
                                             draw reference or generated tasks)
    env states <- env.reset(tasks)
    student    <- T = cfg.rollout_steps env steps with auto-reset to the same task, then PPO
    antagonist <- the same T steps on the same tasks, then PPO  (methods with one; side by side
                                             with the student's, through one vmap)
    regret     <- how much better the better agent does than the other (curriculum/regret.py)
    teacher    <- curriculum.observe: transition (state, latent, regret, next state) into its
                  buffer; a PPO update every H_T outer steps

Everything above is one jitted program; metrics are reduced to scalars per outer step, so a
long run's memory stays flat.

Several devices (`cfg.num_devices` = N): the same one jitted scan, partitioned by XLA (GSPMD).
The env-batch axis of the proposed tasks, of the env states and of the rollouts is constrained
to split over a 1-D mesh named "envs" of N devices; the train state (agents, optimisers,
teacher) is replicated. XLA runs each device's share of the env physics and the policy in the
rollouts, and turns means over the env batch into all-reduces. Each PPO epoch shuffles the
whole batch (one permutation, as on one device), then splits every minibatch over the devices
(`ppo.update(shard_minibatches=...)`), so each device takes the gradient of its share and XLA
all-reduces the gradients. The arithmetic is that of one device, up to the order of float sums.
With `num_devices=None` (the default) no mesh and no constraint enter the program.

Sweeps: `train(key, hparams)` takes the SWEEPABLE hyperparameters as traced numbers kept in the
train state, so `jax.vmap(train)(keys, hparams)` runs several values (times seeds) in one
compiled program. The swept `student.*` fields reach PPO as a `ppo.Coefficients` pytree
(`student_coefficients`; the frozen PPOConfig is never touched), `curriculum.epsilon` reaches the
curriculum state through its method's `set_epsilon` (curriculum/base.py's `Method`).

What the loop needs of a curriculum (`cfg.method`'s, from curriculum/registry.py) and of the
env is written in curriculum/base.py.
"""
from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gacl_jax import domains
from gacl_jax import validation as v
from gacl_jax.agents import networks, ppo
from gacl_jax.config import Config
from gacl_jax.curriculum import base, regret, registry
from gacl_jax.envs import randomisation
from gacl_jax.jaxutil import masked_mean

NUM_SNAPSHOT_TASKS = 4  # tasks kept from the latest outer step, for figures of what the teacher wrote
ENV_AXIS = "envs"  # the mesh axis that the env batch is split over (cfg.num_devices)


@struct.dataclass
class TrainState:
    """Everything a run carries from one outer step to the next (add a leading seed axis under vmap).

    student, antagonist: ppo.AgentState (antagonist None for methods without one).
    curriculum:          the curriculum's own state (the teacher for GACL).
    key:                 uint32 [2], the run's PRNG key.
    step:                int32 [], outer steps done.
    nonfinite:           float32 [], 1.0 once any loss, gradient or parameter was NaN or inf.
    snapshot:            the first NUM_SNAPSHOT_TASKS tasks (fewer with fewer envs) of the latest
                         outer step.
    hparams:             {SWEEPABLE field: float32 []}, this run's swept hyperparameters ({} if none).
    """

    student: ppo.AgentState
    antagonist: Any
    curriculum: Any
    key: jax.Array
    step: jax.Array
    nonfinite: jax.Array
    snapshot: Any
    hparams: dict = struct.field(default_factory=dict)


@struct.dataclass
class TrainOutput:
    state: TrainState
    metrics: dict  # name -> [num_outer_steps] (plus leading seed axis under vmap)


def raw_key(key: jax.Array) -> jax.Array:
    """Accept typed (`jax.random.key`) and raw (`PRNGKey`) keys; the train state keeps raw ones
    so that checkpoints hold plain uint32 arrays."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return key


def _index(tree: Any, i: int) -> Any:
    """Entry i of every leaf's leading axis (one agent of a stacked pair)."""
    return jax.tree.map(lambda x: x[i], tree)


def episodes_of(transitions: ppo.Transition) -> dict:
    """{'done': [T, S] episode ends, 'metrics': the env's episode statistics [T, S]}."""
    return {"done": transitions.terminated + transitions.truncated, "metrics": transitions.env_metrics}


def episode_means(episodes: dict, prefix: str) -> dict:
    """Mean of each episode metric over the episodes that ended in the rollout ([T, S] arrays)."""
    done = episodes["done"]
    out = {f"{prefix}/{k}": masked_mean(v, done, empty=0.0) for k, v in episodes["metrics"].items()}
    out[f"{prefix}/episodes"] = jnp.sum(done)
    return out


def normalised_return(episodes: dict, rewards: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """[S]: the mean undiscounted return of the episodes that ended in the window (the partial
    return where none ended), mapped to [0, 1] over the task's achievable range [low, high]."""
    ret = masked_mean(episodes["metrics"]["return"], episodes["done"], axis=0, empty=jnp.sum(rewards, axis=0))
    return jnp.clip((ret - low) / jnp.maximum(high - low, 1e-6), 0.0, 1.0)


# ---- several devices: the env batch split over a mesh -------------------------------------------


def make_mesh(num_devices: int | None) -> Mesh | None:
    """A 1-D Mesh named ENV_AXIS over the first `num_devices` of `jax.devices()` (under
    `jax.distributed`: of every process's devices), or None for None (the plain program).
    ConfigError naming num_devices when there are fewer devices, or when several processes
    would leave some of theirs out."""
    if num_devices is None:
        return None
    count = jax.device_count()
    v.require(num_devices <= count, "num_devices",
              f"asks for {num_devices} devices but jax sees {count} ({jax.default_backend()}: "
              f"{', '.join(str(d) for d in jax.devices())}); on a CPU, set "
              f"XLA_FLAGS=--xla_force_host_platform_device_count={num_devices} before jax starts")
    v.require(jax.process_count() == 1 or num_devices == count, "num_devices",
              f"must be every device of the {jax.process_count()} processes ({count}) under jax.distributed, "
              f"got {num_devices}")
    return Mesh(np.asarray(jax.devices()[:num_devices]), (ENV_AXIS,))


def shard_envs(mesh: Mesh | None, tree: Any, env_axis: int = 0) -> Any:
    """`tree` with axis `env_axis` of every leaf split over the mesh's ENV_AXIS devices (the
    other axes whole); `tree` itself when mesh is None. Under vmap the batched axes stay whole."""
    if mesh is None:
        return tree
    spec = PartitionSpec(*([None] * env_axis), ENV_AXIS)
    return jax.lax.with_sharding_constraint(tree, NamedSharding(mesh, spec))


def replicate(mesh: Mesh | None, tree: Any) -> Any:
    """`tree` whole on every device of the mesh; `tree` itself when mesh is None."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, NamedSharding(mesh, PartitionSpec()))


# ---- sweeps: hyperparameters as traced numbers -------------------------------------------------
# The student's (and antagonist's) PPO coefficients enter the compiled program only as numbers,
# and the teacher's grounding probability lives in the curriculum state; every other field
# changes array shapes or the program itself (one make_train per value for those).
SWEEPABLE = ("curriculum.epsilon", "student.learning_rate", "student.ent_coef", "student.vf_coef",
             "student.clip_eps", "student.gamma", "student.gae_lambda", "student.max_grad_norm")


def sweep_field(name: str) -> str:
    """The SWEEPABLE field that `name` names: itself, or its unique last part ('epsilon')."""
    matches = [f for f in SWEEPABLE if name in (f, f.split(".")[-1])]
    v.require(len(matches) == 1, name, "cannot be swept in one compiled program (it changes array shapes or the "
              f"program: run one make_train per value); sweepable fields: {', '.join(SWEEPABLE)}")
    return matches[0]


def check_hparams(cfg: Config, hparams: dict) -> None:
    """ConfigError unless every key of `hparams` is SWEEPABLE for `cfg.method` and every
    concrete value (a number, or an array of them: a sweep's batch) is one `cfg.override` takes."""
    for field, values in hparams.items():
        v.require(field in SWEEPABLE, field, f"cannot be swept; sweepable fields: {', '.join(SWEEPABLE)}")
        if field == "curriculum.epsilon":
            grounding = [name for name in registry.names() if registry.get(name).grounds]
            v.require(registry.get(cfg.method).grounds, field, f"has no effect: method {cfg.method!r} never grounds "
                      f"(sweep it with {', '.join(grounding)})")
        if not isinstance(values, jax.core.Tracer):
            for x in np.ravel(np.asarray(values, np.float64)):
                cfg.override({field: float(x)})


def student_coefficients(cfg: Config, hparams: dict) -> ppo.Coefficients:
    """cfg.student's numeric hyperparameters, the swept `student.*` fields of `hparams` (traced
    float32 []) in place of the config's; `check_hparams` checked those values where they were
    concrete."""
    swept = {k.split(".", 1)[1]: x for k, x in hparams.items() if k.startswith("student.")}
    return ppo.Coefficients.of(cfg.student).replace(**swept)


def make_train(cfg: Config, reference: Any = None, vae_params: Any = None, verbose: bool = False,
               domain: domains.Domain | None = None) -> Callable:
    """Build `train(key, hparams=None) -> TrainOutput` for `cfg`.

    reference:  the reference task set T_real (a task pytree with a leading axis); default: the
                domain's default reference set (`DomainSpec.default_reference`).
    vae_params: a trained task VAE; default: trained here on `reference` (methods that need one).
    domain:     a hand-made `domains.Domain` instead of the registered one of cfg.env, e.g. over
                `envs.wrappers.TaskAdapter`; without a codec, `domains.CODECLESS_METHODS` only.
    hparams:    {SWEEPABLE field: float []}: values that replace cfg's for this run, traced, so
                `jax.vmap(train)(keys, hparams)` sweeps them in one program (default: cfg's).
    With `cfg.physics` on, the student env runs randomised physics (envs/randomisation.py).
    With `cfg.num_devices` = N, the envs are split over N devices (see the module docstring);
    the train state comes out replicated on them (ConfigError if jax sees fewer than N); train,
    init and run are then jitted functions (called eagerly, the program would mix arrays
    committed to the mesh with arrays on one device).
    Also exposed: `train.init(key, hparams=None) -> TrainState`, `train.run(state, num_steps)
    -> (state, metrics)` (num_steps static) for running the same scan in chunks, and
    `train.env`, `train.curriculum`, `train.reference`, `train.network`, `train.mesh` (None
    without cfg.num_devices).
    """
    mesh = make_mesh(cfg.num_devices)
    shard_minibatches = None if mesh is None else functools.partial(shard_envs, mesh, env_axis=1)
    if domain is None:
        domain = domains.make(cfg, reference)
    else:
        domains.check_custom(cfg, domain, reference)
    env = randomisation.randomised(domain.env, cfg.physics)
    method = registry.get(cfg.method)
    curriculum = method.build(cfg, domain, vae_params, verbose)
    network = networks.make_network(cfg.student, env.action_size)
    num_slots, num_steps = cfg.num_envs, cfg.rollout_steps
    num_snapshot = min(NUM_SNAPSHOT_TASKS, num_slots)
    agents_per_step = 2 if curriculum.needs_antagonist else 1

    def init(key: jax.Array, hparams: dict | None = None) -> TrainState:
        hparams = dict(hparams or {})
        check_hparams(cfg, hparams)
        hparams = {k: jnp.asarray(x, jnp.float32) for k, x in hparams.items()}
        key = raw_key(key)
        key, k_s, k_a, k_c = jax.random.split(key, 4)
        student = ppo.init_agent(cfg.student, network, k_s, env.observation_size)
        antagonist = ppo.init_agent(cfg.student, network, k_a, env.observation_size) \
            if curriculum.needs_antagonist else None
        cstate = curriculum.init(k_c)
        if "curriculum.epsilon" in hparams:
            cstate = method.set_epsilon(cstate, hparams["curriculum.epsilon"])
        # as many tasks as each outer step keeps, whatever the reference set's size
        snapshot = jax.tree.map(lambda x: x[np.arange(num_snapshot) % x.shape[0]], domain.reference)
        return replicate(mesh, TrainState(student=student, antagonist=antagonist, curriculum=cstate, key=key,
                                          step=jnp.int32(0), nonfinite=jnp.float32(0.0), snapshot=snapshot,
                                          hparams=hparams))

    def outer_step(ts: TrainState, _) -> tuple[TrainState, dict]:
        coefficients = student_coefficients(cfg, ts.hparams)
        key, k_prop, k_reset, k_roll_s, k_roll_a, k_upd_s, k_upd_a, k_obs = jax.random.split(ts.key, 8)
        tasks, proposal = curriculum.propose(ts.curriculum, k_prop)
        tasks = shard_envs(mesh, tasks)
        first = shard_envs(mesh, jax.vmap(env.reset)(jax.random.split(k_reset, num_slots), tasks))
        # the slots the agents' policies learn from (all but robust PLR's new levels)
        policy_mask = jnp.broadcast_to(proposal.student_mask, (num_steps, num_slots))

        def learn(agent, key_roll, key_update):
            """One agent's T steps on the outer step's tasks, its regret scores and PPO update.
            Every outer step starts fresh episodes, so a recurrent agent's hidden state starts at
            zeros (ppo.rollout carries it through the window and resets it at each done)."""
            _, tr, last = ppo.rollout(cfg.student, network, agent, env, first, key_roll, num_steps)
            tr, last = shard_envs(mesh, tr, env_axis=1), shard_envs(mesh, last)
            scores = regret.agent_scores(tr, last, coefficients.gamma, coefficients.gae_lambda)
            agent, m = ppo.update(cfg.student, network, agent, tr, last, key_update, policy_mask=policy_mask,
                                  shard_minibatches=shard_minibatches, coefficients=coefficients)
            return agent, m, episodes_of(tr), scores, tr.reward

        # The student and the antagonist (methods with one) learn side by side through one vmap:
        # one rollout of [2, S] envs instead of two of [S] in sequence, so at the paper's 128 envs,
        # where each env step is bound by kernel latency rather than work, the antagonist costs
        # little; the arithmetic is each agent's own. The price is memory: both rollouts are held
        # at once (nav observations at 4096 envs, T = 256: 3 GiB per agent).
        agents = [ts.student] + ([ts.antagonist] if curriculum.needs_antagonist else [])
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *agents)
        learned, m_agents, episodes, scores, rewards = jax.vmap(learn)(
            stacked, jnp.stack([k_roll_s, k_roll_a][:len(agents)]), jnp.stack([k_upd_s, k_upd_a][:len(agents)]))
        metrics, nonfinite = {}, ts.nonfinite
        for i, name in enumerate(("student", "antagonist")[:len(agents)]):
            metrics.update(episode_means(_index(episodes, i), name))
            metrics.update({f"{name}/{k}": v for k, v in _index(m_agents, i).items()})
            nonfinite = jnp.maximum(nonfinite, m_agents["nonfinite"][i])
        last = len(agents) - 1  # without an antagonist, the student's scores stand for both
        student, antagonist = _index(learned, 0), (_index(learned, 1) if last else ts.antagonist)
        scores_s, scores_a = _index(scores, 0), _index(scores, last)

        low, high = jax.vmap(env.return_range)(tasks)
        results = base.Results(student=scores_s, antagonist=scores_a,
                                  student_return_norm=normalised_return(_index(episodes, 0), rewards[0], low, high))
        cstate, m_c = curriculum.observe(ts.curriculum, proposal, results, k_obs)
        metrics.update(m_c)
        nonfinite = jnp.maximum(nonfinite, m_c.get(base.NONFINITE_METRIC, jnp.float32(0.0)))

        metrics.update(domain.difficulty_metrics(tasks, proposal.grounded))
        metrics["grounded_share"] = jnp.mean(proposal.grounded.astype(jnp.float32))
        metrics["student_return_norm"] = jnp.mean(results.student_return_norm)
        done_steps = (ts.step + 1).astype(jnp.float32) * (num_slots * num_steps)
        metrics["env_steps_student"] = done_steps
        metrics["env_steps_total"] = done_steps * agents_per_step
        metrics["nonfinite"] = nonfinite
        new = TrainState(student=student, antagonist=antagonist, curriculum=cstate, key=key, step=ts.step + 1,
                         nonfinite=nonfinite,
                         snapshot=jax.tree.map(lambda x: x[:num_snapshot], tasks), hparams=ts.hparams)
        return replicate(mesh, (new, metrics))

    def run(ts: TrainState, num_outer_steps: int) -> tuple[TrainState, dict]:
        return jax.lax.scan(outer_step, ts, None, length=num_outer_steps)

    def train(key: jax.Array, hparams: dict | None = None) -> TrainOutput:
        state, metrics = run(init(key, hparams), cfg.num_outer_steps)
        return TrainOutput(state=state, metrics=metrics)

    if mesh is not None:
        init, run = jax.jit(init), jax.jit(run, static_argnums=1)
        train = jax.jit(train)
    train.init, train.run = init, run
    train.env, train.curriculum, train.network, train.domain = env, curriculum, network, domain
    train.reference, train.mesh = domain.reference, mesh
    return train
