"""The task VAE (Flax): a latent task space for the teacher, trained on the reference set.

A task is seen as an image [H, W, C] (its domain's `TaskCodec` says how: `domains.TaskCodec`),
zero-padded to sides that are multiples of 2 ** len(vae.widths). The functions here take the
VAE's own section (`VAEConfig`) and the codec, never the whole config, so their jitted
programs are cached on exactly what shapes them (a change of `student.learning_rate` compiles
nothing here).

`decode` turns any latent (huge or non-finite ones included) into a valid task: the codec's
`to_tasks` repairs the decoder's output (see domains/nav.py and domains/quadruped.py).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import warnings
from typing import Any, ClassVar

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from gacl_jax import validation as v

DATA = ("auto", "reference", "random", "reference+generator")
UNSOLVABLE = ("carve", "reference")  # VAEConfig.unsolvable
REPLACED_SHARE_LIMIT = 0.2  # replaced_share_warning warns above this share of decodes
_CHECKPOINT_FORMAT = "gacl_jax.task_vae/1"


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """The task VAE and its training.

    latent_dim: size L of the latent space the teacher acts in (the paper's 32).
    widths: channels of the convolutional stages; each stage halves the image side.
    hidden: width of the dense layer between the convolutions and the latent.
    steps, batch_size, learning_rate: adam steps (cosine-decayed to 5 % of learning_rate).
    beta: weight of the KL term (beta-VAE); kl_warmup_steps: beta ramps up linearly from 0.
    data: what the VAE trains on.
      "auto" (default): "random" for clutr, "reference" for every other method
        (`training_config` resolves it; `train_vae` takes it resolved).
      "reference": the reference set T_real alone, mirrored by the task's symmetries at every
        step (`_mirror`): the paper's setting, in which the test generator stays unknown.
      "random": `extra_tasks` task-agnostic random levels of the domain
        (`TaskCodec.random_images`) and not T_real: CLUTR's setting (its VAE trains on random
        levels of the env's format, so CLUTR sees no real task).
      "reference+generator": T_real plus `extra_tasks` tasks of the library's own generator
        (`TaskCodec.generator_images`). That generator makes the held-out test tasks, so a VAE
        trained this way knows the test distribution: for VAE studies only, never for a method
        comparison.
    extra_tasks: how many random levels or generator tasks "random" and "reference+generator"
      add (unused by "reference").
    threshold: nav: a decoded cell is an obstacle where its probability exceeds this.
    unsolvable: nav: what becomes of a decoded map that no robot can cross. "carve" (default):
      clear a corridor one robot wide along its cheapest path (`domains.nav.repair_grids`);
      "reference": replace it with a reference task drawn at random. Carved maps are harder
      for a trained robot than their D_nav says (RESULTS.md, session 22), and a teacher can
      learn to write them; "reference" keeps every task a map the generator could have made.
    iou_loss_weight: nav: weight (nats per map) of a soft-Jaccard loss added to the Bernoulli
      NLL (0: off).
    log_every: steps between progress lines of a verbose `train_vae` (and the size of its jitted
      chunks).
    floor_scale, ceiling_scale: quadruped: metres per unit of the normalised terrain channels.
    height_noise_std: quadruped: std (normalised units) of the Gaussian likelihood of heights.
    The nav and quadruped fields are read by their domain's codec (`DomainSpec.codec`).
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
    unsolvable: str = "carve"
    log_every: int = 1_000
    floor_scale: float = 0.5
    ceiling_scale: float = 1.0
    height_noise_std: float = 0.05
    iou_loss_weight: float = 0.0

    # Fields added since runs were first saved: name -> the value every run before it ran with
    # (Config.from_dict fills it into an older config.json; see config.upgrade_fields).
    ADDED: ClassVar[dict[str, Any]] = {"unsolvable": "carve"}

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
        v.one_of("vae.unsolvable", self.unsolvable, UNSOLVABLE)
        v.non_negative("vae.iou_loss_weight", self.iou_loss_weight)
        v.positive("vae.log_every", self.log_every, integer=True)
        v.positive("vae.floor_scale", self.floor_scale)
        v.positive("vae.ceiling_scale", self.ceiling_scale)
        v.positive("vae.height_noise_std", self.height_noise_std)


def training_config(cfg) -> VAEConfig:
    """cfg.vae with data "auto" resolved by cfg.method: what the VAE of a run trains with."""
    if cfg.vae.data != "auto":
        return cfg.vae
    return dataclasses.replace(cfg.vae, data="random" if cfg.method == "clutr" else "reference")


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
    """How a codec's images sit in the network's input: task image [H, W], padded [Hp, Wp]."""

    shape: tuple[int, int]
    padded: tuple[int, int]

    @property
    def offset(self) -> tuple[int, int]:
        return tuple((p - s) // 2 for p, s in zip(self.padded, self.shape))


def _layout(vc: VAEConfig, codec) -> _Layout:
    m = 2 ** len(vc.widths)
    return _Layout(tuple(codec.shape), tuple(-(-s // m) * m for s in codec.shape))


def make_model(vc: VAEConfig, codec) -> TaskVAE:
    """The `TaskVAE` of `vc` over the images of `codec`."""
    return TaskVAE(vc.latent_dim, vc.widths, vc.hidden, (*_layout(vc, codec).padded, codec.channels))


@jax.jit(static_argnames=("vc", "codec"))
def init_params(vc: VAEConfig, codec, key):
    """Fresh VAE parameters (jitted: flax's eager init dispatches hundreds of small ops)."""
    x = jnp.zeros((1, *_layout(vc, codec).padded, codec.channels), jnp.float32)
    return make_model(vc, codec).init(key, x, key)


# ---- images ---------------------------------------------------------------------------------


def _pad(lay: _Layout, x):
    """[n, H, W, C] -> [n, Hp, Wp, C], zeros around."""
    (oh, ow), (h, w), (hp, wp) = lay.offset, lay.shape, lay.padded
    return jnp.pad(x, ((0, 0), (oh, hp - h - oh), (ow, wp - w - ow), (0, 0)))


def _crop(lay: _Layout, x):
    """[n, Hp, Wp, C] -> [n, H, W, C]."""
    (oh, ow), (h, w) = lay.offset, lay.shape
    return x[:, oh:oh + h, ow:ow + w]


def _mirror(flip_axes: tuple[int, ...], x, key):
    """Mirror each image [n, H, W, C] along each of `flip_axes` (the task's symmetries) with
    probability 1/2."""
    for axis, k in zip(flip_axes, jax.random.split(key, len(flip_axes))):
        flip = jax.random.bernoulli(k, 0.5, (x.shape[0], 1, 1, 1))
        x = jnp.where(flip, jnp.flip(x, axis), x)
    return x


# ---- training -------------------------------------------------------------------------------


def train_vae(vc: VAEConfig, codec, tasks, key, *, verbose: bool = False, return_curve: bool = False):
    """Train the VAE on `tasks` (a task batch [n] of the codec's domain) for `vc.steps` adam steps.

    The training set is `vc.data`'s (resolved: see `training_config`): `tasks` (the reference
    set), random levels, or both with generator tasks. Each step draws `batch_size` images
    uniformly, mirrors them by the task's symmetries (`_mirror`) and minimises the codec's
    reconstruction loss + beta * KL (beta warmed up over `kl_warmup_steps`). Steps run in jitted
    chunks of `log_every` (a `lax.scan` on accelerators; see `_train_chunk` for the CPU), with a
    progress line (mean loss, reconstruction, KL) after each when `verbose`.

    Returns params, or (params, curve) with `return_curve`: curve = dict of float32 [steps]
    ('loss', 'recon', 'kl'; per task, before beta; recon is the codec's NLL).
    """
    v.require(vc.data != "auto", "vae.data", "train_vae takes it resolved: pass vae.training_config(cfg), which "
              "picks the method's data")
    codec.check(tasks)
    init_key, loop_key, data_key = jax.random.split(key, 3)
    data = _training_images(vc, codec, tasks, data_key)
    params = init_params(vc, codec, init_key)
    carry = (params, jax.jit(_optimizer(vc).init)(params), jnp.int32(0))
    keys = jax.random.split(loop_key, vc.steps)
    chunks = []
    for start in range(0, vc.steps, vc.log_every):
        carry, metrics = _train_chunk(vc, codec, carry, data, keys[start:start + vc.log_every])
        chunks.append(metrics)
        if verbose:
            m = np.asarray(metrics).mean(0)
            print(f"vae step {min(start + vc.log_every, vc.steps)}/{vc.steps}: loss {m[0]:.2f} "
                  f"recon {m[1]:.2f} kl {m[2]:.2f}", flush=True)
    curve = np.concatenate([np.asarray(c) for c in chunks])
    curve = {"loss": curve[:, 0], "recon": curve[:, 1], "kl": curve[:, 2]}
    return (carry[0], curve) if return_curve else carry[0]


def _training_images(vc: VAEConfig, codec, reference, key) -> jax.Array:
    """The VAE's training images [n, H, W, C] (see VAEConfig.data)."""
    if vc.data == "random":
        return codec.random_images(key, vc.extra_tasks)
    images = codec.to_image(reference)
    if vc.data == "reference+generator":
        images = jnp.concatenate([images, codec.generator_images(key, vc.extra_tasks)])
    return images


def _optimizer(vc: VAEConfig):
    schedule = optax.cosine_decay_schedule(vc.learning_rate, vc.steps, alpha=0.05)
    return optax.chain(optax.clip_by_global_norm(1.0), optax.adam(schedule))


def _train_step(vc: VAEConfig, codec, carry, data, key):
    """One adam step: carry (params, opt_state, step) -> (carry, float32 [3] loss, recon, kl)."""
    lay, vae, tx = _layout(vc, codec), make_model(vc, codec), _optimizer(vc)
    params, opt_state, i = carry
    prior = distrax.MultivariateNormalDiag(jnp.zeros(vc.latent_dim), jnp.ones(vc.latent_dim))

    def loss_fn(params, batch, key, beta):
        out, mean, logvar = vae.apply(params, _pad(lay, batch), key)
        out = _crop(lay, out)
        kl = _posterior(mean, logvar).kl_divergence(prior)
        loss = jnp.mean(codec.loss(out, batch) + beta * kl)
        return loss, (jnp.mean(codec.nll(out, batch)), jnp.mean(kl))

    k_idx, k_aug, k_z = jax.random.split(key, 3)
    batch = _mirror(codec.flip_axes, data[jax.random.randint(k_idx, (vc.batch_size,), 0, data.shape[0])], k_aug)
    warm = jnp.minimum(1.0, (i + 1) / vc.kl_warmup_steps) if vc.kl_warmup_steps else 1.0
    (loss, (recon, kl)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, k_z, vc.beta * warm)
    updates, opt_state = tx.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state, i + 1), jnp.stack([loss, recon, kl])


@jax.jit(static_argnames=("vc", "codec"), donate_argnames="carry")
def _scan_steps(vc, codec, carry, data, keys):
    return jax.lax.scan(lambda c, k: _train_step(vc, codec, c, data, k), carry, keys)


_jit_step = jax.jit(_train_step, static_argnames=("vc", "codec"), donate_argnames="carry")


def _train_chunk(vc, codec, carry, data, keys):
    """Steps keys [k] in order -> (carry, metrics float32 [k, 3])."""
    if jax.default_backend() != "cpu":
        return _scan_steps(vc, codec, carry, data, keys)
    # XLA:CPU runs convolutions inside loop bodies ~25x slower than at the top level
    # (jax-ml/jax#12868), so on the CPU the steps are dispatched one by one.
    metrics = []
    for k in keys:
        carry, m = _jit_step(vc, codec, carry, data, k)
        metrics.append(m)
    return carry, jnp.stack(metrics)


# ---- encode / reconstruct / decode ----------------------------------------------------------


def encode(vc: VAEConfig, codec, params, tasks):
    """The posterior of each task: (mean [n, L], logvar [n, L]). Jittable."""
    codec.check(tasks)
    return _encode(vc, codec, params, codec.to_image(tasks))


@jax.jit(static_argnames=("vc", "codec"))
def _encode(vc, codec, params, x):
    return make_model(vc, codec).apply(params, _pad(_layout(vc, codec), x), method=TaskVAE.encode)


def reconstruct(vc: VAEConfig, codec, params, tasks):
    """Decode each task's posterior mean, without repair: `TaskCodec.reconstruction` of the
    decoder's output (nav: obstacle probabilities float32 [n, 30, 30]; quadruped: heights in
    metres float32 [n, 2, nx, ny]). Jittable."""
    mean, _ = encode(vc, codec, params, tasks)
    return codec.reconstruction(_decode_image(vc, codec, params, mean))


@jax.jit(static_argnames=("vc", "codec"))
def _decode_image(vc, codec, params, z):
    """z [n, L] -> decoder output cropped to the task image [n, H, W, C]."""
    return _crop(_layout(vc, codec), make_model(vc, codec).apply(params, z, method=TaskVAE.decode))


def decode(vc: VAEConfig, codec, params, z, reference=None, key=None):
    """Latents z [n, L] -> (valid tasks [n], stats). Jittable and vmappable.

    Non-finite entries of z are repaired first (NaN -> 0, +-inf -> +-1e6); the decoder's output
    then goes through the codec's `to_tasks`, which may draw replacements from `reference` (a
    task batch of the domain) with `key`. stats: {'repaired': bool [n] (the raw decode was
    invalid), 'replaced': bool [n]}.
    """
    z = jnp.asarray(z, jnp.float32)
    if z.ndim != 2 or z.shape[1] != vc.latent_dim:
        raise v.TaskError(f"z: expected shape [n, {vc.latent_dim}] (vae.latent_dim), got {tuple(z.shape)}")
    if reference is not None:
        if key is None:
            raise v.TaskError("decode: a key is required to draw replacements from `reference`")
        codec.check(reference)
    return _decode(vc, codec, params, z, reference, key)


@jax.jit(static_argnames=("vc", "codec"))
def _decode(vc, codec, params, z, reference, key):
    out = _decode_image(vc, codec, params, jnp.nan_to_num(z, nan=0.0, posinf=1e6, neginf=-1e6))
    return codec.to_tasks(out, reference, key)


def replaced_share_warning(stats, limit: float = REPLACED_SHARE_LIMIT) -> float:
    """Host side: the share of replaced decodes in `stats`; warns when it exceeds `limit`."""
    share = float(np.mean(np.asarray(stats["replaced"])))
    if share > limit:
        warnings.warn(f"{share:.0%} of decoded tasks were unsolvable after repair and replaced by reference "
                      f"tasks (more than {limit:.0%}): the teacher is far from what the VAE learned; retrain "
                      f"the VAE or bound the teacher's latents nearer the prior", stacklevel=2)
    return share




# ---- checkpoints ----------------------------------------------------------------------------


def _meta(vc: VAEConfig, codec) -> dict[str, Any]:
    return {"format": _CHECKPOINT_FORMAT, "env": codec.name, "grid_shape": list(codec.shape),
            "vae": dataclasses.asdict(vc)}


def save_vae(path, vc: VAEConfig, codec, params) -> pathlib.Path:
    """Save params and the VAE config to the folder `path` with orbax (written to a temporary
    folder and renamed, so a crash leaves no half checkpoint; an existing folder is replaced)."""
    import orbax.checkpoint as ocp

    path = pathlib.Path(path).expanduser().resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(path, ocp.args.Composite(params=ocp.args.StandardSave(params),
                                            meta=ocp.args.JsonSave(_meta(vc, codec))), force=True)
    return path


def load_vae(path, vc: VAEConfig, codec):
    """Params saved by `save_vae` at `path`, checked against `vc` and `codec`.

    Raises FileNotFoundError (no checkpoint there), ValueError (corrupt or not a VAE checkpoint)
    or ConfigError naming the field (`env`, `vae.latent_dim`, `vae.widths`, `vae.hidden`,
    `grid_shape`) that differs between the checkpoint and the arguments.
    """
    import orbax.checkpoint as ocp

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
    want = _meta(vc, codec)
    v.require(meta["env"] == want["env"], "env",
              f"the VAE checkpoint at {path} was trained for env {meta['env']!r}, the config asks for {want['env']!r}")
    for field in ("latent_dim", "widths", "hidden"):
        saved, asked = meta["vae"].get(field), want["vae"][field]
        saved = tuple(saved) if isinstance(saved, list) else saved
        v.require(saved == asked, f"vae.{field}",
                  f"the VAE checkpoint at {path} has {field} = {saved!r}, the config asks for {asked!r}")
    v.require(meta["grid_shape"] == want["grid_shape"], "grid_shape",
              f"the VAE checkpoint at {path} has grid shape {meta['grid_shape']}, the config {want['grid_shape']}")
    abstract = jax.eval_shape(lambda: init_params(vc, codec, jax.random.key(0)))
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            return ckptr.restore(path, ocp.args.Composite(params=ocp.args.StandardRestore(abstract)))["params"]
    except Exception as e:
        raise ValueError(f"VAE checkpoint at {path} is corrupt or incomplete (its parameters cannot be "
                         f"read): {e}") from e


def _cache_name(vc: VAEConfig, codec, tasks, key) -> str:
    """A folder name that changes with the domain, the VAE config, the training data (the
    reference set, and the codec with the generator configs it holds) and the key."""
    h = hashlib.sha256(json.dumps(_meta(vc, codec), sort_keys=True).encode())
    h.update(np.ascontiguousarray(np.asarray(codec.to_image(tasks), np.float32)).tobytes())
    h.update(repr(codec).encode())
    k = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    h.update(np.asarray(k).tobytes())
    return f"vae_{codec.name}_{h.hexdigest()[:16]}"


def pretrained_vae(vc: VAEConfig, codec, reference, key, cache_dir=None, *, verbose: bool = False):
    """Params of a VAE trained on `reference` with `key`: loaded from `cache_dir` when a VAE of
    the same domain, VAE config, data and key was saved there, else trained (and saved there)."""
    codec.check(reference)
    path = None if cache_dir is None else pathlib.Path(cache_dir) / _cache_name(vc, codec, reference, key)
    if path is not None and path.is_dir():
        return load_vae(path, vc, codec)
    params = train_vae(vc, codec, reference, key, verbose=verbose)
    if path is not None:
        save_vae(path, vc, codec, params)
    return params
