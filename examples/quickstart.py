# %% [markdown]
# # gacl-jax quickstart
#
# Build a config, train GACL for two seeds at once, plot the curves, evaluate on held-out
# maps. Runs as a script (`python examples/quickstart.py`) or cell by cell in Jupyter / VS Code
# (`# %%` cells). `GACL_QUICKSTART_PRESET=quick` trains long enough to see learning on a
# laptop CPU (minutes); the default `tiny` only shows the pipeline (CI runs it).

# %%
import os

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import gacl_jax as gj  # noqa: E402

PRESET = os.environ.get("GACL_QUICKSTART_PRESET", "tiny")
OUT = os.environ.get("GACL_QUICKSTART_OUT", ".")

# %% A config: a preset plus any dotted overrides; a bad value names its field.
cfg = gj.Config.preset("nav", PRESET, method="gacl", **{"curriculum.epsilon": 0.25})
print(cfg.method, cfg.num_envs, "envs x", cfg.rollout_steps, "steps x", cfg.num_outer_steps, "outer steps")

# %% make_train returns a pure train(key); vmap over keys trains seeds together.
train = gj.make_train(cfg)
seeds = 2
out = jax.jit(jax.vmap(train))(jax.random.split(jax.random.key(0), seeds))
print({k: v.shape for k, v in list(out.metrics.items())[:3]})

# %% Learning curves (metrics are per outer step, with a leading seed axis).
fig, axes = plt.subplots(1, 3, figsize=(12, 3))
for ax, name in zip(axes, ("student/return", "regret", "difficulty")):
    for s in range(seeds):
        ax.plot(np.asarray(out.metrics["env_steps_student"][s]), np.asarray(out.metrics[name][s]), label=f"seed {s}")
    ax.set_title(name)
    ax.set_xlabel("student env steps")
axes[0].legend()
fig.tight_layout()
curves_path = os.path.join(OUT, "quickstart_curves.png")
fig.savefig(curves_path)
print("curves in", curves_path)

# %% Evaluate both seeds on held-out generated maps (mean action, full time limit).
report = gj.evaluate(cfg, out.state, jax.random.key(1), num_tasks=16 if PRESET == "tiny" else 200)
for name in ("success", "progress", "return"):
    print(f"{name}: per seed {np.round(report['per_seed'][name], 3)}, mean {report['mean'][name]:.3f}")
