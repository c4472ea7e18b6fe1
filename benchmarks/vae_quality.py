"""Task-VAE quality on the real BARN maps: held-out reconstruction, prior decodes, difficulty.

    python benchmarks/vae_quality.py --set steps=20000 --sweep beta=0.1,0.01,0.001 [--json out.json]

Trains one nav VAE per setting (the product of the --sweep lists, each on top of the --set
overrides and `VAEConfig`'s defaults) on the real maps of shared/data/barn/barn_train.npz minus
`--held-out` maps (the split of tests/test_vae.py: permutation of numpy's default_rng(0)), with
what the config's `data` adds to them (`--set data=reference+generator extra_tasks=20000` for
generated maps, `data=random` for CLUTR's random levels), and prints one line per setting:

    iou@t / iou_best@t*: obstacle IoU of the reconstructions (posterior mean, p > t) of the
        held-out maps, interior rows 1-28, pooled over the maps; t = vae.threshold, t* the best
        threshold of a 0.05 grid (chosen on the held-out maps: an upper bound); iou_train: the
        same at t on as many training maps (the gap to iou@t is what memorisation adds);
    kl, recon: nats per map over the last tenth of the steps (kl before beta);
    solvable: share of `--prior` decodes of z ~ N(0, I) solvable before repair; replaced:
        share still unsolvable after repair (replaced by reference maps); density: obstacle
        density of the decodes after repair (interior rows) against the real maps';
    D_nav mean +- std of the decodes after repair against the real training maps', and the
        two-sample Kolmogorov-Smirnov distance between the two D_nav distributions.

Values parse by the field's type: `widths=16/32/64,32/64/128` sweeps two tuples. On the CPU the
steps run one by one (see `vae._train_chunk`), so keep --set steps small there.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import gacl_jax as gj
from gacl_jax import cli, domains
from gacl_jax.tasks import barn, vae

REPO = pathlib.Path(__file__).resolve().parents[1]
DATA_CANDIDATES = [REPO.parent / "shared" / "data" / "barn" / "barn_train.npz",
                   REPO / "shared" / "data" / "barn" / "barn_train.npz"]
THRESHOLDS = np.round(np.arange(0.05, 0.951, 0.05), 2)


def parse_value(field: str, text: str):
    """One value of VAEConfig field `field` from text, by the type of its default."""
    fields = {f.name: f for f in dataclasses.fields(vae.VAEConfig)}
    if field not in fields:
        raise SystemExit(f"unknown VAEConfig field {field!r}; fields: {', '.join(fields)}")
    default = getattr(vae.VAEConfig(), field)
    if isinstance(default, bool):
        return text.lower() in ("1", "true", "yes")
    if isinstance(default, tuple):
        return tuple(int(x) for x in text.split("/"))
    return type(default)(text)


def parse_assignments(items: list[str], many: bool) -> dict:
    """['beta=0.1,0.01'] -> {'vae.beta': [0.1, 0.01]} (many) or ['beta=0.1'] -> {'vae.beta': 0.1}."""
    out = {}
    for item in items:
        field, _, text = item.partition("=")
        field = field.removeprefix("vae.")
        values = [parse_value(field, t) for t in text.split(",")] if many else parse_value(field, text)
        out[f"vae.{field}"] = values
    return out


def load_split(path, held_out: int):
    """(training grids, held-out grids) of the real maps at `path`: the split of tests/test_vae.py."""
    with np.load(path) as f:
        grids = f["grids"]
    if not 0 < held_out < len(grids):
        raise SystemExit(f"--held-out must be in [1, {len(grids) - 1}], got {held_out}")
    perm = np.random.default_rng(0).permutation(len(grids))
    return grids[perm[held_out:]], grids[perm[:held_out]]


def iou(prob, truth, threshold):
    """Obstacle IoU of prob > threshold against truth [n, 30, 30], interior rows, pooled."""
    p, t = prob[:, 1:-1] > threshold, truth[:, 1:-1] == 1
    return float((p & t).sum() / max((p | t).sum(), 1))


def ks_distance(a, b):
    """Two-sample Kolmogorov-Smirnov statistic: the largest gap between the empirical CDFs."""
    grid = np.sort(np.concatenate([a, b]))
    cdf = lambda x: np.searchsorted(np.sort(x), grid, side="right") / len(x)  # noqa: E731
    return float(np.max(np.abs(cdf(a) - cdf(b))))


def evaluate(cfg, params, train, held, reference, ref_d_nav, prior: int, key) -> dict:
    """The quality numbers of one trained VAE (see the module doc)."""
    space = (vae.training_config(cfg), domains.make_codec(cfg))
    recon = np.asarray(vae.reconstruct(*space, params, barn.make_tasks(jnp.asarray(held))))
    recon_train = np.asarray(vae.reconstruct(*space, params, barn.make_tasks(jnp.asarray(train[:len(held)]))))
    by_threshold = [iou(recon, held, t) for t in THRESHOLDS]
    best = int(np.argmax(by_threshold))
    z_key, draw_key = jax.random.split(key)
    z = jax.random.normal(z_key, (prior, cfg.vae.latent_dim))
    tasks, stats = vae.decode(*space, params, z, reference=reference, key=draw_key)
    grids = np.asarray(tasks.grid)
    d_nav = np.asarray(jax.vmap(barn.difficulty)(tasks.grid)["D_nav"])
    return {
        "iou": iou(recon, held, cfg.vae.threshold), "iou_best": by_threshold[best],
        "best_threshold": float(THRESHOLDS[best]), "iou_train": iou(recon_train, train[:len(held)], cfg.vae.threshold),
        "prior_solvable": float(np.mean(~np.asarray(stats["repaired"]))),
        "prior_replaced": float(np.mean(np.asarray(stats["replaced"]))),
        "prior_density": float(grids[:, 1:-1].mean()), "real_density": float(train[:, 1:-1].mean()),
        "d_nav_mean": float(np.nanmean(d_nav)), "d_nav_std": float(np.nanstd(d_nav)),
        "ref_d_nav_mean": float(np.mean(ref_d_nav)), "ref_d_nav_std": float(np.std(ref_d_nav)),
        "d_nav_ks": ks_distance(d_nav[np.isfinite(d_nav)], ref_d_nav),
    }


def run_setting(base: gj.Config, overrides: dict, train, held, reference, ref_d_nav, args) -> dict:
    cfg = base.override(overrides)
    t0 = time.perf_counter()
    vc, codec = vae.training_config(cfg), domains.make_codec(cfg)
    params, curve = vae.train_vae(vc, codec, reference, jax.random.key(args.seed), return_curve=True)
    jax.block_until_ready(params)
    seconds = time.perf_counter() - t0
    tail = max(1, cfg.vae.steps // 10)
    out = {"setting": {k.removeprefix("vae."): list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
           "vae": dataclasses.asdict(cfg.vae), "train_s": seconds,
           "kl": float(curve["kl"][-tail:].mean()), "recon": float(curve["recon"][-tail:].mean())}
    out.update(evaluate(cfg, params, train, held, reference, ref_d_nav, args.prior, jax.random.key(args.seed + 1)))
    return out


def format_line(r: dict) -> str:
    setting = " ".join(f"{k}={v}" for k, v in r["setting"].items()) or "defaults"
    return (f"{setting}: iou@{r['vae']['threshold']:g} {r['iou']:.3f} iou_best@{r['best_threshold']:g} "
            f"{r['iou_best']:.3f} iou_train {r['iou_train']:.3f} | kl {r['kl']:.1f} recon {r['recon']:.1f} | "
            f"prior solvable {r['prior_solvable']:.2f} replaced {r['prior_replaced']:.2f} density "
            f"{r['prior_density']:.3f} (real {r['real_density']:.3f}) | D_nav {r['d_nav_mean']:.2f} +- "
            f"{r['d_nav_std']:.2f} (real {r['ref_d_nav_mean']:.2f} +- {r['ref_d_nav_std']:.2f}) ks "
            f"{r['d_nav_ks']:.2f} | {r['train_s']:.0f} s")


@cli.entry_point
def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="VAEConfig overrides for every setting, e.g. steps=4000 data=reference")
    p.add_argument("--sweep", action="append", default=[], metavar="FIELD=V1,V2",
                   help="a VAEConfig field and its values; several --sweep run their product")
    p.add_argument("--held-out", type=cli.positive_int, default=50, help="real maps held out of training")
    p.add_argument("--prior", type=cli.positive_int, default=256, help="decodes of z ~ N(0, I) to score")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", type=pathlib.Path, default=None, help="barn_train.npz (default: shared/data/barn)")
    p.add_argument("--json", type=pathlib.Path, default=None, help="write all results here")
    args = p.parse_args(argv)

    data = args.data or next((c for c in DATA_CANDIDATES if c.exists()), None)
    if data is None or not data.exists():
        raise SystemExit(f"no BARN maps at {args.data or DATA_CANDIDATES}")
    train, held = load_split(data, args.held_out)
    reference = barn.make_tasks(jnp.asarray(train))
    ref_d_nav = np.asarray(jax.vmap(barn.difficulty)(reference.grid)["D_nav"])
    base = gj.Config().override(parse_assignments(args.set, many=False))
    sweep = parse_assignments(args.sweep, many=True)
    print(f"{len(train)} training maps, {len(held)} held out; backend {jax.default_backend()}", flush=True)
    results = []
    for values in itertools.product(*sweep.values()):
        results.append(run_setting(base, dict(zip(sweep, values)), train, held, reference, ref_d_nav, args))
        print(format_line(results[-1]), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"argv": sys.argv[1:] if argv is None else list(argv),
                                         "backend": jax.default_backend(), "results": results}, indent=2))
    return results


if __name__ == "__main__":
    cli.set_xla_defaults()
    main()
