"""`CurriculumConfig`: the `curriculum` section of a Config.

Its flat fields are the teacher's MDP, grounding and regret, shared by every teacher method
(gacl, its ablations, clutr, paired, gacl_plr's teacher); a method with settings of its own
keeps them in a dataclass beside its code, composed here as a sub-section (`curriculum.plr`:
plr.PLRSettings, for plr, accel and gacl_plr).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

from gacl_jax import validation as v
from gacl_jax.curriculum import regret as regret_lib
from gacl_jax.curriculum.plr import PLRSettings


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """The teacher's MDP, grounding and regret, and the methods' own sections.

    epsilon: probability that a slot runs a real reference task instead of the teacher's.
        0.25 by default: the middle of the {0.1, 0.25, 0.5} sweep; a quarter of every batch
        keeps the student's data anchored to the deployment distribution (the paper's
        grounding argument) while three quarters still follow the teacher, so the teacher
        keeps most of its samples and the curriculum most of its pull.
    history: k, how many past (latent, return) pairs the teacher sees.
    teacher_horizon: H_T, teacher steps per PPO update (1 = Algorithm 1 read literally). 2 by
        default, chosen against synthetic students at the paper's teacher settings
        (experiments/teacher_check.py; benchmarks/RESULTS.md): smaller H_T updates more often on
        fewer samples, larger fewer times.
    regret: the estimator's name (regret.ESTIMATORS).
    latent_bound: the teacher's latent is clipped to the box [-latent_bound, latent_bound]^L
        around the VAE prior N(0, I) (per coordinate: 3 prior standard deviations hold 99.7%
        of the prior in any dimension, which a ball of fixed radius does not). The buffer
        stores the raw sample and its log-prob; only the task sees the clipped one.
    teacher_network: "mlp" (ActorCritic over the flattened window) or "gru" (a GRU reads the
        window oldest to newest; an ActorCritic head reads its last state).
    teacher_gru_size: the GRU's state size.
    teacher_mask_grounded: drop grounded slots from the teacher's policy loss (on by default:
        their task was not the teacher's action, so their regret says nothing of the sampled
        latent stored in the buffer); the critic still learns from them, since grounding is part
        of the teacher's environment.
    adaptive_epsilon: adapt epsilon by teacher.adapt_epsilon's rule, epsilon_rate per outer
        step, within [epsilon_min, epsilon_max].
    plr: the level buffer of plr, accel and gacl_plr (plr.PLRSettings).
    """

    epsilon: float = 0.25
    history: int = 1
    teacher_horizon: int = 2
    regret: str = "flexible"
    latent_bound: float = 3.0
    teacher_network: str = "mlp"
    teacher_gru_size: int = 64
    teacher_mask_grounded: bool = True
    adaptive_epsilon: bool = False
    epsilon_min: float = 0.05
    epsilon_max: float = 0.75
    epsilon_rate: float = 0.01
    plr: PLRSettings = PLRSettings()

    # Fields that moved into a sub-section: old name -> new dotted name within this section.
    # Config.from_dict reads the old names (config.json files written before the move);
    # Config.override refuses them, naming the new one.
    MOVED: ClassVar[dict[str, str]] = {
        "plr_capacity": "plr.capacity", "plr_replay_prob": "plr.replay_prob", "plr_min_fill": "plr.min_fill",
        "plr_temperature": "plr.temperature", "plr_staleness": "plr.staleness", "plr_score": "plr.score",
        "plr_robust": "plr.robust", "plr_deduplicate": "plr.deduplicate", "plr_new_levels": "plr.new_levels",
        "accel_edit_std": "plr.edit_std"}

    def __post_init__(self):
        v.in_range("curriculum.epsilon", self.epsilon, 0.0, 1.0)
        v.positive("curriculum.history", self.history, integer=True)
        v.positive("curriculum.teacher_horizon", self.teacher_horizon, integer=True)
        v.one_of("curriculum.regret", self.regret, tuple(regret_lib.ESTIMATORS))
        v.positive("curriculum.latent_bound", self.latent_bound)
        v.one_of("curriculum.teacher_network", self.teacher_network, ("mlp", "gru"))
        v.positive("curriculum.teacher_gru_size", self.teacher_gru_size, integer=True)
        for name in ("teacher_mask_grounded", "adaptive_epsilon"):
            v.require(isinstance(getattr(self, name), bool), f"curriculum.{name}",
                      f"must be a bool, got {getattr(self, name)!r}")
        # epsilon_min > 0: the rule keeps epsilon = 0 at 0 (methods without grounding).
        v.in_range("curriculum.epsilon_min", self.epsilon_min, 0.0, 1.0)
        v.require(self.epsilon_min > 0, "curriculum.epsilon_min", f"must be > 0, got {self.epsilon_min!r}")
        v.in_range("curriculum.epsilon_max", self.epsilon_max, self.epsilon_min, 1.0)
        v.positive("curriculum.epsilon_rate", self.epsilon_rate)
        if self.adaptive_epsilon:
            v.in_range("curriculum.epsilon", self.epsilon, self.epsilon_min, self.epsilon_max)
        v.require(isinstance(self.plr, PLRSettings), "curriculum.plr",
                  f"must be a PLRSettings, got {type(self.plr).__name__}")
