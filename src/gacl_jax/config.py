"""`Config`: one frozen, validated description of a run, with presets.

Each component owns its section (a frozen dataclass beside its code, validated when built);
`Config` composes them, checks the values that span sections, and is what `make_train`,
`evaluate` and the CLI take. A wrong value raises `ConfigError` naming the field, before
anything is compiled.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any

from gacl_jax import domains
from gacl_jax import validation as v
from gacl_jax.agents.ppo import PPOConfig, check_batch
from gacl_jax.curriculum import registry
from gacl_jax.curriculum.settings import CurriculumConfig
from gacl_jax.envs.navigation import NavEnvConfig
from gacl_jax.envs.quadruped import QuadrupedEnvConfig
from gacl_jax.envs.randomisation import PhysicsRandomisation
from gacl_jax.tasks.barn import BarnConfig
from gacl_jax.tasks.terrain import TerrainConfig
from gacl_jax.tasks.vae import VAEConfig

ENVS = domains.BUILTIN  # the CLIs' choices; Config.env takes any registered domain (gacl_jax.domains)
METHODS = registry.names()  # the built-in methods; `method` may be any registered one (curriculum/registry.py)
PRESETS = ("tiny", "quick", "session", "paper")


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole run. `env`: the domain's name (`gacl_jax.domains`: nav, quadruped, or one
    registered). Sizes: `num_envs` parallel envs (one task slot each) run `rollout_steps` env
    steps per outer step; `num_outer_steps` outer steps in all ("epochs" in the paper).
    `reference_size`: how many tasks the generated default reference set holds (a user's own set
    replaces it); `manual_stages`: the manual curriculum's number of equal stages; `physics`: the
    student env's physics randomisation (off by default; envs/randomisation.py). `num_devices`:
    None runs the plain one-device program; N splits the envs over the first N of `jax.devices()`
    (train.py, "Several devices"); num_envs must be a multiple of N."""

    env: str = "nav"
    method: str = "gacl"
    num_envs: int = 128
    rollout_steps: int = 256
    num_outer_steps: int = 5000
    reference_size: int = 250
    manual_stages: int = 5
    num_devices: int | None = None
    nav: NavEnvConfig = NavEnvConfig()
    barn: BarnConfig = BarnConfig()
    quadruped: QuadrupedEnvConfig = QuadrupedEnvConfig()
    terrain: TerrainConfig = TerrainConfig()
    student: PPOConfig = PPOConfig(learning_rate=3e-4, update_epochs=5, gamma=0.99)
    # the teacher's returns are discounted sums of regrets (hundreds of reward units at gamma
    # 0.99): its critic learns them standardised (PPOConfig.normalize_returns)
    teacher: PPOConfig = PPOConfig(learning_rate=1e-4, update_epochs=10, gamma=0.99, normalize_returns=True)
    vae: VAEConfig = VAEConfig()
    curriculum: CurriculumConfig = CurriculumConfig()
    physics: PhysicsRandomisation = PhysicsRandomisation()

    def __post_init__(self):
        spec = domains.get(self.env)  # ConfigError naming env for an unregistered domain
        v.one_of("method", self.method, registry.names())
        v.positive("num_envs", self.num_envs, integer=True)
        v.positive("rollout_steps", self.rollout_steps, integer=True)
        v.positive("num_outer_steps", self.num_outer_steps, integer=True)
        v.positive("reference_size", self.reference_size, integer=True)
        v.positive("manual_stages", self.manual_stages, integer=True)
        if self.num_devices is not None:
            v.positive("num_devices", self.num_devices, integer=True)
            v.require(self.num_envs % self.num_devices == 0, "num_devices",
                      f"must divide num_envs = {self.num_envs} (each device runs num_envs / num_devices envs), "
                      f"got {self.num_devices}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            expected = _section_type(f)
            if expected is not None:
                v.require(isinstance(value, expected), f.name, f"must be a {expected.__name__}, got {type(value).__name__}")
        check_batch(self.student, self.rollout_steps, self.num_envs, "student")
        check_batch(self.teacher, self.curriculum.teacher_horizon, self.num_envs, "teacher")
        v.require(self.teacher.recurrent == "none", "teacher.recurrent",
                  f"must be 'none': the teacher reads its history window directly, got {self.teacher.recurrent!r}")
        spec.check_config(self)

    # ---- building -------------------------------------------------------------------------

    @classmethod
    def preset(cls, env: str, size: str = "quick", **overrides: Any) -> "Config":
        """The preset `size` (tiny, quick, session, paper) for `env`, then dotted `overrides`
        such as `{"student.learning_rate": 1e-3}` (or keyword arguments `num_envs=64`)."""
        domains.get(env)
        v.one_of("preset", size, PRESETS)
        base = _PRESETS[size](env)
        return base.override(overrides)

    def override(self, overrides: dict[str, Any]) -> "Config":
        """A copy with dotted fields replaced: `cfg.override({"vae.latent_dim": 16})`. Every
        change is made before the result is validated, so fields that must agree (num_envs and
        teacher.num_minibatches) can change together; errors name the field."""
        fields = self.to_dict()
        for dotted, value in overrides.items():
            _set_dotted(self, fields, dotted.split("."), value, dotted)
        try:
            return Config.from_dict(fields)
        except v.ConfigError as e:
            only = next(iter(overrides)) if len(overrides) == 1 else None
            if only is None or only in str(e):
                raise
            raise v.ConfigError(f"{only}: {e}") from e

    def replace(self, **changes: Any) -> "Config":
        """`dataclasses.replace` for the top level (validated again)."""
        return dataclasses.replace(self, **changes)

    # ---- serialisation --------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        return _from_dict(cls, d, "")


def parse_overrides(items: list[str]) -> dict[str, str]:
    """Command-line overrides ['FIELD=VALUE', ...] (dotted fields, as `--set`) -> {field: value}
    for `Config.preset` / `Config.override`, which convert the strings; ConfigError for an item
    without '='."""
    out = {}
    for item in items:
        field, sep, value = item.partition("=")
        if not sep:
            raise v.ConfigError(f"--set expects FIELD=VALUE, got {item!r}")
        out[field.strip()] = value.strip()
    return out


def _section_type(f: dataclasses.Field):
    hints = typing.get_type_hints(Config)
    t = hints.get(f.name)
    return t if dataclasses.is_dataclass(t) else None


def _set_dotted(obj, fields: dict[str, Any], parts: list[str], value: Any, dotted: str) -> None:
    """Set `dotted` (split into `parts`) in `fields`, the dict form of the config `obj`."""
    names = {f.name for f in dataclasses.fields(obj)}
    head = parts[0]
    moved = getattr(type(obj), "MOVED", {})
    if head in moved:
        new = dotted[:len(dotted) - len(".".join(parts))] + moved[head]
        raise v.ConfigError(f"{dotted}: moved to {new}")
    if head not in names:
        raise v.ConfigError(f"{dotted}: unknown field {head!r} of {type(obj).__name__}; known: {sorted(names)}")
    current = getattr(obj, head)
    if len(parts) > 1:
        if not dataclasses.is_dataclass(current):
            raise v.ConfigError(f"{dotted}: {head!r} is a value, not a section")
        return _set_dotted(current, fields[head], parts[1:], value, dotted)
    if dataclasses.is_dataclass(current):
        raise v.ConfigError(f"{dotted}: is a section; set one of its fields, e.g. {dotted}.{dataclasses.fields(current)[0].name}")
    fields[head] = _coerce(value, current, dotted)


def _named(error: v.ConfigError, section, prefix: str) -> v.ConfigError:
    """`error` naming the field in full: a section used in several places (PPOConfig serves
    `student` and `teacher`) names its fields bare, so "learning_rate: ..." raised while
    building `student` becomes "student.learning_rate: ..."."""
    message = str(error)
    if prefix and message.split(":", 1)[0] in {f.name for f in dataclasses.fields(section)}:
        return v.ConfigError(prefix + message)
    return error


def _coerce(value: Any, current: Any, dotted: str) -> Any:
    """Strings from the command line become the type of the current value."""
    if not isinstance(value, str) or isinstance(current, str):
        if isinstance(current, tuple) and isinstance(value, list):
            return tuple(value)
        if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
            return float(value)
        return value
    try:
        if isinstance(current, bool):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if isinstance(current, int):
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            return tuple(type(current[0])(x) if current else float(x) for x in value.split(",") if x)
        if current is None:
            return json.loads(value)
    except ValueError as e:
        raise v.ConfigError(f"{dotted}: cannot read {value!r} as {type(current).__name__}") from e
    return value


def upgrade_fields(cls, d: dict[str, Any]) -> dict[str, Any]:
    """`d`, a section of a config.json written by an older version, in the current layout, so
    that old runs (and the committed policies) still load: the fields the section lists as
    moved (its MOVED: old name -> new dotted name within the section) put where they are now (a
    value given under both names is an error), and the fields it lists as added (its ADDED:
    name -> the value every run ran with before the field existed) filled in where absent. A
    field in neither stays missing, and loading a run names it."""
    moved, added = getattr(cls, "MOVED", {}), getattr(cls, "ADDED", {})
    if not any(name in d for name in moved) and all(name in d for name in added):
        return d
    d = {k: (dict(x) if isinstance(x, dict) else x) for k, x in d.items()}
    for old, new in moved.items():
        if old not in d:
            continue
        *sections, field = new.split(".")
        target = d
        for section in sections:
            target = target.setdefault(section, {})
        v.require(field not in target, old, f"is given twice: under its old name and as {new}")
        target[field] = d.pop(old)
    for name, value in added.items():
        d.setdefault(name, value)
    return d


def _from_dict(cls, d: dict[str, Any], prefix: str):
    d = upgrade_fields(cls, d)
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise v.ConfigError(f"{prefix.rstrip('.') or 'config'}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for name, value in d.items():
        t = hints[name]
        if dataclasses.is_dataclass(t):
            v.require(isinstance(value, dict), f"{prefix}{name}", f"must be a dict of fields, got {type(value).__name__}")
            kwargs[name] = _from_dict(t, value, f"{prefix}{name}.")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except v.ConfigError as e:
        raise _named(e, cls, prefix) from e
    except (TypeError, ValueError) as e:  # e.g. a comparison with None in a section's checks
        raise v.ConfigError(f"{prefix.rstrip('.') or 'config'}: {e}") from e


# ---- presets --------------------------------------------------------------------------------
# tiny: seconds, for tests. quick: minutes on a laptop CPU. session: one GPU session (timings: README).
# paper: the paper's budget (128 envs, 5000 outer steps).


def _tiny(env: str) -> Config:
    return Config(env=env, num_envs=4, rollout_steps=16, num_outer_steps=2,
                  vae=VAEConfig(steps=20, batch_size=8, widths=(8, 16), hidden=32, kl_warmup_steps=5, log_every=10,
                                extra_tasks=64),
                  student=PPOConfig(learning_rate=3e-4, update_epochs=2, hidden_sizes=(32, 32)),
                  teacher=PPOConfig(learning_rate=1e-4, update_epochs=2, hidden_sizes=(32, 32), normalize_returns=True))


def _quick(env: str) -> Config:
    # nav: 200 outer steps (100 k student env steps), sized to run in minutes on a laptop CPU (what
    # it reaches: README); a quadruped outer step costs an order of magnitude more, so it keeps 40
    return Config(env=env, num_envs=16, rollout_steps=32, num_outer_steps=200 if env == "nav" else 40,
                  vae=VAEConfig(steps=1500, widths=(16, 32, 64), hidden=256, kl_warmup_steps=300, log_every=500,
                                extra_tasks=5000),
                  student=PPOConfig(learning_rate=3e-4, update_epochs=5, hidden_sizes=(128, 128)))


def _session(env: str) -> Config:
    return Config(env=env, num_envs=2048, rollout_steps=256, num_outer_steps=300)


def _paper(env: str) -> Config:
    return Config(env=env, num_envs=128, rollout_steps=256, num_outer_steps=5000)


_PRESETS = {"tiny": _tiny, "quick": _quick, "session": _session, "paper": _paper}
