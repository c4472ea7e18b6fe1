"""The domain registry: everything that differs between envs, in one place per domain.

A domain is a `DomainSpec` registered under a name (`Config.env` names it): its env factory,
its default reference set and how a user's reference set is checked, the difficulty of its
tasks, its metric names and its `TaskCodec` (how a task becomes an image for the task VAE and
how an image or a teacher's action becomes a valid task again). The rest of the package takes
a domain (or its codec) and never branches on the env's name.

    from gacl_jax import domains
    domains.register("mine", domains.DomainSpec(make_env=..., default_reference=..., ...))
    cfg = gacl_jax.Config.preset("mine", "tiny", method="gacl")   # every method trains on it

The built-in domains "nav" (gacl_jax/domains/nav.py) and "quadruped" (domains/quadruped.py)
are imported on first use, so `import gacl_jax` builds neither.

`make(cfg, reference)` binds the spec of `cfg.env` to a config and a reference set: a `Domain`,
which train.py, evaluation.py and the curricula use.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp

from gacl_jax import validation as v
from gacl_jax.jaxutil import masked_mean

REFERENCE_SEED = 20250101  # the generated default reference set T_real
HELD_OUT_SEED = 777_000_777  # evaluation tasks: a reserved seed, never used for training
# The methods that a `Domain` without a codec trains with (`make_train(cfg, domain=...)`): they
# need nothing of a domain but its env, reference tasks and difficulty.
CODECLESS_METHODS = ("base", "manual", "dr")


class TaskCodec(Protocol):
    """How a domain's tasks meet the task VAE and PAIRED's writer. A frozen, hashable dataclass
    (jitted VAE functions are cached on it), built from the config sections it needs by
    `DomainSpec.codec(cfg)`. Every method but `check` is jittable; batches have a leading [n].

    name:      the domain's name (recorded in VAE checkpoints).
    shape:     (H, W) of a task image; channels: C.
    flip_axes: axes of an image batch [n, H, W, C] along which a mirrored task is a task of the
               same kind (the VAE's data augmentation); () for none.
    """

    name: str
    shape: tuple[int, int]
    channels: int
    flip_axes: tuple[int, ...]

    def check(self, tasks: Any) -> None:
        """TaskError unless `tasks` is a batch [n >= 1] of this domain's task type with its
        field shapes (always) and valid values (where the arrays are concrete: outside jit)."""

    def to_image(self, tasks: Any) -> jax.Array:
        """Tasks [n] -> float32 [n, H, W, C], normalised to about unit scale."""

    def nll(self, out: jax.Array, target: jax.Array) -> jax.Array:
        """Negative log-likelihood [n] of images `target` under the decoder output `out` (both
        [n, H, W, C]): the VAE's reconstruction term, and what it reports."""

    def loss(self, out: jax.Array, target: jax.Array) -> jax.Array:
        """The reconstruction term the VAE minimises per image [n]: `nll`, or more."""

    def reconstruction(self, out: jax.Array) -> jax.Array:
        """Decoder output [n, H, W, C] -> what `vae.reconstruct` returns (the domain's units)."""

    def to_tasks(self, out: jax.Array, reference: Any, key: jax.Array | None) -> tuple[Any, dict]:
        """Decoder output [n, H, W, C] (any finite values) -> (valid tasks [n], stats): the
        repair. `reference` (tasks [N], or None) and `key` may supply replacements for outputs
        that cannot be repaired. stats: 'repaired' bool [n] (the output was changed to make it
        valid), 'replaced' bool [n] (a replacement was taken instead)."""

    def random_images(self, key: jax.Array, n: int) -> jax.Array:
        """n task-agnostic random images [n, H, W, C] (CLUTR's VAE data, `vae.data = "random"`)."""

    def generator_images(self, key: jax.Array, n: int) -> jax.Array:
        """n images [n, H, W, C] of the domain's own task generator (`vae.data = "reference+generator"`)."""

    def direct_writer(self, reference: Any) -> tuple[int, Callable]:
        """PAIRED's writer without a VAE: (action size A, write(action [S, A], key) -> (tasks
        [S], stats as in `to_tasks`)); the action is bounded by the teacher's policy."""


@dataclasses.dataclass(frozen=True)
class DomainSpec:
    """What a domain registers. Every callable takes the whole `Config` and picks its sections.

    make_env(cfg) -> Env:      the student env (envs/base.py); its `sample_target_tasks(key, n)`
                               is the deployment distribution (dr, held-out evaluation).
    default_reference(cfg, key, n) -> tasks [n]:  the reference set when the user gives none.
    check_reference(cfg, tasks) -> tasks:  a user's reference set validated outside jit;
                               TaskError naming "reference.<field>" and the problem.
    difficulty(cfg, tasks [n]) -> float32 [n]:  how hard each task is (the manual curriculum's
                               order, the difficulty metrics); NaN where undefined.
    codec(cfg) -> TaskCodec:   see `TaskCodec`.
    metrics:                   the episode metrics that tables report, in their order (evaluate's
                               format_report, experiments/evaluate.py, experiments/reproduce.py).
    check_config(cfg):         ConfigError for values of cfg that this domain cannot run.
    draw_task(fig, position, task):  one task (its fields as numpy arrays, no batch axis) drawn
                               into `fig.add_subplot(*position)`, returning the axes (viz.py).
    has_levels:                `sample_target_tasks(key, n, level=L)` exists (difficulty levels
                               in [0, 1], as the quadruped's terrain generator has).
    controllers:               the names of `gacl_jax.controllers` that drive this domain's env.
    """

    make_env: Callable[[Any], Any]
    default_reference: Callable[[Any, jax.Array, int], Any]
    check_reference: Callable[[Any, Any], Any]
    difficulty: Callable[[Any, Any], jax.Array]
    codec: Callable[[Any], TaskCodec]
    metrics: tuple[str, ...]
    check_config: Callable[[Any], None] = lambda cfg: None
    draw_task: Callable[[Any, tuple, dict], Any] | None = None
    has_levels: bool = False
    controllers: tuple[str, ...] = ()

    def __post_init__(self):
        for name in ("make_env", "default_reference", "check_reference", "difficulty", "codec", "check_config"):
            v.require(callable(getattr(self, name)), name, f"must be callable, got {getattr(self, name)!r}")
        v.require(isinstance(self.metrics, tuple) and len(self.metrics) > 0 and
                  all(isinstance(m, str) for m in self.metrics), "metrics",
                  f"must be a non-empty tuple of metric names, got {self.metrics!r}")


_BUILTIN = {"nav": "gacl_jax.domains.nav", "quadruped": "gacl_jax.domains.quadruped"}
BUILTIN = tuple(_BUILTIN)
_REGISTRY: dict[str, DomainSpec] = {}


def register(name: str, spec: DomainSpec) -> None:
    """Register `spec` under `name`, which `Config.env` then accepts. Registering a name again
    replaces its spec (a reloaded module); the built-in names are taken."""
    v.require(isinstance(name, str) and name.isidentifier(), "name", f"must be an identifier, got {name!r}")
    v.require(name not in _BUILTIN, "name", f"{name!r} is a built-in domain; register yours under another name")
    v.require(isinstance(spec, DomainSpec), "spec", f"must be a domains.DomainSpec, got {type(spec).__name__}")
    _REGISTRY[name] = spec


def names() -> tuple[str, ...]:
    """Every domain name `Config.env` accepts: the built-in ones, then the registered ones."""
    return tuple(_BUILTIN) + tuple(_REGISTRY)


def get(name: str) -> DomainSpec:
    """The spec registered under `name` (a built-in one: its module's SPEC, imported on first
    use); ConfigError naming `env` for an unknown name."""
    if name in _BUILTIN:
        return importlib.import_module(_BUILTIN[name]).SPEC
    if name not in _REGISTRY:
        raise v.ConfigError(f"env: unknown domain {name!r}; expected one of {names()} "
                            "(register your own with gacl_jax.domains.register)")
    return _REGISTRY[name]


def make_env(cfg) -> Any:
    """The env of `cfg.env` built from cfg's sections."""
    return get(cfg.env).make_env(cfg)


def make_codec(cfg) -> TaskCodec:
    """The task codec of `cfg.env` built from cfg's sections."""
    return get(cfg.env).codec(cfg)


def check_reference(cfg, tasks: Any) -> Any:
    """`tasks`, a user's reference set for `cfg.env`, validated (TaskError naming the problem)."""
    return get(cfg.env).check_reference(cfg, tasks)


@dataclasses.dataclass(frozen=True)
class Domain:
    """A domain bound to a config and a reference set. env: the Env; reference: tasks [N];
    difficulty(tasks [S]) -> [S]; codec: the `TaskCodec` (None for a hand-made Domain, which
    trains with CODECLESS_METHODS only)."""

    cfg: Any
    env: Any
    reference: Any
    difficulty: Callable[[Any], jax.Array]
    codec: TaskCodec | None = None

    def difficulty_metrics(self, tasks: Any, grounded: jax.Array) -> dict:
        """Mean difficulty of the tasks that ran, overall and split into teacher and grounded; NaN
        for a split with no task this step (CLUTR grounds none, Base RL writes none), as for the
        other per-kind metrics, not a 0 that reads as the easiest tasks."""
        d = self.difficulty(tasks)
        ok = jnp.isfinite(d)
        return {"difficulty": masked_mean(d, ok), "difficulty_grounded": masked_mean(d, grounded & ok),
                "difficulty_teacher": masked_mean(d, ~grounded & ok)}

    def direct_writer(self) -> tuple[int, Callable]:
        """PAIRED's task writer: `TaskCodec.direct_writer` over this domain's reference set."""
        return self.codec.direct_writer(self.reference)


def make(cfg, reference: Any = None) -> Domain:
    """The domain of `cfg.env`, with `reference` (default: the spec's `default_reference` with
    REFERENCE_SEED and cfg.reference_size tasks; a user's set is checked by the spec's
    `check_reference`: TaskError names what is wrong)."""
    spec = get(cfg.env)
    if reference is None:
        reference = spec.default_reference(cfg, jax.random.PRNGKey(REFERENCE_SEED), cfg.reference_size)
    else:
        reference = spec.check_reference(cfg, reference)
    return Domain(cfg, spec.make_env(cfg), reference, lambda tasks: spec.difficulty(cfg, tasks), spec.codec(cfg))


def check_custom(cfg, domain: Domain, reference: Any = None) -> None:
    """ConfigError unless `domain`, a hand-made one (e.g. over `envs.wrappers.TaskAdapter`), can
    train with cfg.method."""
    v.require(isinstance(domain, Domain), "domain", f"must be a domains.Domain, got {type(domain).__name__}")
    v.require(reference is None, "reference", "give the reference tasks inside the custom domain, not beside it")
    v.require(domain.codec is not None or cfg.method in CODECLESS_METHODS, "method",
              f"must be one of {CODECLESS_METHODS} with a domain without a codec (the others decode or write "
              f"tasks through its TaskCodec; register a DomainSpec to train them), got {cfg.method!r}")
