"""The U-Net's forward pass against an independent numpy implementation of the reference network.

The numpy code below follows the layer definitions of Diffusion Policy's ConditionalUnet1D
(PyTorch semantics, channels-first thinking written out channels-last): nn.Conv1d as the direct
sum y[t] = b + sum_j x[t * stride + j - pad] W[j], nn.ConvTranspose1d(4, stride 2, padding 1) as
the scatter out[t * 2 + j - 1] += x[t] W[j], GroupNorm over contiguous channel groups with the
biased variance, Mish, the sinusoidal step embedding, FiLM as scale * out + bias with the scale
first. It shares nothing with the flax code but the parameter values (read by module name), so
a wrong padding, kernel flip, FiLM order, group layout or skip order shows as a mismatch.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.diffusion.unet import ConditionalUnet1D

from helpers.unet_params import random_params


def mish(x):
  return x * np.tanh(np.log1p(np.exp(x)))


def linear(p, x):
  return x @ np.asarray(p["kernel"], np.float64) + np.asarray(p["bias"], np.float64)


def conv1d(p, x, stride=1, pad=None):
  """x (B, T, C_in), kernel (k, C_in, C_out): nn.Conv1d by its definition."""
  w, b = np.asarray(p["kernel"], np.float64), np.asarray(p["bias"], np.float64)
  k = w.shape[0]
  pad = k // 2 if pad is None else pad
  bsz, t, _ = x.shape
  t_out = (t + 2 * pad - k) // stride + 1
  y = np.tile(b, (bsz, t_out, 1))
  for to in range(t_out):
    for j in range(k):
      ti = to * stride + j - pad
      if 0 <= ti < t:
        y[:, to] += x[:, ti] @ w[j]
  return y


def conv_transpose1d(p, x):
  """nn.ConvTranspose1d(C, C, 4, stride=2, padding=1) by its definition: each input step scatters."""
  w, b = np.asarray(p["kernel"], np.float64), np.asarray(p["bias"], np.float64)
  bsz, t, _ = x.shape
  full = np.zeros((bsz, 2 * t + 2, w.shape[2]))
  for ti in range(t):
    for j in range(4):
      full[:, ti * 2 + j] += x[:, ti] @ w[j]
  return full[:, 1:2 * t + 1] + b  # padding 1 crops one step at each end


def group_norm(p, x, groups, eps=1e-5):
  bsz, t, c = x.shape
  g = x.reshape(bsz, t, groups, c // groups)
  mean = g.mean(axis=(1, 3), keepdims=True)
  var = ((g - mean) ** 2).mean(axis=(1, 3), keepdims=True)
  y = ((g - mean) / np.sqrt(var + eps)).reshape(bsz, t, c)
  return y * np.asarray(p["scale"], np.float64) + np.asarray(p["bias"], np.float64)


def conv_block(p, x, groups):
  return mish(group_norm(p["GroupNorm_0"], conv1d(p["Conv1D_0"], x), groups))


def res_block(p, x, cond, groups):
  out = conv_block(p["Conv1dBlock_0"], x, groups)
  c = out.shape[-1]
  embed = linear(p["Dense_0"], mish(cond))[:, None, :]
  out = embed[..., :c] * out + embed[..., c:]  # FiLM: scale, then bias
  out = conv_block(p["Conv1dBlock_1"], out, groups)
  skip = conv1d(p["Conv1D_0"], x, pad=0) if "Conv1D_0" in p else x
  return out + skip


def step_embedding(t, dim):
  half = dim // 2
  freqs = np.exp(np.arange(half) * -(math.log(10000.0) / (half - 1)))
  args = np.asarray(t, np.float64)[:, None] * freqs[None]
  return np.concatenate([np.sin(args), np.cos(args)], -1)


def reference_unet(params, x, t, global_cond, down_dims, dsed, groups):
  p = params["params"]
  g = linear(p["Dense_1"], mish(linear(p["Dense_0"], step_embedding(t, dsed))))
  cond = np.concatenate([g, global_cond], -1)
  blocks = iter(f"ConditionalResidualBlock1D_{i}" for i in range(100))
  convs = iter(f"Conv1D_{i}" for i in range(100))
  skips = []
  for i, _ in enumerate(down_dims):
    x = res_block(p[next(blocks)], x, cond, groups)
    x = res_block(p[next(blocks)], x, cond, groups)
    skips.append(x)
    if i < len(down_dims) - 1:
      x = conv1d(p[next(convs)], x, stride=2, pad=1)
  for _ in range(2):
    x = res_block(p[next(blocks)], x, cond, groups)
  for i in range(len(down_dims) - 1):
    x = np.concatenate([x, skips.pop()], -1)
    x = res_block(p[next(blocks)], x, cond, groups)
    x = res_block(p[next(blocks)], x, cond, groups)
    x = conv_transpose1d(p[f"Upsample1d_{i}"], x)
  x = conv_block(p["Conv1dBlock_0"], x, groups)
  return conv1d(p[next(convs)], x, pad=0)


@pytest.mark.parametrize("conv_impl", ["im2col", "xla"])
def test_unet_matches_the_reference_layers(conv_impl):
  down_dims, dsed, groups, act = (8, 16), 8, 4, 3
  net = ConditionalUnet1D(input_dim=act, down_dims=down_dims, diffusion_step_embed_dim=dsed, kernel_size=3,
                          n_groups=groups, conv_impl=conv_impl)
  rng = np.random.default_rng(0)
  x = rng.standard_normal((2, 8, act)).astype(np.float32)
  cond = rng.standard_normal((2, 5)).astype(np.float32)
  t = np.array([3, 71])
  params = random_params(net, x, t, cond, seed=1)
  got = np.asarray(jax.jit(net.apply)(params, x, t, cond), np.float64)  # eager im2col: 30 s of small compiles
  want = reference_unet(jax.tree.map(np.asarray, params), np.asarray(x, np.float64), np.asarray(t),
                        np.asarray(cond, np.float64), down_dims, dsed, groups)
  assert got.shape == want.shape == (2, 8, act)
  np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
  assert np.abs(want).max() > 0.1  # not a trivially small output


def test_reference_sees_a_swapped_film():
  """The comparison can fail: the reference with FiLM's scale and bias swapped differs."""
  global res_block
  down_dims, dsed, groups, act = (8, 16), 8, 4, 3
  net = ConditionalUnet1D(input_dim=act, down_dims=down_dims, diffusion_step_embed_dim=dsed, kernel_size=3,
                          n_groups=groups)
  x, cond, t = jnp.ones((1, 8, act)) * 0.5, jnp.linspace(-1, 1, 5)[None], jnp.array([10])
  params = random_params(net, x, t, cond, seed=2)
  original = res_block

  def swapped(p, x, cond, groups):
    out = conv_block(p["Conv1dBlock_0"], x, groups)
    c = out.shape[-1]
    embed = linear(p["Dense_0"], mish(cond))[:, None, :]
    out = embed[..., c:] * out + embed[..., :c]
    out = conv_block(p["Conv1dBlock_1"], out, groups)
    return out + (conv1d(p["Conv1D_0"], x, pad=0) if "Conv1D_0" in p else x)

  try:
    res_block = swapped
    bad = reference_unet(params, np.asarray(x, np.float64), np.asarray(t), np.asarray(cond, np.float64),
                         down_dims, dsed, groups)
  finally:
    res_block = original
  got = np.asarray(jax.jit(net.apply)(params, x, t, cond), np.float64)
  assert np.abs(got - bad).max() > 1e-2
