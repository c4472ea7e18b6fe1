"""Agents: actor-critic networks and PPO."""
from gacl_jax.agents.networks import ActorCritic, make_network
from gacl_jax.agents.ppo import (AgentState, Coefficients, LossBatch, PPOConfig, RolloutState, RunningStats, Transition, act, check_batch, gae,
                                 init_agent, init_stats, make_optimizer, normalize, ppo_loss, rollout, update,
                                 update_stats, value)

__all__ = ["ActorCritic", "make_network", "AgentState", "Coefficients", "LossBatch", "PPOConfig", "RolloutState", "RunningStats", "Transition", "act",
           "check_batch", "gae", "init_agent", "init_stats", "make_optimizer", "normalize", "ppo_loss", "rollout",
           "update", "update_stats", "value"]
