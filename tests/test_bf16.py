"""bfloat16 inference (PolicyConfig.inference_dtype): bf16 matmuls and activations, float32 where it matters.

Checked here: the U-Net's dots run on bf16 operands while GroupNorm's reductions, the sampler's
update and the returned eps are float32; the bf16 sampler's chunks stay close to float32's from
the same noise (max abs difference printed); the parameters are not touched; training (the loss
and its gradient) is exactly the float32 computation whatever the inference dtype.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import config as config_lib
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams, cast_net_params, fit_normalizer
from ppguide_jax.diffusion import sampler as sampler_lib
from ppguide_jax.diffusion.train import diffusion_loss

from helpers.random_policy import net_init

# bf16 chunk - float32 chunk from the same noise, accepted (normalised actions live in [-1, 1]).
# Measured on CPU while writing this (random weights, 16 chunks of 8 x 3): DDPM 10 steps max abs
# 0.051, rms 0.0048 (DDIM 5: 0.083, 0.012), against a chunk rms of 0.82-0.85; -s prints them.
CHUNK_MAX_ABS, CHUNK_RMS = 0.15, 0.02


def make(dtype, **kw):
  cfg = PolicyConfig(obs_dim=5, act_dim=3, pred_horizon=8, action_horizon=4, down_dims=(16, 32),
                     diffusion_step_embed_dim=16, num_train_steps=10, inference_dtype=dtype, **kw)
  return DiffusionPolicy(cfg)


@pytest.fixture(scope="module")
def setup():
  f32, bf16 = make("float32"), make("bfloat16")
  rng = np.random.default_rng(0)
  norm = fit_normalizer(rng.normal(size=(64, 5)), rng.uniform(-1, 1, size=(64, 3)))
  # Jitted here and below: run eagerly (op by op), this file took 124 s on 2 CPU cores, jitted 84 s.
  params = PolicyParams(net=net_init(f32)(jax.random.key(0)), normalizer=norm)
  cond = jax.random.normal(jax.random.key(1), (16, f32.config.cond_dim))
  return f32, bf16, params, cond


def _eqns(jaxpr):
  """Every equation of a jaxpr, nested ones (pjit, scan, cond, custom_jvp) included."""
  from jax.extend.core import ClosedJaxpr, Jaxpr
  for eqn in jaxpr.eqns:
    yield eqn
    for v in eqn.params.values():
      for j in (v if isinstance(v, (list, tuple)) else [v]):
        if isinstance(j, ClosedJaxpr):
          yield from _eqns(j.jaxpr)
        elif isinstance(j, Jaxpr):
          yield from _eqns(j)


def test_bf16_network_dtypes(setup):
  """Dots on bf16 operands; every reduction (GroupNorm's mean and variance) on float32; eps float32."""
  _, bf16, params, cond = setup
  c = bf16.config
  x = jnp.zeros((4, c.pred_horizon, c.act_dim))
  t = jnp.zeros((4,), jnp.int32)
  net_params = bf16.inference_params(params.net)
  jaxpr = jax.make_jaxpr(bf16.inference_network.apply)(net_params, x, t, cond[:4])
  eqns = list(_eqns(jaxpr.jaxpr))
  dots = [e for e in eqns if e.primitive.name == "dot_general"]
  reductions = [e for e in eqns if e.primitive.name in ("reduce_sum", "reduce_max")]
  assert dots and all(v.aval.dtype == jnp.bfloat16 for e in dots for v in e.invars)
  assert reductions and all(v.aval.dtype == jnp.float32 for e in reductions for v in e.invars)
  assert jaxpr.out_avals[0].dtype == jnp.float32
  # The module casts float32 parameters itself: pre-casting (once per sampler call) is only faster.
  apply16 = jax.jit(bf16.inference_network.apply)
  np.testing.assert_array_equal(np.asarray(apply16(net_params, x, t, cond[:4])),
                                np.asarray(apply16(params.net, x, t, cond[:4])))
  # The float32 network has no bf16 anywhere.
  jaxpr32 = jax.make_jaxpr(bf16.network.apply)(params.net, x, t, cond[:4])
  assert all(v.aval.dtype != jnp.bfloat16 for e in _eqns(jaxpr32.jaxpr) for v in e.outvars)


def test_inference_params_cast_and_originals_untouched(setup):
  _, bf16, params, _ = setup
  before = jax.tree.map(np.asarray, params.net)
  cast = bf16.inference_params(params.net)
  flat = jax.tree_util.tree_flatten_with_path(cast)[0]
  for path, leaf in flat:
    in_norm = "GroupNorm" in jax.tree_util.keystr(path)
    assert leaf.dtype == (jnp.float32 if in_norm else jnp.bfloat16), jax.tree_util.keystr(path)
  assert any("GroupNorm" in jax.tree_util.keystr(p) for p, _ in flat)
  # The caller's parameters keep their dtype and values; float32 inference is the identity.
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, b), before, jax.tree.map(np.asarray, params.net))
  assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params.net))
  assert cast_net_params(params.net, jnp.float32) is params.net


@pytest.mark.slow  # ~33 s on 2 cores; the bf16 dtypes and float32 training are checked in the default run
def test_bf16_sampler_close_to_float32(setup):
  """Same params, cond and key: float32 output, close to the float32 sampler's (DDPM and DDIM)."""
  f32, bf16, params, cond = setup
  key = jax.random.key(2)
  for kw in (dict(), dict(sampler="ddim", num_inference_steps=5)):
    p32 = DiffusionPolicy(dataclasses.replace(f32.config, **kw))
    p16 = DiffusionPolicy(dataclasses.replace(bf16.config, **kw))
    a = np.asarray(jax.jit(p32.sample_chunk)(params, cond, key))
    b = jax.jit(p16.sample_chunk)(params, cond, key)
    assert b.dtype == jnp.float32 and b.shape == a.shape
    diff = float(np.max(np.abs(np.asarray(b) - a)))
    rms = float(np.sqrt(np.mean((np.asarray(b) - a) ** 2)))
    print(f"bf16 vs float32 sampled chunks ({kw or 'ddpm 10'}): max abs diff {diff:.4f}, rms {rms:.4f}, "
          f"chunk rms {float(np.sqrt(np.mean(a ** 2))):.3f}")
    assert 0 < diff < CHUNK_MAX_ABS and rms < CHUNK_RMS
  # The float32 option is the float32 computation, bitwise: the library sampler driven by the
  # training network (``eps``, no inference cast) gives the same chunk as ``sample_chunk``.
  c = f32.config
  plain = jax.jit(lambda net, cond, key: sampler_lib.sample(
      lambda p, x, t, o: f32.eps(p, x, t, o), net, cond, key, f32.schedule,
      action_shape=(c.pred_horizon, c.act_dim), method=c.sampler, num_inference_steps=c.num_inference_steps))
  np.testing.assert_array_equal(np.asarray(plain(params.net, cond, key)),
                                np.asarray(jax.jit(f32.sample_chunk)(params, cond, key)))


def test_training_is_float32_whatever_the_inference_dtype(setup):
  f32, bf16, params, cond = setup
  c = f32.config
  actions = jax.random.uniform(jax.random.key(3), (16, c.pred_horizon, c.act_dim), minval=-1, maxval=1)
  key = jax.random.key(4)
  loss = lambda pol: jax.jit(jax.value_and_grad(
      lambda p: diffusion_loss(pol, p, pol.schedule, cond, actions, key)))(params.net)
  (l32, g32), (l16, g16) = loss(f32), loss(bf16)
  assert float(l32) == float(l16)
  jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), g32, g16)
  jaxpr = jax.make_jaxpr(lambda p: diffusion_loss(bf16, p, bf16.schedule, cond, actions, key))(params.net)
  assert all(v.aval.dtype != jnp.bfloat16 for e in _eqns(jaxpr.jaxpr) for v in e.outvars)


def test_inference_dtype_validated():
  with pytest.raises(ValueError, match="inference_dtype"):
    make("float16")
  cfg = config_lib.base_config("square", "ci")
  assert cfg.policy.inference_dtype == "float32"
  config_lib.validate_config(cfg)
  cfg.policy.inference_dtype = "bfloat16"
  config_lib.validate_config(cfg)
  cfg.policy.inference_dtype = "half"
  with pytest.raises(ValueError, match="policy.inference_dtype"):
    config_lib.validate_config(cfg)
