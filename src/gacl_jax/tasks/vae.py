"""The task VAE (Flax): a latent task space for the teacher, trained on the reference set.

A task is seen as an image [H, W, C], zero-padded to a multiple of 2 ** len(vae.widths):
- "nav": C = 1, the 30 x 30 occupancy grid (1 = obstacle) padded to 32 x 32 (one cell each
  side); Bernoulli likelihood (the decoder emits logits).
- "quadruped": C = 2, floor / vae.floor_scale and ceiling / vae.ceiling_scale (heights in
  metres) on `TerrainConfig.grid_shape`; Gaussian likelihood, std vae.height_noise_std.

`decode` turns any latent (huge or non-finite ones included) into a valid task: nav maps are
thresholded, walls set, the start and goal areas cleared and unsolvable maps repaired by
carving the cheapest robot-wide path (or replaced by a reference task); terrain heightmaps go
through `terrain.make_tasks`, which clips them and enforces the clearance.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import pathlib
import warnings
from typing import Any

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from gacl_jax import validation as v
from gacl_jax.tasks import barn, terrain

ENVS = ("nav", "quadruped")
DATA = ("auto", "reference", "random", "reference+generator")
REPLACED_SHARE_LIMIT = 0.2  # replaced_share_warning warns above this share of decodes
_CLEAR_COST = 1000.0  # repair: cost of clearing one obstacle cell, in path steps
_CHECKPOINT_FORMAT = "gacl_jax.task_vae/1"


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """The task VAE and its training.

    latent_dim: size L of the latent space the teacher acts in (the paper's 32). It bounds the
      held-out reconstruction: BARN maps are CA-smoothed noise (~170 nats a map by a context-model
      code length) whose variance spreads over hundreds of principal components (the first 32
      hold 22 %), so a 32-d VAE reconstructs held-out maps at IoU ~0.4 whatever its beta, width
      or loss, and only a larger latent lifts it (benchmarks/vae_quality.py; numbers in the
      docstring of tests/test_vae.py's slow test).
    widths: channels of the convolutional stages; each stage halves the image side.
    hidden: width of the dense layer between the convolutions and the latent.
    steps, batch_size, learning_rate: adam steps (cosine-decayed to 5 % of learning_rate).
    beta: weight of the KL term (beta-VAE); kl_warmup_steps: beta ramps up linearly from 0.
      Held-out IoU is the same for beta in [0.01, 0.1] (the decoder, not the KL, limits it) and
      falls above (0.3: -0.01, 1.0: -0.05); of those, 0.1 has the smallest KL (78 nats a map vs
      126 at 0.01), with prior decodes as often solvable before repair (0.94 vs 0.96).
    data: what the VAE trains on.
      "auto" (default): "random" for clutr, "reference" for every other method.
      "reference": the reference set T_real alone, mirrored by the task's symmetries at every
        step (`_mirror`): the paper's setting, in which the test generator stays unknown.
      "random": `extra_tasks` task-agnostic random levels (`barn.random_grids`,
        `terrain.random_terrain`) and not T_real: CLUTR's setting (its VAE trains on random
        levels of the env's format, so CLUTR sees no real task).
      "reference+generator": T_real plus `extra_tasks` tasks of the library's own generator
        (`barn.generate` / `terrain.generate`). That generator makes the held-out test tasks, so
        a VAE trained this way knows the test distribution: for VAE studies only, never for a
        method comparison.
    extra_tasks: how many random levels or generator tasks "random" and "reference+generator"
      add (unused by "reference"). A small set is memorised when passed over many times
      (benchmarks/vae_quality.py measures held-out reconstruction).
    threshold: a decoded nav cell is an obstacle where its probability exceeds this. 0.3
      maximised held-out IoU in every run of the study (best of a 0.05 grid: 0.25-0.3; 6000
      steps: IoU 0.416 at 0.3, 0.383 at 0.4) and brings the prior decodes' D_nav nearest the
      reference's (Kolmogorov-Smirnov distance 0.16 vs 0.21 at 0.4), at some density (0.160 vs
      0.122 at 0.4; real 0.128).
    (Numbers above: a CPU study with benchmarks/vae_quality.py, 2000-6000 steps of 32, widths
    16-32-64, hidden 256, the 50 real maps of tests/test_vae.py held out; not yet measured at
    these defaults.)
    iou_loss_weight: nav only: weight (nats per map) of a soft-Jaccard loss added to the
      Bernoulli NLL. 1000 raised held-out IoU by 0.02 (0.035 at p > 0.4), mostly in the rows
      next to the walls, but made prior decodes denser (0.19-0.22) and less often solvable
      before repair (0.73-0.79 vs 0.86-0.91): off by default.
    log_every: steps between progress lines of a verbose `train_vae`.
    floor_scale, ceiling_scale: metres per unit of the normalised terrain channels.
    height_noise_std: std (normalised units) of the Gaussian likelihood of terrain heights.
    """

    latent_dim: int = 32
    widths: tuple[int, ...] = (32, 64, 128)
    hidden: int = 512
    steps: int = 20_000
    batch_size: int = 64
    learning_rate: float = 1e-3
    beta: float = 0.1
    kl_warmup_steps: int = 2_000
    data: str = "auto"
    extra_tasks: int = 20_000
    threshold: float = 0.3
    log_every: int = 1_000
    floor_scale: float = 0.5
    ceiling_scale: float = 1.0
    height_noise_std: float = 0.05
    iou_loss_weight: float = 0.0

    def __post_init__(self):
        v.positive("vae.latent_dim", self.latent_dim, integer=True)
        v.require(isinstance(self.widths, tuple) and len(self.widths) > 0, "vae.widths",
                  f"must be a non-empty tuple of channel counts, got {self.widths!r}")
        for w in self.widths:
            v.positive("vae.widths", w, integer=True)
        v.positive("vae.hidden", self.hidden, integer=True)
        v.positive("vae.steps", self.steps, integer=True)
        v.positive("vae.batch_size", self.batch_size, integer=True)
        v.positive("vae.learning_rate", self.learning_rate)
        v.non_negative("vae.beta", self.beta)
        v.require(isinstance(self.kl_warmup_steps, int) and self.kl_warmup_steps >= 0, "vae.kl_warmup_steps",
                  f"must be an integer >= 0, got {self.kl_warmup_steps!r}")
        v.one_of("vae.data", self.data, DATA)
        v.require(isinstance(self.extra_tasks, int) and self.extra_tasks >= 0, "vae.extra_tasks",
                  f"must be an integer >= 0, got {self.extra_tasks!r}")
        v.require(self.extra_tasks > 0 or self.data in ("auto", "reference"), "vae.extra_tasks",
                  f"must be > 0 with vae.data = {self.data!r} (the number of tasks it trains on)")
        v.require(isinstance(self.threshold, float) and 0.0 < self.threshold < 1.0, "vae.threshold",
                  f"must be a float in (0, 1), got {self.threshold!r}")
        v.non_negative("vae.iou_loss_weight", self.iou_loss_weight)
        v.positive("vae.log_every", self.log_every, integer=True)
        v.positive("vae.floor_scale", self.floor_scale)
        v.positive("vae.ceiling_scale", self.ceiling_scale)
        v.positive("vae.height_noise_std", self.height_noise_std)


# ---- the network ----------------------------------------------------------------------------


class _Encoder(nn.Module):
    latent_dim: int
    widths: tuple[int, ...]
    hidden: int

    @nn.compact
    def __call__(self, x):
        """x [B, Hp, Wp, C] -> (mean [B, L], logvar [B, L]); each stage a stride-2 4x4 conv."""
        for w in self.widths:
            x = nn.gelu(nn.Conv(w, (4, 4), strides=(2, 2))(x))
        x = nn.gelu(nn.Dense(self.hidden)(x.reshape(x.shape[0], -1)))
        return nn.Dense(self.latent_dim)(x), nn.Dense(self.latent_dim)(x)


def _depth_to_space(x):
    """[B, H, W, 4C] -> [B, 2H, 2W, C] (pixel shuffle; neither jax nor flax has one)."""
    b, h, w, c4 = x.shape
    x = x.reshape(b, h, w, 2, 2, c4 // 4)
    return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * w, c4 // 4)


class _Decoder(nn.Module):
    widths: tuple[int, ...]
    hidden: int
    image_shape: tuple[int, int, int]

    @nn.compact
    def __call__(self, z):
        """z [B, L] -> logits / normalised heights [B, Hp, Wp, C].

        The encoder mirrored; each stage doubles the side by a 3x3 conv to 4x the channels and a
        pixel shuffle (sub-pixel convolution, Shi et al. 2016) rather than a transposed conv,
        whose weight gradient XLA:CPU computes ~10x slower.
        """
        hp, wp, c = self.image_shape
        k = 2 ** len(self.widths)
        x = nn.gelu(nn.Dense(self.hidden)(z))
        x = nn.gelu(nn.Dense(hp // k * wp // k * self.widths[-1])(x))
        x = x.reshape(z.shape[0], hp // k, wp // k, self.widths[-1])
        for w in (*reversed(self.widths[:-1]), self.widths[0]):
            x = nn.gelu(_depth_to_space(nn.Conv(4 * w, (3, 3))(x)))
        return nn.Conv(c, (3, 3))(x)


class TaskVAE(nn.Module):
    """Convolutional VAE over task images [B, Hp, Wp, C] with a diagonal-Gaussian latent [B, L]."""

    latent_dim: int
    widths: tuple[int, ...]
    hidden: int
    image_shape: tuple[int, int, int]  # (Hp, Wp, C), sides multiples of 2 ** len(widths)

    def setup(self):
        self.encoder = _Encoder(self.latent_dim, self.widths, self.hidden)
        self.decoder = _Decoder(self.widths, self.hidden, self.image_shape)

    def __call__(self, x, key):
        """x [B, Hp, Wp, C] -> (decoder output [B, Hp, Wp, C], mean [B, L], logvar [B, L])."""
        mean, logvar = self.encoder(x)
        z = _posterior(mean, logvar).sample(seed=key)
        return self.decoder(z), mean, logvar

    def encode(self, x):
        return self.encoder(x)

    def decode(self, z):
        return self.decoder(z)


def _posterior(mean, logvar):
    return distrax.MultivariateNormalDiag(mean, jnp.exp(0.5 * logvar))


@dataclasses.dataclass(frozen=True)
class _Layout:
    """How one env's tasks become images: task grid [H, W], C channels, padded [Hp, Wp]."""

    shape: tuple[int, int]
    channels: int
    padded: tuple[int, int]

    @property
    def offset(self) -> tuple[int, int]:
        return tuple((p - s) // 2 for p, s in zip(self.padded, self.shape))

    @property
    def flip_axes(self) -> tuple[int, ...]:
        """Axes of [n, H, W, C] along which mirroring a task gives a task of the same kind."""
        return (1, 2) if self.channels == 1 else (2,)


def _layout(cfg) -> _Layout:
    v.one_of("env", cfg.env, ENVS)
    if cfg.env == "nav":
        shape, channels = (barn.GRID_SIZE, barn.GRID_SIZE), 1
    else:
        shape, channels = tuple(int(s) for s in cfg.terrain.grid_shape), 2
    m = 2 ** len(cfg.vae.widths)
    return _Layout(shape, channels, tuple(-(-s // m) * m for s in shape))


def make_model(cfg) -> TaskVAE:
    """The `TaskVAE` for `cfg.env` and `cfg.vae`."""
    lay = _layout(cfg)
    return TaskVAE(cfg.vae.latent_dim, cfg.vae.widths, cfg.vae.hidden, (*lay.padded, lay.channels))


@jax.jit(static_argnames="cfg")
def init_params(cfg, key):
    """Fresh VAE parameters (jitted: flax's eager init dispatches hundreds of small ops)."""
    lay = _layout(cfg)
    x = jnp.zeros((1, *lay.padded, lay.channels), jnp.float32)
    return make_model(cfg).init(key, x, key)


# ---- tasks <-> images -----------------------------------------------------------------------


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_tasks(cfg, tasks) -> None:
    """Shapes always (they are static); values too when the arrays are concrete (outside jit)."""
    lay = _layout(cfg)
    names = ("grid",) if cfg.env == "nav" else ("floor", "ceiling")
    kind = "NavTask" if cfg.env == "nav" else "TerrainTask"
    for name in names:
        if not hasattr(tasks, name):
            raise v.TaskError(f"tasks: expected a {kind} batch for env {cfg.env!r}, got {type(tasks).__name__}")
        shape = tuple(getattr(tasks, name).shape)
        if len(shape) != 3 or shape[1:] != lay.shape or shape[0] < 1:
            raise v.TaskError(f"tasks.{name}: expected shape [n, {lay.shape[0]}, {lay.shape[1]}] with n >= 1 "
                              f"(a batch; add a leading axis for one task), got {shape}")
    arrays = [getattr(tasks, name) for name in names]
    if all(_is_concrete(a) for a in arrays):
        if cfg.env == "nav":
            barn.check_grids(np.asarray(arrays[0]))
        else:
            terrain.check_heightmaps(np.asarray(arrays[0]), np.asarray(arrays[1]), cfg.terrain)


def _channels(cfg, tasks) -> jax.Array:
    """Tasks -> normalised images [n, H, W, C] float32 (unpadded)."""
    if cfg.env == "nav":
        return tasks.grid.astype(jnp.float32)[..., None]
    return jnp.stack([tasks.floor / cfg.vae.floor_scale, tasks.ceiling / cfg.vae.ceiling_scale], axis=-1)


def _pad(lay: _Layout, x):
    """[n, H, W, C] -> [n, Hp, Wp, C], zeros around."""
    (oh, ow), (h, w), (hp, wp) = lay.offset, lay.shape, lay.padded
    return jnp.pad(x, ((0, 0), (oh, hp - h - oh), (ow, wp - w - ow), (0, 0)))


def _crop(lay: _Layout, x):
    """[n, Hp, Wp, C] -> [n, H, W, C]."""
    (oh, ow), (h, w) = lay.offset, lay.shape
    return x[:, oh:oh + h, ow:ow + w]


def _mirror(lay: _Layout, x, key):
    """Mirror each image [n, H, W, C] along each of the task's symmetry axes with probability 1/2
    (nav: rows and columns; terrain: across the corridor). Random shifts of the obstacle field
    were tried as well and did not raise held-out IoU (0.342 vs 0.339)."""
    for axis, k in zip(lay.flip_axes, jax.random.split(key, len(lay.flip_axes))):
        flip = jax.random.bernoulli(k, 0.5, (x.shape[0], 1, 1, 1))
        x = jnp.where(flip, jnp.flip(x, axis), x)
    return x


def _recon_nll(cfg, out, target):
    """Negative log-likelihood per task [n] of target [n, H, W, C] under decoder output `out`."""
    if cfg.env == "nav":
        return optax.sigmoid_binary_cross_entropy(out, target).sum((1, 2, 3))
    sigma = cfg.vae.height_noise_std
    return -distrax.Normal(out, sigma).log_prob(target).sum((1, 2, 3))


def _recon_loss(cfg, out, target):
    """The reconstruction term of the training loss per task [n]: `_recon_nll`, plus
    vae.iou_loss_weight * `soft_jaccard_loss` for nav."""
    nll = _recon_nll(cfg, out, target)
    if cfg.env == "nav" and cfg.vae.iou_loss_weight:
        return nll + cfg.vae.iou_loss_weight * soft_jaccard_loss(out, target)
    return nll


def soft_jaccard_loss(logits, target):
    """1 - soft IoU per map [n] of sigmoid(logits) against target, both [n, H, W, C]:
    1 - sum(p t) / (sum(p) + sum(t) - sum(p t)), 0 for two empty maps. Hand-written:
    optax.losses.dice_loss(alpha=1, beta=1) computes it only in optax releases newer than the
    0.2.5 that pyproject allows (its alpha and beta came in late 2025)."""
    p = jax.nn.sigmoid(logits)
    inter = (p * target).sum((1, 2, 3))
    union = p.sum((1, 2, 3)) + target.sum((1, 2, 3)) - inter
    return 1.0 - jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 1.0)


# ---- training -------------------------------------------------------------------------------


def train_vae(cfg, tasks, key, *, verbose: bool = False, return_curve: bool = False):
    """Train the VAE on `tasks` (a NavTask / TerrainTask batch [n]) for `cfg.vae.steps` adam steps.

    The training set is `training_data(cfg)`'s: `tasks` (the reference set), random levels, or
    both with generator tasks (see VAEConfig.data). Each step draws
    `batch_size` tasks uniformly, mirrors them by the task's symmetries (`_mirror`) and
    minimises reconstruction NLL + beta * KL (beta warmed up over `kl_warmup_steps`). Steps run
    in jitted chunks of `log_every` (a `lax.scan` on accelerators; see `_train_chunk` for the
    CPU), with a progress line (mean loss, reconstruction, KL) after each when `verbose`.

    Returns params, or (params, curve) with `return_curve`: curve = dict of float32 [steps]
    ('loss', 'recon', 'kl'; per task, before beta).
    """
    _check_tasks(cfg, tasks)
    vc = cfg.vae
    init_key, loop_key, data_key = jax.random.split(key, 3)
    data = _training_images(cfg, tasks, data_key)
    params = init_params(cfg, init_key)
    carry = (params, jax.jit(_optimizer(cfg).init)(params), jnp.int32(0))
    keys = jax.random.split(loop_key, vc.steps)
    chunks = []
    for start in range(0, vc.steps, vc.log_every):
        carry, metrics = _train_chunk(cfg, carry, data, keys[start:start + vc.log_every])
        chunks.append(metrics)
        if verbose:
            m = np.asarray(metrics).mean(0)
            print(f"vae step {min(start + vc.log_every, vc.steps)}/{vc.steps}: loss {m[0]:.2f} "
                  f"recon {m[1]:.2f} kl {m[2]:.2f}", flush=True)
    curve = np.concatenate([np.asarray(c) for c in chunks])
    curve = {"loss": curve[:, 0], "recon": curve[:, 1], "kl": curve[:, 2]}
    return (carry[0], curve) if return_curve else carry[0]


def training_data(cfg) -> str:
    """What the VAE of `cfg` trains on: cfg.vae.data with "auto" resolved by cfg.method."""
    if cfg.vae.data != "auto":
        return cfg.vae.data
    return "random" if cfg.method == "clutr" else "reference"


def _training_images(cfg, reference, key) -> jax.Array:
    """The VAE's training images [n, H, W, C] (see VAEConfig.data)."""
    data, n = training_data(cfg), cfg.vae.extra_tasks
    if data == "random":
        if cfg.env == "nav":
            return barn.random_grids(key, n).astype(jnp.float32)[..., None]
        return _channels(cfg, terrain.random_terrain(key, n, cfg.terrain))
    images = _channels(cfg, reference)
    if data == "reference+generator":
        if cfg.env == "nav":
            generated = barn.generate(key, n, cfg.barn, return_grids=True).astype(jnp.float32)[..., None]
        else:
            generated = _channels(cfg, terrain.generate(key, n, cfg.terrain))
        images = jnp.concatenate([images, generated])
    return images


def _optimizer(cfg):
    vc = cfg.vae
    schedule = optax.cosine_decay_schedule(vc.learning_rate, vc.steps, alpha=0.05)
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(schedule))


def _train_step(cfg, carry, data, key):
    """One adam step: carry (params, opt_state, step) -> (carry, float32 [3] loss, recon, kl)."""
    vc, lay, vae, tx = cfg.vae, _layout(cfg), make_model(cfg), _optimizer(cfg)
    params, opt_state, i = carry
    prior = distrax.MultivariateNormalDiag(jnp.zeros(vc.latent_dim), jnp.ones(vc.latent_dim))

    def loss_fn(params, batch, key, beta):
        out, mean, logvar = vae.apply(params, _pad(lay, batch), key)
        out = _crop(lay, out)
        kl = _posterior(mean, logvar).kl_divergence(prior)
        loss = jnp.mean(_recon_loss(cfg, out, batch) + beta * kl)
        return loss, (jnp.mean(_recon_nll(cfg, out, batch)), jnp.mean(kl))

    k_idx, k_aug, k_z = jax.random.split(key, 3)
    batch = _mirror(lay, data[jax.random.randint(k_idx, (vc.batch_size,), 0, data.shape[0])], k_aug)
    warm = jnp.minimum(1.0, (i + 1) / vc.kl_warmup_steps) if vc.kl_warmup_steps else 1.0
    (loss, (recon, kl)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, k_z, vc.beta * warm)
    updates, opt_state = tx.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state, i + 1), jnp.stack([loss, recon, kl])


@jax.jit(static_argnames="cfg", donate_argnames="carry")
def _scan_steps(cfg, carry, data, keys):
    return jax.lax.scan(lambda c, k: _train_step(cfg, c, data, k), carry, keys)


_jit_step = jax.jit(_train_step, static_argnames="cfg", donate_argnames="carry")


def _train_chunk(cfg, carry, data, keys):
    """Steps keys [k] in order -> (carry, metrics float32 [k, 3])."""
    if jax.default_backend() != "cpu":
        return _scan_steps(cfg, carry, data, keys)
    # XLA:CPU runs convolutions inside loop bodies ~25x slower than at the top level
    # (jax-ml/jax#12868; measured here), so on the CPU the steps are dispatched one by one.
    metrics = []
    for k in keys:
        carry, m = _jit_step(cfg, carry, data, k)
        metrics.append(m)
    return carry, jnp.stack(metrics)


# ---- encode / reconstruct / decode ----------------------------------------------------------


def encode(cfg, params, tasks):
    """The posterior of each task: (mean [n, L], logvar [n, L]). Jittable."""
    _check_tasks(cfg, tasks)
    return _encode(cfg, params, _channels(cfg, tasks))


@jax.jit(static_argnames="cfg")
def _encode(cfg, params, x):
    return make_model(cfg).apply(params, _pad(_layout(cfg), x), method=TaskVAE.encode)


def reconstruct(cfg, params, tasks):
    """Decode each task's posterior mean, without repair. Jittable.

    nav: per-cell obstacle probabilities float32 [n, 30, 30]; quadruped: heights in metres
    float32 [n, 2, Hx, Hy] (floor, ceiling).
    """
    mean, _ = encode(cfg, params, tasks)
    out = _decode_raw(cfg, params, mean)
    if cfg.env == "nav":
        return jax.nn.sigmoid(out[..., 0])
    return jnp.moveaxis(out, -1, 1)


@jax.jit(static_argnames="cfg")
def _decode_raw(cfg, params, z):
    """z [n, L] -> decoder output cropped to the task grid [n, H, W, C] (heights in metres)."""
    lay = _layout(cfg)
    out = _crop(lay, make_model(cfg).apply(params, z, method=TaskVAE.decode))
    if cfg.env == "quadruped":
        out = out * jnp.array([cfg.vae.floor_scale, cfg.vae.ceiling_scale])
    return out


def decode(cfg, params, z, reference=None, key=None):
    """Latents z [n, L] -> (valid tasks [n], stats). Jittable and vmappable.

    Non-finite entries of z are repaired first (NaN -> 0, +-inf -> +-1e6).
    nav: the decoded map is thresholded (obstacle where p > vae.threshold), then `repair_grids`:
    walls set, start and goal areas cleared, a map that `barn.is_solvable` rejects carved
    along the cheapest robot-wide path and checked again; if it still fails it is replaced by
    a task of `reference` (a NavTask batch) drawn with `key`, or by the open field (walls
    only) when no reference is given.
    quadruped: heights go through `terrain.make_tasks` (clipping, clearance); nothing is
    replaced.
    stats: {'repaired': bool [n] (the raw decode was invalid), 'replaced': bool [n]}.
    """
    z = jnp.asarray(z, jnp.float32)
    if z.ndim != 2 or z.shape[1] != cfg.vae.latent_dim:
        raise v.TaskError(f"z: expected shape [n, {cfg.vae.latent_dim}] (vae.latent_dim), got {tuple(z.shape)}")
    if reference is not None:
        if key is None:
            raise v.TaskError("decode: a key is required to draw replacements from `reference`")
        _check_tasks(cfg, reference)
    return _decode(cfg, params, z, reference, key)


@jax.jit(static_argnames="cfg")
def _decode(cfg, params, z, reference, key):
    out = _decode_raw(cfg, params, jnp.nan_to_num(z, nan=0.0, posinf=1e6, neginf=-1e6))
    if cfg.env == "quadruped":
        return tasks_from_heights(cfg, out)
    obstacle = jax.nn.sigmoid(out[..., 0]) > cfg.vae.threshold
    return tasks_from_grids(cfg, obstacle.astype(jnp.uint8), reference, key)


def tasks_from_grids(cfg, grids, reference=None, key=None):
    """Occupancy grids uint8 [n, 30, 30] -> (valid NavTask [n], stats): `repair_grids`, then a
    map still unsolvable is replaced by a task of `reference` drawn with `key` (or by the open
    field when no reference is given). stats: 'repaired', 'replaced' bool [n]. Jittable."""
    radius = cfg.barn.robot_radius_cells
    grids, repaired, valid = repair_grids(grids, radius)
    stats = {"repaired": repaired, "replaced": ~valid}
    if reference is None:
        open_field = clear_start_goal(jnp.zeros_like(grids[0]), radius)
        return barn.make_tasks(jnp.where(valid[:, None, None], grids, open_field), radius), stats
    tasks = barn.make_tasks(grids, radius)
    index = jax.random.randint(key, (grids.shape[0],), 0, reference.grid.shape[0])
    drawn = jax.tree.map(lambda r: r[index], reference)
    tasks = jax.tree.map(lambda a, b: jnp.where(valid.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), tasks, drawn)
    return tasks, stats


def repair_grids(grids, radius: int):
    """Make occupancy grids uint8 [n, 30, 30] valid where possible: walls set, start and goal
    areas cleared (`clear_start_goal`), then each map `barn.is_solvable` rejects carved
    (`carve_cheapest_path`). Returns (grids [n, 30, 30], repaired bool [n]: it was carved,
    valid bool [n]: solvable now). Jittable."""
    solvable_fn = jax.vmap(functools.partial(barn.is_solvable, robot_radius=radius))
    grids = clear_start_goal(grids, radius)
    solvable = solvable_fn(grids)
    carved = jax.vmap(carve_cheapest_path, in_axes=(0, None))(grids, radius)
    grids = jnp.where(solvable[:, None, None], grids, carved)
    return grids, ~solvable, solvable_fn(grids)


def tasks_from_heights(cfg, heights):
    """Heights float32 [n, nx, ny, 2] (floor, ceiling; metres) -> (valid TerrainTask [n], stats)
    through `terrain.make_tasks` (clipping, clearance, start area). stats: 'repaired' bool [n]
    (some height changed by more than 1e-6 m), 'replaced' all False. Jittable."""
    floor, ceiling = heights[..., 0], heights[..., 1]
    tasks = terrain.make_tasks(floor, ceiling, cfg.terrain)
    changed = (jnp.abs(tasks.floor - floor) > 1e-6) | (jnp.abs(tasks.ceiling - ceiling) > 1e-6)
    repaired = jnp.any(changed, axis=(1, 2))
    return tasks, {"repaired": repaired, "replaced": jnp.zeros_like(repaired)}


# ---- nav repair -----------------------------------------------------------------------------


def start_goal_rows(radius: int) -> tuple[int, int]:
    """Rows [lo, hi) of the start and goal areas: every cell that a robot of `radius` cells
    covers when centred on a row next to the start line (y of `barn.START_POSE`, 2.25 m)."""
    centre = barn.START_POSE[1] / barn.CELL_SIZE - 0.5  # 14.5: between rows 14 and 15
    return math.floor(centre) - radius, math.ceil(centre) + radius + 1


def clear_start_goal(grids, radius: int):
    """Set walls (rows 0 and 29) and free the start area (columns [0, radius], rows of
    `start_goal_rows`) and the goal area (the last radius + 1 columns, same rows) of grids
    uint8 [..., 30, 30]."""
    n = barn.GRID_SIZE
    rows, cols = jnp.arange(n)[:, None], jnp.arange(n)[None, :]
    lo, hi = start_goal_rows(radius)
    area = (rows >= lo) & (rows < hi) & ((cols <= radius) | (cols >= n - 1 - radius))
    wall = (rows == 0) | (rows == n - 1)
    return jnp.where(wall, 1, jnp.where(area, 0, grids)).astype(jnp.uint8)


_STEPS4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


def carve_cheapest_path(grid, radius: int):
    """Clear the footprints along the cheapest robot path from column 0 to column 29.
    grid uint8 [30, 30] -> uint8 [30, 30].

    A robot centre may sit on rows [1 + radius, 28 - radius] (its footprint, the square of
    side 2 * radius + 1, misses the walls); entering a centre costs 1 plus _CLEAR_COST per
    obstacle cell in its footprint. The cheapest 4-connected path (BARN's robot moves reach
    exactly the 4-connected C-space) comes from a Bellman-Ford relaxation (neighbour-min
    sweeps in a `lax.while_loop`: a priority-queue Dijkstra does not vectorise) and a
    backtrack; clearing every footprint on it makes the map solvable whatever the rest holds.
    """
    side = 2 * radius + 1
    counts = jax.lax.reduce_window(grid.astype(jnp.float32), 0.0, jax.lax.add, (side, side), (1, 1), "SAME")
    rows = jnp.arange(grid.shape[0])[:, None]
    centre_ok = (rows >= 1 + radius) & (rows <= grid.shape[0] - 2 - radius)
    cost = jnp.where(centre_ok, 1.0 + _CLEAR_COST * counts, jnp.inf)
    dist = _cheapest_from_left(cost)
    path = _backtrack(dist, jnp.argmin(dist[:, -1]))
    cleared = jax.lax.reduce_window(path, False, jax.lax.bitwise_or, (side, side), (1, 1), "SAME")
    return jnp.where(cleared, 0, grid).astype(grid.dtype)


def _neighbours4(x):
    """x [H, W] -> [4, H, W]: each cell's neighbour at each of _STEPS4 (inf off the grid)."""
    p = jnp.pad(x, 1, constant_values=jnp.inf)
    h, w = x.shape
    return jnp.stack([p[1 + dr:1 + dr + h, 1 + dc:1 + dc + w] for dr, dc in _STEPS4])


def _cheapest_from_left(cost):
    """Cheapest 4-connected path cost [H, W] to each cell from any cell of column 0 (both ends'
    costs included); inf where unreachable."""
    h, w = cost.shape
    dist = jnp.where(jnp.arange(w)[None, :] == 0, cost, jnp.inf)

    def sweep(carry):
        dist, _, i = carry
        new = jnp.minimum(dist, _neighbours4(dist).min(0) + cost)
        return new, jnp.any(new < dist), i + 1

    dist, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < h * w), sweep, (dist, True, 0))
    return dist


def _backtrack(dist, end_row):
    """bool [H, W]: the cells of a cheapest path, walked back from (end_row, W - 1) to column 0
    by always stepping to the cheapest neighbour (dist falls strictly, so the walk ends)."""
    h, w = dist.shape
    neighbours = _neighbours4(dist)
    steps = jnp.array(_STEPS4)

    def walk(carry):
        cell, path, _, i = carry
        path = path.at[cell[0], cell[1]].set(True)
        nxt = cell + steps[jnp.argmin(neighbours[:, cell[0], cell[1]])]
        return nxt, path, cell[1] == 0, i + 1

    start = (jnp.stack([end_row, w - 1]).astype(jnp.int32), jnp.zeros((h, w), bool), False, 0)
    _, path, _, _ = jax.lax.while_loop(lambda c: ~c[2] & (c[3] < h * w), walk, start)
    return path


def replaced_share_warning(stats, limit: float = REPLACED_SHARE_LIMIT) -> float:
    """Host side: the share of replaced decodes in `stats`; warns when it exceeds `limit`."""
    share = float(np.mean(np.asarray(stats["replaced"])))
    if share > limit:
        warnings.warn(f"{share:.0%} of decoded tasks were unsolvable after repair and replaced by reference "
                      f"tasks (more than {limit:.0%}): the teacher is far from what the VAE learned; retrain "
                      f"the VAE or bound the teacher's latents nearer the prior", stacklevel=2)
    return share


# ---- checkpoints ----------------------------------------------------------------------------


def _meta(cfg) -> dict[str, Any]:
    lay = _layout(cfg)
    return {"format": _CHECKPOINT_FORMAT, "env": cfg.env, "grid_shape": list(lay.shape),
            "vae": dataclasses.asdict(cfg.vae), "data": training_data(cfg)}


def save_vae(path, cfg, params) -> pathlib.Path:
    """Save params and the VAE config to the folder `path` with orbax (written to a temporary
    folder and renamed, so a crash leaves no half checkpoint; an existing folder is replaced)."""
    path = pathlib.Path(path).expanduser().resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(path, ocp.args.Composite(params=ocp.args.StandardSave(params),
                                            meta=ocp.args.JsonSave(_meta(cfg))), force=True)
    return path


def load_vae(path, cfg):
    """Params saved by `save_vae` at `path`, checked against `cfg`.

    Raises FileNotFoundError (no checkpoint there), ValueError (corrupt or not a VAE checkpoint)
    or ConfigError naming the field (`env`, `vae.latent_dim`, `vae.widths`, `vae.hidden`, grid
    shape) that differs between the checkpoint and `cfg`.
    """
    path = pathlib.Path(path).expanduser().resolve()
    if not path.is_dir():
        raise FileNotFoundError(f"no VAE checkpoint at {path}")
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            meta = ckptr.restore(path, ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many kinds; all mean the same thing here
        raise ValueError(f"VAE checkpoint at {path} is corrupt or incomplete (its metadata cannot be read): {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != _CHECKPOINT_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(f"{path} is not a gacl_jax task VAE checkpoint (format {found!r})")
    want = _meta(cfg)
    v.require(meta["env"] == want["env"], "env",
              f"the VAE checkpoint at {path} was trained for env {meta['env']!r}, the config asks for {want['env']!r}")
    for field in ("latent_dim", "widths", "hidden"):
        saved, asked = meta["vae"].get(field), want["vae"][field]
        saved = tuple(saved) if isinstance(saved, list) else saved
        v.require(saved == asked, f"vae.{field}",
                  f"the VAE checkpoint at {path} has {field} = {saved!r}, the config asks for {asked!r}")
    v.require(meta["grid_shape"] == want["grid_shape"], "terrain.grid_shape",
              f"the VAE checkpoint at {path} has grid shape {meta['grid_shape']}, the config {want['grid_shape']}")
    abstract = jax.eval_shape(lambda: init_params(cfg, jax.random.key(0)))
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            return ckptr.restore(path, ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))["params"]
    except Exception as e:
        raise ValueError(f"VAE checkpoint at {path} is corrupt or incomplete (its parameters cannot be "
                         f"read): {e}") from e


def _cache_name(cfg, tasks, key) -> str:
    """A folder name that changes with the env, the VAE config, the training data (the reference
    set, what `training_data` adds to it and the generators' configs) and the key."""
    h = hashlib.sha256(json.dumps(_meta(cfg), sort_keys=True).encode())
    h.update(np.ascontiguousarray(np.asarray(_channels(cfg, tasks), np.float32)).tobytes())
    h.update(json.dumps([dataclasses.asdict(cfg.barn), dataclasses.asdict(cfg.terrain)], sort_keys=True).encode())
    k = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    h.update(np.asarray(k).tobytes())
    return f"vae_{cfg.env}_{h.hexdigest()[:16]}"


def pretrained_vae(cfg, reference, key, cache_dir=None, *, verbose: bool = False):
    """Params of a VAE trained on `reference` with `key`: loaded from `cache_dir` when a VAE of
    the same env, VAE config, data and key was saved there, else trained (and saved there)."""
    _check_tasks(cfg, reference)
    path = None if cache_dir is None else pathlib.Path(cache_dir) / _cache_name(cfg, reference, key)
    if path is not None and path.is_dir():
        return load_vae(path, cfg)
    params = train_vae(cfg, reference, key, verbose=verbose)
    if path is not None:
        save_vae(path, cfg, params)
    return params
