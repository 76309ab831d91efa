"""Controls for guidance: a step of the same size in a random direction.

Two forms: ``make_random_direction`` (a fresh direction at every denoising step, the guide's
per-step RMS) and ``make_call_random_direction`` (one direction held over a policy call's steps,
which the evaluation scales per cell until its measured chunk shift equals the guide's).

A guide helps only if its direction carries information that a step of the same size in a random
direction does not. ``make_random_direction`` wraps any guidance function: at every guided step it
computes the guide's own correction delta_eps, then returns a fresh Gaussian direction scaled to the
same per-sample RMS. The size schedule (which steps, how large) is the guide's exactly; only the
direction is replaced.

The direction's key is ``fold_in(fold_in(key, k), hash(x_k))`` per sample: fresh at every
denoising step, every policy call and every episode (x_k carries the episode's own sampling
noise), deterministic in the key and the inputs (same seeds, same numbers), and independent of the
classifier (it never reads the gradient's direction).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ppguide_jax.guidance.steer import GuidanceFn

_RMS_EPS = 1e-12


def _bits_hash(x: jax.Array) -> jax.Array:
  """A uint32 hash of one sample's float32 bits (an FNV-style fold: order matters)."""
  bits = jax.lax.bitcast_convert_type(x.astype(jnp.float32).reshape(-1), jnp.uint32)

  def body(h, b):
    return (h ^ b) * jnp.uint32(16777619), None

  h, _ = jax.lax.scan(body, jnp.uint32(2166136261), bits)
  return h


def rms(x: jax.Array) -> jax.Array:
  """(B,) per-sample RMS of x (B, ...)."""
  return jnp.sqrt(jnp.mean(jnp.square(x).reshape(x.shape[0], -1), axis=1))


def _random_like(delta: jax.Array, keys: jax.Array) -> jax.Array:
  """A Gaussian direction per sample (one key each) scaled to ``delta``'s per-sample RMS."""
  noise = jax.vmap(lambda kk: jax.random.normal(kk, delta.shape[1:], jnp.float32))(keys)
  scale = rms(delta) / jnp.maximum(rms(noise), _RMS_EPS)
  return (noise * scale[:, None, None]).astype(delta.dtype)


def make_random_direction(guidance: GuidanceFn, key: jax.Array) -> GuidanceFn:
  """The random-direction control of ``guidance``: same per-sample RMS, a random direction.

  Args:
    guidance: ``guidance(cond (B, cond_dim), x_k (B, T_p, act_dim), k) -> delta_eps (B, T_p, act_dim)``
      (e.g. from ``make_guidance``).
    key: PRNG key of the control's directions.

  Returns:
    ``control(cond, x_k, k) -> delta_eps'`` with rms(delta_eps'[b]) == rms(delta_eps[b]) for every
    sample b and a direction drawn from N(0, I), independent of the guide's.
  """
  def control(cond: jax.Array, x_k: jax.Array, k: jax.Array) -> jax.Array:
    delta = guidance(cond, x_k, k)
    key_k = jax.random.fold_in(key, jnp.asarray(k, jnp.uint32))
    return _random_like(delta, jax.vmap(lambda x: jax.random.fold_in(key_k, _bits_hash(x)))(x_k))

  return control


def make_call_random_direction(guidance: GuidanceFn, key: jax.Array) -> GuidanceFn:
  """A random control held over a policy call: one direction for all of a call's denoising steps.

  ``make_random_direction`` draws a fresh direction at every step, and independent directions
  partly cancel over a call's steps, so at the same per-step RMS it moves the sampled chunk less
  than a guide whose direction persists. Here the direction's key is ``fold_in(key, hash(cond))``
  per sample: the same at every denoising step of a call (the condition is the call's), fresh for
  every call and episode (their observations differ), deterministic in the key and the inputs. Each
  step's size is the guide's own per-sample RMS (times the cell's strength, as the guide's). Scaled
  per cell (``evaluate.shift.match_scale``), its measured chunk shift can equal the guide's.

  Args / Returns: as ``make_random_direction``.
  """
  def control(cond: jax.Array, x_k: jax.Array, k: jax.Array) -> jax.Array:
    delta = guidance(cond, x_k, k)
    return _random_like(delta, jax.vmap(lambda c: jax.random.fold_in(key, _bits_hash(c)))(cond))

  return control
