"""Does the teacher learn? Its PPO against synthetic students, at the paper's teacher settings.

    python experiments/teacher_check.py --horizons 1 2 4 8 16 --steps 5000 --out results/teacher_check
    python experiments/teacher_check.py --legacy     # adds the old defaults (no return normalisation,
                                                     # grounded slots in the policy loss, H_T = 16)
    python experiments/teacher_check.py --students shared --regret-noise 1.0   # the real env's case
    python experiments/teacher_check.py --slots 512 --steps 384 --set teacher.num_minibatches=64
                                                     # a run's budget, a teacher setting changed

A stand-in for the student and antagonist rollouts that costs nothing, so the teacher's own
learning can be measured over the paper's 5000 outer steps on a CPU. Each of the S task slots
has its own synthetic student of hidden competence c_s ~ U(0.1, 0.6) (S students at once, so the
best task differs from slot to slot and only a teacher that reads its history can find it):

    difficulty     d(z) = Phi(z_0)                (the first latent coordinate; the prior gives U(0, 1))
    student        R_S = sigmoid((c - d) / 0.1)   (its normalised return, what the history records)
    antagonist     R_A = sigmoid((c + 0.3 - d) / 0.1)
    regret         (2 + 8 d) (R_A - R_S)          (harder tasks are worth more return)

so the regret of slot s peaks at a difficulty just above c_s (its "zone"), and the best
achievable regret grows with c_s: the value of a teacher state depends on the student behind
it, which the state reveals through (latent, return). With probability epsilon a slot runs a
reference task instead (a fixed set of N(0, I) latents), as GACL grounds.

`--students shared` gives every slot the same competence (0.35): the best task is then the same
everywhere and a state's value no longer depends on the slot, which is the real env's case (the
slots train one student); the critic can then explain little of the returns' spread however
well the policy learns. `--regret-noise` adds N(0, sigma^2) to the regret the teacher sees (the
real env's regret is an estimate from one rollout per agent); the metrics use the noiseless one.

Measured per outer step: the teacher slots' regret as a share of each slot's best achievable
regret (`efficiency`), the share of teacher tasks within 0.1 of the best difficulty (`in_zone`),
and the teacher's PPO metrics at its updates (explained variance, entropy, value loss). Prints
one row per setting (means over the last tenth of the run and the first tenth) and writes
`teacher_check.json` and `teacher_check.png` (the curves) into --out.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import cli

TAU, GAP = 0.1, 0.3  # students' softness, antagonist's lead in competence
ZONE = 0.1  # half-width of the "high-regret zone" in difficulty
NUM_REFERENCE = 250
DIFFICULTY_GRID = jnp.linspace(0.0, 1.0, 501)


def difficulty(z: jax.Array) -> jax.Array:
    """[..., L] latents -> [...] difficulty Phi(z_0) in (0, 1)."""
    return jax.scipy.stats.norm.cdf(z[..., 0])


def outcomes(d: jax.Array, competence: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(regret, student's normalised return) of tasks of difficulty d for students of competence c."""
    student = jax.nn.sigmoid((competence - d) / TAU)
    antagonist = jax.nn.sigmoid((competence + GAP - d) / TAU)
    return (2.0 + 8.0 * d) * (antagonist - student), student


def best_difficulty(competence: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(best difficulty, best regret) per student, by a grid over [0, 1]."""
    regret, _ = outcomes(DIFFICULTY_GRID[None, :], competence[:, None])
    return DIFFICULTY_GRID[jnp.argmax(regret, 1)], jnp.max(regret, 1)


def teacher_config(horizon: int, legacy: bool = False, num_slots: int = 128, epsilon: float = 0.25,
                   overrides: dict | None = None):
    """The paper's teacher (lr 1e-4, 10 epochs, gamma 0.99, the library's network) over
    `num_slots` slots with H_T = horizon, then `overrides` (dotted config fields, `--set`); legacy:
    the defaults before return normalisation and grounded-slot masking."""
    import gacl_jax as gj

    cfg = gj.Config(method="gacl", num_envs=num_slots)
    teacher = dataclasses.replace(cfg.teacher, normalize_returns=not legacy)
    curriculum = dataclasses.replace(cfg.curriculum, teacher_horizon=horizon, epsilon=epsilon,
                                     teacher_mask_grounded=not legacy)
    cfg = cfg.replace(teacher=teacher, curriculum=curriculum)
    return cfg.override(overrides) if overrides else cfg


SHARED_COMPETENCE = 0.35  # --students shared: the middle of the varied students' range


def make_run(cfg, num_steps: int, students: str = "varied", regret_noise: float = 0.0):
    """A jittable key -> per-step metrics of `num_steps` teacher steps against synthetic students
    ("varied": c_s ~ U(0.1, 0.6) per slot; "shared": every slot c = SHARED_COMPETENCE); the
    teacher sees the regret plus N(0, regret_noise^2)."""
    from gacl_jax.curriculum import teacher as T

    if students not in ("varied", "shared"):
        raise ValueError(f"students must be 'varied' or 'shared', got {students!r}")
    if not regret_noise >= 0:
        raise ValueError(f"regret_noise must be >= 0, got {regret_noise!r}")
    num_slots, latent = cfg.num_envs, cfg.vae.latent_dim

    def run(key):
        k_init, k_comp, k_ref, k_loop = jax.random.split(key, 4)
        competence = jax.random.uniform(k_comp, (num_slots,), minval=0.1, maxval=0.6)
        if students == "shared":
            competence = jnp.full((num_slots,), SHARED_COMPETENCE)
        best_d, best_regret = best_difficulty(competence)
        reference = jax.random.normal(k_ref, (NUM_REFERENCE, latent))
        ts = T.init_teacher(cfg.teacher, cfg.curriculum, k_init, num_slots, latent, cfg.method)

        def step(ts, key):
            k_prop, k_ground, k_ref_index, k_obs, k_upd, k_noise = jax.random.split(key, 6)
            proposal = T.propose(cfg.teacher, cfg.curriculum, ts, k_prop)
            grounded = T.ground(k_ground, ts.epsilon, num_slots)
            ref = reference[T.reference_indices(k_ref_index, num_slots, NUM_REFERENCE)]
            z = T.where_grounded(grounded, ref, proposal.z)
            d = difficulty(z)
            regret, student = outcomes(d, competence)
            seen = regret + regret_noise * jax.random.normal(k_noise, regret.shape)
            ts = T.observe(ts, proposal, seen, z, student, grounded, k_obs)
            ts, m = T.maybe_update(cfg.teacher, cfg.curriculum, ts, k_upd)
            own = (~grounded).astype(jnp.float32)
            share = jnp.maximum(own.sum(), 1.0)
            metrics = {"efficiency": jnp.sum(own * regret / best_regret) / share,
                       "in_zone": jnp.sum(own * (jnp.abs(d - best_d) < ZONE)) / share,
                       "regret": jnp.sum(own * regret) / share,
                       "mean_difficulty": jnp.sum(own * d) / share,
                       "updated": m["updated"], "explained_variance": m["explained_variance"],
                       "entropy": m["entropy"], "value_loss": m["value_loss"], "approx_kl": m["approx_kl"]}
            return ts, metrics

        return jax.lax.scan(step, ts, jax.random.split(k_loop, num_steps))[1]

    return run


def summarise(metrics: dict, fraction: float = 0.1) -> dict:
    """Means over the first and last `fraction` of the run (update metrics over the updates there)."""
    m = {k: np.asarray(v) for k, v in metrics.items()}
    n = len(m["efficiency"])
    span = max(1, int(n * fraction))
    updated = m["updated"] > 0
    out = {}
    for part, rows in (("first", slice(0, span)), ("last", slice(n - span, n))):
        for k in ("efficiency", "in_zone", "regret", "mean_difficulty"):
            out[f"{k}_{part}"] = float(m[k][rows].mean())
        u = updated[rows]
        for k in ("explained_variance", "entropy", "value_loss", "approx_kl"):
            out[f"{k}_{part}"] = float(m[k][rows][u].mean()) if u.any() else float("nan")
    out["updates"] = int(updated.sum())
    return out


def plot(path: pathlib.Path, curves: dict) -> None:
    from gacl_jax import viz

    fig, axes = viz.plt.subplots(1, 4, figsize=(18, 3.8))
    for name, m in curves.items():
        steps = np.arange(1, len(m["efficiency"]) + 1)
        axes[0].plot(steps, viz.smooth(m["efficiency"], max(1, len(steps) // 100)), label=name)
        updated = np.asarray(m["updated"]) > 0
        for ax, key in zip(axes[1:], ("explained_variance", "entropy", "value_loss")):
            ax.plot(steps[updated], np.asarray(m[key])[updated], label=name)
    for ax, title in zip(axes, ("regret / best regret (teacher slots)", "critic explained variance",
                                "policy entropy (nats)", "value loss (critic's units)")):
        ax.set_title(title)
        ax.set_xlabel("outer step")
    axes[3].set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    viz.save_figure(fig, path, dpi=110)


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--horizons", type=cli.positive_int, nargs="+", default=[1, 2, 4, 8, 16], help="H_T values")
    p.add_argument("--steps", type=cli.positive_int, default=5000, help="outer steps (the paper's 5000)")
    p.add_argument("--slots", type=cli.positive_int, default=128, help="task slots (the paper's 128 envs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--legacy", action="store_true", help="also run the old defaults at H_T = 16")
    p.add_argument("--students", choices=("varied", "shared"), default="varied",
                   help="a competence per slot (varied) or one for all (shared: the real env's case)")
    p.add_argument("--regret-noise", type=cli.non_negative_float, default=0.0,
                   help="std of the Gaussian noise on the regret the teacher sees")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field of every setting, dotted (repeatable): --set teacher.num_minibatches=64")
    p.add_argument("--out", default=None, help="folder for teacher_check.json and teacher_check.png")
    args = p.parse_args(argv)
    from gacl_jax.config import parse_overrides

    overrides = parse_overrides(args.set)
    settings = [(f"H_T={h}", teacher_config(h, num_slots=args.slots, overrides=overrides)) for h in args.horizons]
    if args.legacy:
        settings.append(("legacy H_T=16", teacher_config(16, legacy=True, num_slots=args.slots)))
    rows, curves = {}, {}
    print(f"{'setting':>14} {'updates':>7} {'efficiency':>17} {'in zone':>13} {'expl. var.':>13} "
          f"{'entropy':>15}   (first tenth -> last tenth)")
    for name, cfg in settings:
        metrics = jax.device_get(jax.jit(make_run(cfg, args.steps, args.students, args.regret_noise))(jax.random.key(args.seed)))
        s = rows[name] = summarise(metrics)
        curves[name] = metrics
        print(f"{name:>14} {s['updates']:7d} {s['efficiency_first']:8.3f}->{s['efficiency_last']:.3f} "
              f"{s['in_zone_first']:6.3f}->{s['in_zone_last']:.3f} {s['explained_variance_first']:6.2f}->"
              f"{s['explained_variance_last']:.2f} {s['entropy_first']:7.2f}->{s['entropy_last']:.2f}", flush=True)
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "teacher_check.json").write_text(json.dumps({"args": vars(args), "results": rows}, indent=2))
        plot(out / "teacher_check.png", curves)
        print(f"wrote {out / 'teacher_check.json'} and {out / 'teacher_check.png'}")
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
