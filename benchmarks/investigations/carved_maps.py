"""Are maps that the decoder's repair had to carve harder for a trained robot than their
difficulty says? (ACCEL's buffer, session 22: its fresh decodes were carved twice as often as
PLR's, and its student stalled on its own levels.)

    python benchmarks/investigations/carved_maps.py --n 300 --out DIR
    python experiments/evaluate.py benchmarks/data/policies/nav-barn250-student-base --maps DIR/carved.npz
    python experiments/evaluate.py benchmarks/data/policies/nav-barn250-student-base --maps DIR/natural.npz

Draws BARN candidates as `barn.generate` does (fill probability, smoothing passes, the published
form) but without its rejection of unsolvable ones, under a seed of its own (not the held-out
maps' reserved seed). The candidates a robot of the default radius cannot cross go through the
decoder's repair (`domains.nav.repair_grids`: a corridor one robot wide carved along the
cheapest path): the carved set. The natural set is `barn.generate`'s maps (what the held-out
maps are), matched to the carved ones by D_nav (`barn.difficulty`): each carved map gets the
natural map nearest in D_nav, without replacement, and a pair further apart than `--tolerance`
is dropped. So the two sets have the same difficulty, and a gap in success between them is what
carving does beyond what D_nav measures. Carved maps are denser at the same D_nav; with
`--density-tolerance` the pairs match in obstacle share (the rows between the walls) too, which
leaves the carved corridor itself. Writes both as BARN-format .npz files (`grids`) and
prints their D_nav and obstacle share.
"""
from __future__ import annotations

import argparse
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import cli
from gacl_jax.domains import nav
from gacl_jax.tasks import barn


def candidates(key: jax.Array, n: int, config: barn.BarnConfig = barn.BarnConfig()) -> np.ndarray:
    """n unfiltered BARN candidates, uint8 [n, 30, 30] (`barn.generate`'s draws before its
    solvability check)."""
    k_fill, k_passes, k_maps = jax.random.split(key, 3)
    fill = jnp.asarray(config.fill_probabilities, jnp.float32)[
        jax.random.randint(k_fill, (n,), 0, len(config.fill_probabilities))]
    passes = jax.random.randint(k_passes, (n,), config.min_smoothing_passes, config.max_smoothing_passes + 1)
    draw = jax.vmap(lambda k, f, p: barn._candidate(k, f, p, config.max_smoothing_passes))
    rows = draw(jax.random.split(k_maps, n), fill, passes)
    if config.published_form:
        rows = barn._published_bits(rows)
    return np.asarray(barn._unpack(rows).astype(jnp.uint8))


def matched(carved: np.ndarray, natural: np.ndarray, tolerances) -> tuple[np.ndarray, np.ndarray]:
    """Indices (carved, natural) of pairs that differ by at most tolerances[k] in every column k
    of carved [n, K] and natural [m, K] (D_nav, and optionally the obstacle share): each carved
    map in turn (by its first column) takes the free natural map nearest in the largest of its
    tolerance-scaled differences."""
    tolerances = np.asarray(tolerances, float)
    free = np.ones(len(natural), bool)
    pairs = []
    for i in np.argsort(carved[:, 0], kind="stable"):
        gap = np.max(np.abs(natural - carved[i]) / np.maximum(tolerances, 1e-12), axis=1)
        gap = np.where(free, gap, np.inf)
        j = int(np.argmin(gap))
        if gap[j] <= 1.0:
            free[j] = False
            pairs.append((i, j))
    return np.array([i for i, _ in pairs], int), np.array([j for _, j in pairs], int)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=cli.positive_int, default=300, help="carved candidates to draw and match")
    p.add_argument("--pool", type=cli.positive_int, default=3000, help="natural maps to match from")
    p.add_argument("--tolerance", type=float, default=0.01, help="largest D_nav gap of a matched pair")
    p.add_argument("--density-tolerance", type=float, default=None,
                   help="also match the obstacle share within this (carved maps are denser at the same D_nav)")
    p.add_argument("--seed", type=int, default=2212)
    p.add_argument("--out", required=True, help="folder for natural.npz and carved.npz")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    radius = barn.BarnConfig().robot_radius_cells
    key, k_natural = jax.random.split(jax.random.PRNGKey(args.seed))
    carved = []
    while len(carved) < args.n:
        key, k = jax.random.split(key)
        grids = nav.clear_start_goal(jnp.asarray(candidates(k, 4 * args.n)), radius)
        repaired, was_carved, valid = (np.asarray(x) for x in nav.repair_grids(grids, radius))
        carved += list(repaired[was_carved & valid])
    carved = np.stack(carved[:args.n])
    natural = np.asarray(barn.generate(k_natural, args.pool, return_grids=True))
    d_nav = jax.jit(jax.vmap(lambda g: barn.difficulty(g)["D_nav"]))
    carved_d, natural_d = np.asarray(d_nav(jnp.asarray(carved))), np.asarray(d_nav(jnp.asarray(natural)))
    keys, tolerances = [(carved_d, natural_d)], [args.tolerance]
    if args.density_tolerance is not None:
        keys.append((carved[:, 1:-1].mean((1, 2)), natural[:, 1:-1].mean((1, 2))))
        tolerances.append(args.density_tolerance)
    i, j = matched(np.stack([c for c, _ in keys], 1), np.stack([n for _, n in keys], 1), tolerances)
    print(f"{len(i)} of {args.n} carved maps matched within D_nav {args.tolerance}"
          + (f" and obstacle share {args.density_tolerance}" if args.density_tolerance is not None else "")
          + f" among {args.pool} natural ones")
    for name, grids, d in (("carved", carved[i], carved_d[i]), ("natural", natural[j], natural_d[j])):
        np.savez_compressed(out / f"{name}.npz", grids=grids)
        print(f"{name:8s} {len(grids)} maps in {out / (name + '.npz')}: D_nav mean {d.mean():.3f}, "
              f"10/50/90 % {np.percentile(d, 10):.3f} / {np.percentile(d, 50):.3f} / {np.percentile(d, 90):.3f}, "
              f"obstacle share {grids[:, 1:-1].mean():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
