"""The guide classifier: (observation chunk, action chunk[, diffusion step]) -> {SR, FR, IR}.

Training (``train_guide_classifiers``) is one jitted function that vmaps over label sets: the
instances are shared by every z threshold and only the labels change, so a whole z grid trains
in one call and one compile.

Class imbalance (IR outnumbers SR + FR by more than 10:1 in the paper): by default
(``imbalance="weighted"``) the cross-entropy is weighted by inverse class frequency, computed
per label set from its valid labels (w_c = n_valid / (n_present n_c), 0 for an absent class), with
instances drawn uniformly. ``"balanced"`` instead draws a present class uniformly and then one of its
instances uniformly (each class equally often) and leaves the loss unweighted;
``"none"`` is plain cross-entropy.

Noised training (``noise_actions=True``, the default): the classifier is queried during
guidance on noisy chunks x_k, so each training chunk is replaced by
``x_k = sqrt(abar_k) a + sqrt(1 - abar_k) eps`` with k ~ U{0, ..., K-1}, eps ~ N(0, I) drawn
afresh at every step, and k is fed to the network (sinusoidal embedding).

Classifier modes (``classifier_mode_config``): "paper" is PPGuide's classifier, a plain MLP on
the clean (observation, action chunk) pair with standard cross-entropy (no step input, no noise
augmentation, no class weights); "noise_aware" is this library's earlier default, trained on noised
chunks at random k with k as an input and inverse-frequency class weights.

Action-value guide (``train_value_guide``): the same network trained on counterfactual branch
outcomes (``ppguide_jax.rollout.branch``): for a state's candidate chunk, the soft target is (success
rate, 1 - success rate, 0) over (SR, FR, IR), so log P(SR) is the log success probability and
every guidance form of ``steer`` and ``rerank`` applies unchanged.

References:
  Dhariwal & Nichol, Diffusion Models Beat GANs on Image Synthesis, 2021 (noise-aware
  classifiers for guidance).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ppguide_jax import settings
from ppguide_jax.mil.relabel import NUM_CLASSES

IMBALANCE_MODES = ("weighted", "balanced", "none")
CLASSIFIER_MODES = ("paper", "noise_aware")


def sinusoidal_embedding(k: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
  """Sinusoidal embedding of diffusion steps (Diffusion Policy's SinusoidalPosEmb).

  Args:
    k: (...,) step indices (int or float).
    dim: embedding size (even, >= 4).

  Returns:
    (..., dim) float32: [sin(k f_i), cos(k f_i)], f_i = max_period^(-i / (dim/2 - 1)).
  """
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / (half - 1))
  angles = jnp.asarray(k, jnp.float32)[..., None] * freqs
  return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


# The guide's network defaults, shared by the module, the run config's section and the training config.
HIDDEN_DIMS = (256, 256)
STEP_EMBED_DIM = 32  # the noise-aware classifier's step embedding; 0: no step input


class GuideClassifier(nn.Module):
  """MLP over concat(flatten(obs chunk), flatten(action chunk)[, step embedding]) -> 3 logits.

  Smooth activations (Mish) so that the input gradient used for guidance is smooth in x_k.

  Attributes:
    hidden_dims: MLP widths.
    step_embed_dim: size of the sinusoidal embedding of the diffusion step k; 0 means the
      network ignores k.
  """
  hidden_dims: Sequence[int] = HIDDEN_DIMS
  step_embed_dim: int = STEP_EMBED_DIM

  @nn.compact
  def __call__(self, obs: jax.Array, act: jax.Array, k: Optional[jax.Array] = None) -> jax.Array:
    """Class logits.

    Args:
      obs: (B, T_o, obs_dim) normalised observation chunks.
      act: (B, T_p, act_dim) (possibly noised) normalised action chunks.
      k: (B,) or scalar int diffusion step of ``act``; None means clean chunks (k = 0).

    Returns:
      (B, 3) logits in the order SR, FR, IR.
    """
    if obs.ndim != 3 or act.ndim != 3 or obs.shape[0] != act.shape[0]:
      raise ValueError(f"obs must be (B, T_o, obs_dim) and act (B, T_p, act_dim) with the same B, "
                       f"got obs {obs.shape}, act {act.shape}")
    batch = obs.shape[0]
    feats = [obs.reshape(batch, -1), act.reshape(batch, -1)]
    if self.step_embed_dim > 0:
      k = jnp.zeros((batch,), jnp.int32) if k is None else jnp.broadcast_to(k, (batch,))
      feats.append(sinusoidal_embedding(k, self.step_embed_dim))
    h = jnp.concatenate(feats, axis=-1)
    for i, width in enumerate(self.hidden_dims):
      h = jax.nn.mish(nn.Dense(width, name=f"hidden_{i}")(h))
    return nn.Dense(NUM_CLASSES, name="logits")(h)


@dataclasses.dataclass(frozen=True)
class ClassifierConfig:
  """The guide classifiers, one per z threshold, trained in one vmapped call; the run config's
  ``classifier`` section (``train_config()`` gives the library's GuideTrainConfig).

  Attributes:
    hidden_dims: MLP widths.
    num_steps: Adam steps.
    batch_size: instances per step.
    learning_rate: Adam step size (traced in ``train_guide_classifiers``).
    imbalance: "weighted", "balanced" or "none" (GuideTrainConfig).
    noise_actions: train on noised chunks x_k at random diffusion steps.
    mode: "paper": PPGuide's classifier (clean chunks, no step input, plain cross-entropy:
      imbalance and noise_actions are then ignored); "noise_aware": noised chunks with k as
      input, ``imbalance`` as set (this library's earlier default; a config without the field
      means it).
  """
  hidden_dims: tuple[int, ...] = HIDDEN_DIMS
  num_steps: int = 3000
  batch_size: int = 512
  learning_rate: float = 1e-3
  imbalance: str = "weighted"
  noise_actions: bool = True
  mode: str = settings.added("paper", as_before="noise_aware")

  def __post_init__(self):
    check = functools.partial(settings.check, owner=self)
    check(self.mode in CLASSIFIER_MODES, field="mode", msg=f"must be 'paper' or 'noise_aware', got {self.mode!r}")
    check(self.imbalance in IMBALANCE_MODES, field="imbalance",
          msg=f"must be one of {IMBALANCE_MODES}, got {self.imbalance!r}")
    settings.check_at_least_one(self, "num_steps", "batch_size")
    check(all(d >= 1 for d in self.hidden_dims), field="hidden_dims", msg=f"must be positive, got {self.hidden_dims}")
    check(self.learning_rate > 0, field="learning_rate", msg=f"must be > 0, got {self.learning_rate}")

  def train_config(self, **overrides) -> GuideTrainConfig:
    """The GuideTrainConfig of this section's mode; ``overrides`` replace hidden_dims, num_steps,
    batch_size, imbalance or noise_actions (the action-value guide's own widths and steps)."""
    kw = dict(hidden_dims=self.hidden_dims, num_steps=self.num_steps, batch_size=self.batch_size,
              imbalance=self.imbalance, noise_actions=self.noise_actions)
    kw.update(overrides)
    return classifier_mode_config(self.mode, hidden_dims=tuple(kw["hidden_dims"]), steps=kw["num_steps"],
                                  batch_size=kw["batch_size"], imbalance=kw["imbalance"],
                                  noise_actions=kw["noise_actions"])


@dataclasses.dataclass(frozen=True)
class GuideTrainConfig:
  """Static settings of the guide classifier and its training (defaults: ``ClassifierConfig``'s, the
  noise-aware mode's step embedding).

  Attributes:
    hidden_dims: MLP widths.
    step_embed_dim: step-embedding size (0 = no step input). Must be 0 when noise_actions is
      False: a classifier that only ever saw k = 0 has an untrained response to other k.
    steps: Adam steps.
    batch_size: instances per step (drawn with replacement).
    imbalance: "weighted" (default, inverse-frequency loss weights), "balanced" (class-balanced
      sampling) or "none".
    noise_actions: train on noised action chunks x_k (default True); needs alphas_cumprod.
  """
  hidden_dims: tuple[int, ...] = ClassifierConfig.hidden_dims
  step_embed_dim: int = STEP_EMBED_DIM
  steps: int = ClassifierConfig.num_steps
  batch_size: int = ClassifierConfig.batch_size
  imbalance: str = ClassifierConfig.imbalance
  noise_actions: bool = ClassifierConfig.noise_actions

  def model(self) -> GuideClassifier:
    return GuideClassifier(hidden_dims=tuple(self.hidden_dims), step_embed_dim=self.step_embed_dim)

  def validate(self) -> None:
    """Raises ValueError naming the field that is out of range."""
    if self.imbalance not in IMBALANCE_MODES:
      raise ValueError(f"GuideTrainConfig.imbalance must be one of {IMBALANCE_MODES}, got {self.imbalance!r}")
    if not isinstance(self.steps, (int, np.integer)) or self.steps < 1:
      raise ValueError(f"GuideTrainConfig.steps must be a positive integer, got {self.steps!r}")
    if not isinstance(self.batch_size, (int, np.integer)) or self.batch_size < 1:
      raise ValueError(f"GuideTrainConfig.batch_size must be a positive integer, got {self.batch_size!r}")
    if any(d < 1 for d in self.hidden_dims):
      raise ValueError(f"GuideTrainConfig.hidden_dims must be positive, got {self.hidden_dims}")
    if self.step_embed_dim != 0 and (self.step_embed_dim < 4 or self.step_embed_dim % 2):
      raise ValueError(f"GuideTrainConfig.step_embed_dim must be 0 or an even number >= 4, "
                       f"got {self.step_embed_dim}")
    if self.step_embed_dim and not self.noise_actions:
      raise ValueError("GuideTrainConfig.step_embed_dim must be 0 when noise_actions is False "
                       "(the step input would only ever see k = 0)")


def classifier_mode_config(mode: str, *, hidden_dims=ClassifierConfig.hidden_dims,
                           steps: int = ClassifierConfig.num_steps, batch_size: int = ClassifierConfig.batch_size, imbalance: str = ClassifierConfig.imbalance,
                           noise_actions: bool = ClassifierConfig.noise_actions) -> GuideTrainConfig:
  """The GuideTrainConfig of a classifier mode.

  "paper": clean chunks, no step input, plain cross-entropy (``imbalance`` and ``noise_actions``
  are ignored). "noise_aware": ``noise_actions`` and ``imbalance`` as given, a ``STEP_EMBED_DIM``-wide
  step embedding when ``noise_actions``. Defaults: ``ClassifierConfig``'s.
  """
  if mode not in CLASSIFIER_MODES:
    raise ValueError(f"classifier mode must be one of {CLASSIFIER_MODES}, got {mode!r}")
  if mode == "paper":
    return GuideTrainConfig(hidden_dims=tuple(hidden_dims), step_embed_dim=0, steps=steps, batch_size=batch_size,
                            imbalance="none", noise_actions=False)
  return GuideTrainConfig(hidden_dims=tuple(hidden_dims), step_embed_dim=STEP_EMBED_DIM if noise_actions else 0,
                          steps=steps, batch_size=batch_size, imbalance=imbalance, noise_actions=noise_actions)


def class_weights(labels: jax.Array) -> jax.Array:
  """Inverse-frequency class weights from valid labels (sklearn's "balanced" rule).

  Args:
    labels: (M,) int labels in {0, 1, 2}, -1 = ignore.

  Returns:
    (3,) float32 weights n_valid / (n_present n_c), n_present the number of classes that occur
    (so the weights average to 1 over the valid instances); 0 for an absent class.
  """
  counts = jnp.sum(labels[:, None] == jnp.arange(NUM_CLASSES), axis=0).astype(jnp.float32)
  total = jnp.sum(counts)
  present = jnp.maximum(jnp.sum(counts > 0), 1)
  return jnp.where(counts > 0, total / (present * jnp.maximum(counts, 1.0)), 0.0)


def _instance_sampler(labels: jax.Array, imbalance: str, batch_size: int):
  """draw(key) -> (batch_size,) row indices: uniform over valid rows, or class-balanced."""
  num = labels.shape[0]
  counts = jnp.sum(labels[:, None] == jnp.arange(NUM_CLASSES), axis=0)
  # Rows grouped by label (ignored rows first, then SR, FR, IR): a draw is a uniform integer
  # within a group, exact for any M (a float32 CDF over M rows would lose resolution).
  order = jnp.argsort(labels, stable=True)
  num_ignored = num - jnp.sum(counts)
  starts = num_ignored + jnp.concatenate([jnp.zeros((1,), counts.dtype), jnp.cumsum(counts)[:-1]])
  present = (counts > 0).astype(jnp.float32)

  def draw(key):
    key_class, key_row = jax.random.split(key)
    if imbalance == "balanced":
      cls = jax.random.choice(key_class, NUM_CLASSES, (batch_size,), p=present / jnp.sum(present))
      pos = starts[cls] + jax.random.randint(key_row, (batch_size,), 0, jnp.maximum(counts[cls], 1))
    else:
      pos = num_ignored + jax.random.randint(key_row, (batch_size,), 0, jnp.maximum(jnp.sum(counts), 1))
    return order[jnp.minimum(pos, num - 1)]

  return draw


def _train_one(key: jax.Array, labels: jax.Array, init_params: Any, obs: jax.Array,
               act: jax.Array, alphas_cumprod: jax.Array, learning_rate: jax.Array,
               weight_decay: jax.Array, cfg: GuideTrainConfig) -> tuple[Any, jax.Array]:
  model = cfg.model()
  if cfg.imbalance == "weighted":
    loss_w = class_weights(labels)
  else:
    loss_w = jnp.ones((NUM_CLASSES,), jnp.float32)
  draw = _instance_sampler(labels, cfg.imbalance, cfg.batch_size)
  tx = optax.adamw(learning_rate, weight_decay=weight_decay)

  def loss_fn(params, o, a, k, y):
    logits = model.apply(params, o, a, k)
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, jnp.maximum(y, 0))
    w = jnp.where(y >= 0, loss_w[jnp.maximum(y, 0)], 0.0)
    return jnp.sum(w * ce) / jnp.maximum(jnp.sum(w), 1e-12)

  def step(carry, _):
    params, opt_state, key = carry
    key, key_idx, key_k, key_eps = jax.random.split(key, 4)
    idx = draw(key_idx)
    o, a, y = obs[idx], act[idx], labels[idx]
    if cfg.noise_actions:
      k = jax.random.randint(key_k, (cfg.batch_size,), 0, alphas_cumprod.shape[0])
      abar = alphas_cumprod[k][:, None, None]
      a = jnp.sqrt(abar) * a + jnp.sqrt(1.0 - abar) * jax.random.normal(key_eps, a.shape)
    else:
      k = jnp.zeros((cfg.batch_size,), jnp.int32)
    loss, grads = jax.value_and_grad(loss_fn)(params, o, a, k, y)
    updates, opt_state = tx.update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state, key), loss

  carry = (init_params, tx.init(init_params), key)
  (params, _, _), losses = jax.lax.scan(step, carry, None, length=cfg.steps)
  return params, losses


@functools.partial(jax.jit, static_argnames=("cfg",))
def _train_all(key, obs, act, labels, alphas_cumprod, learning_rate, weight_decay, cfg):
  key_init, key_train = jax.random.split(key)
  # One shared initialisation: differences across the z grid then come from the labels only.
  init_params = cfg.model().init(key_init, obs[:1], act[:1], jnp.zeros((1,), jnp.int32))
  keys = jax.random.split(key_train, labels.shape[0])
  train = functools.partial(_train_one, init_params=init_params, obs=obs, act=act,
                            alphas_cumprod=alphas_cumprod, learning_rate=learning_rate,
                            weight_decay=weight_decay, cfg=cfg)
  return jax.vmap(train)(keys, labels)


def train_guide_classifiers(key: jax.Array, obs: jax.Array, act: jax.Array, labels: jax.Array,
                            cfg: GuideTrainConfig = GuideTrainConfig(), *,
                            alphas_cumprod: Optional[jax.Array] = None,
                            learning_rate: float | jax.Array = 1e-3,
                            weight_decay: float | jax.Array = 0.0) -> tuple[Any, jax.Array]:
  """Trains one guide classifier per label set, all in one jitted, vmapped call.

  Args:
    key: PRNG key.
    obs: (M, T_o, obs_dim) normalised observation chunks (e.g. ``flatten_instances(bags)``).
    act: (M, T_p, act_dim) clean normalised action chunks.
    labels: (N_z, M) int labels SR=0 / FR=1 / IR=2, -1 = ignore (padding), e.g.
      ``relabel(...).reshape(N_z, -1)``.
    cfg: static GuideTrainConfig.
    alphas_cumprod: (K,) alpha-bar of the policy's noise schedule; required when
      ``cfg.noise_actions``.
    learning_rate: AdamW step size; may be traced.
    weight_decay: AdamW decoupled weight decay; may be traced.

  Returns:
    params: parameters of ``cfg.model()`` with a leading (N_z,) axis on every leaf (all
      classifiers share the same initialisation).
    losses: (N_z, cfg.steps) training loss per step.

  Raises:
    ValueError: bad shapes, labels outside {-1, 0, 1, 2}, a label set without any valid
      label, NaN in the inputs, a missing alphas_cumprod, or a non-positive learning rate.
  """
  cfg.validate()
  obs, act, labels = jnp.asarray(obs), jnp.asarray(act), jnp.asarray(labels)
  if obs.ndim != 3:
    raise ValueError(f"obs must be (M, T_o, obs_dim), got shape {obs.shape}")
  if act.ndim != 3 or act.shape[0] != obs.shape[0]:
    raise ValueError(f"act must be (M, T_p, act_dim) with M = {obs.shape[0]}, got shape {act.shape}")
  if labels.ndim != 2 or labels.shape[1] != obs.shape[0]:
    raise ValueError(f"labels must be (N_z, M) with M = {obs.shape[0]}, got shape {labels.shape}")
  if not jnp.issubdtype(labels.dtype, jnp.integer):
    raise ValueError(f"labels must be integers, got dtype {labels.dtype}")
  if cfg.noise_actions:
    if alphas_cumprod is None:
      raise ValueError("alphas_cumprod is required when GuideTrainConfig.noise_actions is True")
    alphas_cumprod = jnp.asarray(alphas_cumprod, jnp.float32)
    if alphas_cumprod.ndim != 1 or alphas_cumprod.shape[0] < 1:
      raise ValueError(f"alphas_cumprod must be (K,), got shape {alphas_cumprod.shape}")
  else:
    alphas_cumprod = jnp.ones((1,), jnp.float32)
  concrete = not any(isinstance(x, jax.core.Tracer) for x in (obs, act, labels, alphas_cumprod))
  if concrete:
    # Reductions on the device; only scalars and small vectors cross to the host.
    if not bool(jnp.all((labels >= -1) & (labels < NUM_CLASSES))):
      bad = np.unique(np.asarray(labels[(labels < -1) | (labels >= NUM_CLASSES)]))
      raise ValueError(f"labels must be in {{-1, 0, 1, 2}}, found values {bad.tolist()}")
    empty = np.flatnonzero(~np.asarray(jnp.any(labels >= 0, axis=1)))
    if empty.size:
      raise ValueError(f"labels has label sets without any valid label (rows {empty.tolist()})")
    # Rows ignored by every label set (padding) are never drawn, so only used rows must be finite.
    used = jnp.any(labels >= 0, axis=0)
    for name, x in (("obs", obs), ("act", act)):
      if not bool(jnp.all(jnp.isfinite(x) | ~used[:, None, None])):
        raise ValueError(f"{name} has NaN or inf values in instances with a valid label")
    if not bool(jnp.all((alphas_cumprod > 0) & (alphas_cumprod <= 1))):
      raise ValueError("alphas_cumprod must lie in (0, 1] (and be finite)")
  if not isinstance(learning_rate, jax.core.Tracer):
    lr = np.asarray(learning_rate)
    if lr.ndim != 0 or not np.isfinite(lr) or lr <= 0:
      raise ValueError(f"learning_rate must be a positive finite scalar, got {learning_rate!r}")
  return _train_all(key, obs, act, labels.astype(jnp.int32), alphas_cumprod,
                    jnp.asarray(learning_rate, jnp.float32), jnp.asarray(weight_decay, jnp.float32),
                    cfg=cfg)


def _soft_ce(model, params, obs, act, targets):
  """Mean soft cross-entropy of the value guide on clean chunks (k = 0)."""
  logits = model.apply(params, obs, act, jnp.zeros((obs.shape[0],), jnp.int32))
  return jnp.mean(optax.softmax_cross_entropy(logits, targets))


def _value_targets(success_rate):
  return jnp.stack([success_rate, 1.0 - success_rate, jnp.zeros_like(success_rate)], axis=-1)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _train_value(key, obs, act, success_rate, alphas_cumprod, learning_rate, weight_decay, val, cfg):
  model = cfg.model()
  key_init, key = jax.random.split(key)
  params = model.init(key_init, obs[:1], act[:1], jnp.zeros((1,), jnp.int32))
  targets = _value_targets(success_rate)
  val_targets = None if val is None else _value_targets(val[2])
  tx = optax.adamw(learning_rate, weight_decay=weight_decay)
  batch = min(cfg.batch_size, obs.shape[0])

  def step(carry, _):
    params, opt_state, key = carry
    key, key_idx, key_k, key_eps = jax.random.split(key, 4)
    idx = jax.random.randint(key_idx, (batch,), 0, obs.shape[0])
    o, a, y = obs[idx], act[idx], targets[idx]
    if cfg.noise_actions:
      k = jax.random.randint(key_k, (batch,), 0, alphas_cumprod.shape[0])
      abar = alphas_cumprod[k][:, None, None]
      a = jnp.sqrt(abar) * a + jnp.sqrt(1.0 - abar) * jax.random.normal(key_eps, a.shape)
    else:
      k = jnp.zeros((batch,), jnp.int32)
    loss, grads = jax.value_and_grad(
        lambda p: jnp.mean(optax.softmax_cross_entropy(model.apply(p, o, a, k), y)))(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    held_out = jnp.float32(jnp.nan) if val is None else _soft_ce(model, params, val[0], val[1], val_targets)
    return (params, opt_state, key), (loss, held_out)

  (params, _, _), (losses, val_losses) = jax.lax.scan(step, (params, tx.init(params), key), None, length=cfg.steps)
  return params, losses, val_losses


def train_value_guide(key: jax.Array, obs: jax.Array, act: jax.Array, success_rate: jax.Array,
                      cfg: GuideTrainConfig = GuideTrainConfig(), *, alphas_cumprod: Optional[jax.Array] = None,
                      learning_rate: float = 1e-3, weight_decay: float = 1e-4,
                      val: Optional[tuple] = None) -> tuple[Any, jax.Array]:
  """Trains an action-value guide on branch outcomes: P(success | obs, action chunk).

  Args:
    key: PRNG key.
    obs: (M, T_o, obs_dim) normalised observation chunks of the branch states (one row per
      (state, candidate)).
    act: (M, T_p, act_dim) the candidate chunks (normalised, clean).
    success_rate: (M,) float in [0, 1], each candidate's success over its continuations.
    cfg: the GuideTrainConfig (architecture, steps, batch, noise augmentation); ``imbalance``
      is not used.
    alphas_cumprod: (K,), required when ``cfg.noise_actions``.
    learning_rate, weight_decay: AdamW.
    val: optional held-out rows (obs (V, T_o, obs_dim), act (V, T_p, act_dim), success_rate (V,)).

  Returns:
    params: one classifier's parameters (no leading axis); log_softmax of its logits gives
      log P(success) in the SR slot and log P(failure) in the FR slot.
    losses: (cfg.steps,) soft cross-entropy per step; with ``val``, a pair (train losses,
      held-out losses (cfg.steps,): soft cross-entropy on the clean held-out chunks after each step).
  """
  cfg.validate()
  obs, act, success_rate = jnp.asarray(obs), jnp.asarray(act), jnp.asarray(success_rate, jnp.float32)
  m = obs.shape[0]
  if obs.ndim != 3 or act.ndim != 3 or act.shape[0] != m or success_rate.shape != (m,):
    raise ValueError(f"obs (M, T_o, obs_dim), act (M, T_p, act_dim) and success_rate (M,) must share M, got "
                     f"{obs.shape}, {act.shape}, {success_rate.shape}")
  if m == 0:
    raise ValueError("train_value_guide: no training rows")
  if not (bool(jnp.all(jnp.isfinite(obs))) and bool(jnp.all(jnp.isfinite(act)))):
    raise ValueError("train_value_guide: obs or act has NaN or inf values")
  if not bool(jnp.all((success_rate >= 0) & (success_rate <= 1))):
    raise ValueError("train_value_guide: success_rate must lie in [0, 1]")
  if cfg.noise_actions:
    if alphas_cumprod is None:
      raise ValueError("alphas_cumprod is required when GuideTrainConfig.noise_actions is True")
    alphas_cumprod = jnp.asarray(alphas_cumprod, jnp.float32)
  else:
    alphas_cumprod = jnp.ones((1,), jnp.float32)
  if val is not None:
    val = tuple(jnp.asarray(v, jnp.float32) for v in val)
  params, losses, val_losses = _train_value(key, obs, act, success_rate, alphas_cumprod,
                                            jnp.asarray(learning_rate, jnp.float32),
                                            jnp.asarray(weight_decay, jnp.float32), val, cfg=cfg)
  return params, (losses if val is None else (losses, val_losses))
