"""Our PPO beside brax's `brax.training.agents.ppo.train`, in one process on one card: the same
env and reference tasks, batch, networks and PPO settings; env steps per second and wall time to
the same evaluation return.

    python benchmarks/ppo_vs_brax.py --env nav --preset paper --outer-steps 200 --evals 9 \\
        --json out.json

Ours: Base RL (`gj.make_train`, method "base": each outer step draws the envs' tasks from the
reference set, runs `rollout_steps` steps per env and one PPO update), in `--evals - 1` chunks.
Brax: `ppo.train` on `envs.wrappers.BraxTaskEnv` over the same env and reference tasks (a task
drawn per reset), through `wrappers.brax_trainer_compat` (the `jax.device_put_replicated` shim
that brax needs on jax >= 0.8), with the batch mapped one to one: `num_envs` = ours,
`unroll_length` = rollout_steps, `num_minibatches` = ours, `batch_size` = num_envs /
num_minibatches (so each update sees num_envs x rollout_steps transitions, as ours does),
`num_updates_per_batch` = update_epochs, the same learning rate, discount, GAE lambda, clip,
entropy and value coefficients, gradient clip, observation normalisation, and policy and value
MLPs of the same hidden sizes and activation. What differs is each library's own: brax's
tanh-squashed Gaussian against our clipped Gaussian with a learnt state-independent std; at the
time limit brax masks the truncated step out of its GAE (its EpisodeWrapper's 'truncation';
its `bootstrap_on_timeout` needs an env-specific info['time_out']) where ours bootstraps from
the final observation's value; and brax carries env states across updates where every outer
step of ours starts fresh episodes.

Both sides are evaluated at the same env-step counts on the same `--eval-tasks` held-out tasks
(the deployment generator under the library's reserved seed, as `gj.evaluate` draws them; one
episode each, deterministic actions, `evaluation.run_episodes`);
evaluation time is excluded from the wall times. The first chunk of each side holds its compile
(reported apart); SPS is the student's env steps over the remaining chunks' training time.
"Time to return R" is when each side's evaluation first reaches R = the lower of the two best
returns (so both reach it).
"""
from __future__ import annotations

import argparse
import functools
import json
import time

import jax
import jax.numpy as jnp

from gacl_jax import cli


def evaluate_policy(env, tasks, act, key) -> dict:
    """Mean episode metrics of `act(obs [n, O], key) -> actions [n, A]` on `tasks`."""
    from gacl_jax.evaluation import run_episodes

    out = run_episodes(env, lambda states, k: act(states.obs, k), tasks, key, env.config.episode_length)
    return {name: float(jnp.mean(value)) for name, value in out.items()}


def time_to(curve: list[dict], target: float):
    """Training seconds at the first evaluation whose return reaches `target` (None if never)."""
    return next((point["train_s"] for point in curve if point["return"] >= target), None)


def run_ours(cfg, train, eval_tasks, chunks: int, steps_per_chunk: int, key) -> dict:
    from gacl_jax.agents import ppo

    state = jax.jit(train.init)(key)
    run = jax.jit(lambda s: train.run(s, steps_per_chunk), donate_argnums=0)
    act = jax.jit(lambda agent, obs, k: ppo.act(cfg.student, train.network, agent, obs, k, deterministic=True)[0])
    per_chunk = cfg.num_envs * cfg.rollout_steps * steps_per_chunk
    curve, train_s, chunk_s = [], 0.0, []
    for i in range(chunks + 1):
        if i > 0:
            t0 = time.perf_counter()
            state, _ = run(state)
            jax.block_until_ready(state)
            chunk_s.append(time.perf_counter() - t0)
            train_s += chunk_s[-1]
        metrics = evaluate_policy(train.env, eval_tasks, functools.partial(act, state.student), jax.random.key(1))
        curve.append({"env_steps": i * per_chunk, "train_s": train_s, **metrics})
        print(f"ours   {i * per_chunk:>11,} steps {train_s:8.1f} s  return {metrics['return']:8.3f}", flush=True)
    return {"curve": curve, "first_chunk_s": chunk_s[0], "sps": per_chunk * (chunks - 1) / sum(chunk_s[1:])
            if chunks > 1 else per_chunk / chunk_s[0]}


def run_brax(cfg, train, eval_tasks, chunks: int, steps_per_chunk: int, seed: int) -> dict:
    from brax.training.agents.ppo import networks as brax_networks
    from brax.training.agents.ppo import train as brax_ppo

    from gacl_jax.envs import wrappers

    s, env = cfg.student, train.env
    benv = wrappers.BraxTaskEnv(env, train.reference)
    network_factory = functools.partial(
        brax_networks.make_ppo_networks, policy_hidden_layer_sizes=tuple(s.hidden_sizes),
        value_hidden_layer_sizes=tuple(s.hidden_sizes), activation=getattr(jax.nn, s.activation))
    per_chunk = cfg.num_envs * cfg.rollout_steps * steps_per_chunk
    curve, marks = [], {"train_s": 0.0, "last": None, "eval_s": 0.0}

    def on_params(step, make_policy, params):
        now = time.perf_counter()
        if marks["last"] is not None:
            marks.setdefault("chunk_s", []).append(now - marks["last"])
            marks["train_s"] += now - marks["last"]
        policy = jax.jit(make_policy(params, deterministic=True))
        metrics = evaluate_policy(env, eval_tasks, lambda obs, k: policy(obs, k)[0], jax.random.key(1))
        curve.append({"env_steps": int(step), "train_s": marks["train_s"], **metrics})
        print(f"brax   {int(step):>11,} steps {marks['train_s']:8.1f} s  return {metrics['return']:8.3f}", flush=True)
        marks["last"] = time.perf_counter()

    with wrappers.brax_trainer_compat():
        brax_ppo.train(
            benv, num_timesteps=per_chunk * chunks, num_envs=cfg.num_envs, episode_length=env.config.episode_length,
            unroll_length=cfg.rollout_steps, num_minibatches=s.num_minibatches,
            batch_size=cfg.num_envs // s.num_minibatches, num_updates_per_batch=s.update_epochs,
            learning_rate=s.learning_rate, discounting=s.gamma, gae_lambda=s.gae_lambda, clipping_epsilon=s.clip_eps,
            entropy_cost=s.ent_coef, vf_loss_coefficient=s.vf_coef, max_grad_norm=s.max_grad_norm,
            normalize_observations=s.normalize_obs, normalize_advantage=s.normalize_advantages,
            network_factory=network_factory, seed=seed, num_evals=chunks + 1,
            run_evals=False, policy_params_fn=on_params)
    chunk_s = marks["chunk_s"]
    steady = chunk_s[1:] or chunk_s
    return {"curve": curve, "first_chunk_s": chunk_s[0], "sps": per_chunk * len(steady) / sum(steady)}


@cli.entry_point
def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", choices=("nav", "quadruped"), default="nav")
    p.add_argument("--preset", default="paper", help="sizes (num_envs, rollout_steps, networks)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="config override")
    p.add_argument("--outer-steps", type=cli.positive_int, default=200, help="training length, in our outer steps")
    p.add_argument("--evals", type=cli.positive_int, default=9, help="evaluation points, the untrained policy included")
    p.add_argument("--eval-tasks", type=cli.positive_int, default=128)
    p.add_argument("--seed", type=int, default=0, help="of both trainers")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.evals < 2 or args.outer_steps % (args.evals - 1):
        p.error("--evals must be >= 2 and --outer-steps a multiple of --evals - 1")

    import gacl_jax as gj
    from gacl_jax.config import parse_overrides
    from gacl_jax.evaluation import held_out_tasks

    try:
        overrides = parse_overrides(args.set)
    except gj.ConfigError as e:
        p.error(str(e))
    cfg = gj.Config.preset(args.env, args.preset, method="base", num_outer_steps=args.outer_steps, **overrides)
    chunks, per = args.evals - 1, args.outer_steps // (args.evals - 1)
    train = gj.make_train(cfg)
    eval_tasks = held_out_tasks(cfg, args.eval_tasks, reference=train.reference)
    ours = run_ours(cfg, train, eval_tasks, chunks, per, jax.random.key(args.seed))
    theirs = run_brax(cfg, train, eval_tasks, chunks, per, args.seed)
    target = min(max(pt["return"] for pt in side["curve"]) for side in (ours, theirs))
    result = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "env": args.env,
              "preset": args.preset, "num_envs": cfg.num_envs, "rollout_steps": cfg.rollout_steps,
              "outer_steps": args.outer_steps, "target_return": target}
    for name, side in (("ours", ours), ("brax", theirs)):
        side["time_to_target_s"] = time_to(side["curve"], target)
        result[name] = side
    print(f"# {result['device']}, jax {result['jax']}, {args.env}, {cfg.num_envs} envs x {cfg.rollout_steps} steps")
    print(f"{'':6} {'SPS':>10} {'first chunk s':>14} {'final return':>13} {f'time to {target:.3f} s':>18}")
    for name in ("ours", "brax"):
        side = result[name]
        reach = side["time_to_target_s"]
        print(f"{name:6} {side['sps']:>10,.0f} {side['first_chunk_s']:>14.1f} {side['curve'][-1]['return']:>13.3f} "
              f"{'-' if reach is None else f'{reach:.1f}':>18}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    cli.set_xla_defaults()
    main()
