"""ConditionalUnet1D (Chi et al., Diffusion Policy), layer for layer, in flax linen.

Layout is channels-last: inputs are (B, T, C) where the reference is (B, C, T). Parameter
counts match the reference exactly (65,878,279 for obs_dim 23, action_dim 7, T_o 2).

The 1-D convolutions are written as im2col + one ``einsum`` (stack the k shifted slices, contract
over (k, C_in)): XLA's CPU convolution is ~170x slower than this for the 1024-channel layers
(docs/architecture.md, measured), and on the GPU the einsum is a plain batched matmul. ``conv_impl="xla"``
selects ``lax.conv_general_dilated`` instead (same parameters), for comparison in benchmarks.

Mixed precision (``dtype``, the computation dtype; parameters are always stored in float32):
with ``dtype=jnp.bfloat16`` every dense and convolution layer casts its input, kernel and bias to
bf16 (matmuls and activations in bf16), GroupNorm computes its statistics and the normalisation
in float32 and returns bf16, and the predicted epsilon is returned in float32. ``float32`` (the
default, and what training uses) computes exactly as before the option existed.

Reference: Chi et al., Diffusion Policy: Visuomotor Policy Learning via Action Diffusion, 2023
(real-stanford/diffusion_policy, ``model/diffusion/conditional_unet1d.py``).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

CONV_IMPLS = ("im2col", "xla")
# Computation dtypes of the U-Net at inference, by config name.
COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def _cast(dtype, *xs):
  return tuple(jnp.asarray(x, dtype) for x in xs)


def mish(x: jax.Array) -> jax.Array:
  return x * jnp.tanh(jax.nn.softplus(x))


def _torch_uniform(fan_in: int):
  """PyTorch's default Conv/Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
  bound = 1.0 / math.sqrt(fan_in)
  return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)


class Dense(nn.Module):
  """nn.Linear with PyTorch's default initialisation."""
  features: int
  dtype: Any = jnp.float32  # computation dtype (parameters stay float32)

  @nn.compact
  def __call__(self, x):
    fan_in = x.shape[-1]
    kernel = self.param("kernel", _torch_uniform(fan_in), (fan_in, self.features))
    bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
    x, kernel, bias = _cast(self.dtype, x, kernel, bias)
    return x @ kernel + bias


def _im2col(x: jax.Array, kernel_size: int, stride: int, pad: int) -> jax.Array:
  """(B, T, C) -> (B, T_out, k, C): the k shifted (strided) slices of the zero-padded input."""
  t = x.shape[1]
  xp = jnp.pad(x, ((0, 0), (pad, pad), (0, 0)))
  t_out = (t + 2 * pad - kernel_size) // stride + 1
  cols = [xp[:, j: j + stride * (t_out - 1) + 1: stride] for j in range(kernel_size)]
  return jnp.stack(cols, axis=2)


class Conv1D(nn.Module):
  """1-D convolution, channels-last, "same"-style padding as nn.Conv1d(padding=pad).

  Kernel is (k, C_in, C_out); input (B, T, C_in) -> (B, T_out, C_out).
  """
  features: int
  kernel_size: int
  stride: int = 1
  padding: int | None = None  # None: kernel_size // 2
  impl: str = "im2col"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    c_in = x.shape[-1]
    fan_in = c_in * self.kernel_size
    kernel = self.param("kernel", _torch_uniform(fan_in), (self.kernel_size, c_in, self.features))
    bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
    x, kernel, bias = _cast(self.dtype, x, kernel, bias)
    pad = self.kernel_size // 2 if self.padding is None else self.padding
    if self.impl == "xla":
      y = jax.lax.conv_general_dilated(x, kernel, (self.stride,), [(pad, pad)],
                                       dimension_numbers=("NWC", "WIO", "NWC"))
    elif self.kernel_size == 1 and self.stride == 1 and pad == 0:
      y = x @ kernel[0]
    else:
      y = jnp.einsum("btkc,kcd->btd", _im2col(x, self.kernel_size, self.stride, pad), kernel)
    return y + bias


class Upsample1d(nn.Module):
  """nn.ConvTranspose1d(dim, dim, 4, stride 2, padding 1): (B, T, C) -> (B, 2T, C).

  Out[2m] = x[m] W1 + x[m-1] W3 and out[2m+1] = x[m+1] W0 + x[m] W2 (zero outside [0, T)),
  computed as two im2col products and interleaved. Kernel (4, C_in, C_out).
  """
  features: int
  impl: str = "im2col"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    b, t, c_in = x.shape
    # PyTorch computes ConvTranspose's fan_in from weight.size(1) * k = C_out * k.
    fan_in = self.features * 4
    kernel = self.param("kernel", _torch_uniform(fan_in), (4, c_in, self.features))
    bias = self.param("bias", _torch_uniform(fan_in), (self.features,))
    x, kernel, bias = _cast(self.dtype, x, kernel, bias)
    if self.impl == "xla":
      # Transposed conv = dilate the input by 2 and correlate with the flipped kernel, pad k-1-p.
      y = jax.lax.conv_general_dilated(x, kernel[::-1], (1,), [(2, 2)], lhs_dilation=(2,),
                                       dimension_numbers=("NWC", "WIO", "NWC"))
      return y + bias
    xp = jnp.pad(x, ((0, 0), (1, 1), (0, 0)))  # xp[i] = x[i-1]
    prev, cur, nxt = xp[:, :-2], xp[:, 1:-1], xp[:, 2:]
    even = jnp.einsum("btkc,kcd->btd", jnp.stack([cur, prev], 2), kernel[jnp.array([1, 3])])
    odd = jnp.einsum("btkc,kcd->btd", jnp.stack([nxt, cur], 2), kernel[jnp.array([0, 2])])
    y = jnp.stack([even, odd], axis=2).reshape(b, 2 * t, self.features)
    return y + bias


class Conv1dBlock(nn.Module):
  """Conv1d -> GroupNorm -> Mish."""
  features: int
  kernel_size: int
  n_groups: int = 8
  impl: str = "im2col"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x):
    x = Conv1D(self.features, self.kernel_size, impl=self.impl, dtype=self.dtype)(x)
    # flax computes the statistics and the normalisation in (at least) float32 and casts the
    # result to ``dtype``: bf16 activations never enter a mean or a variance.
    x = nn.GroupNorm(num_groups=self.n_groups, epsilon=1e-5, dtype=self.dtype)(x)
    return mish(x)


class ConditionalResidualBlock1D(nn.Module):
  """Two Conv1dBlocks with FiLM (per-channel scale and bias from the condition) after the first."""
  features: int
  kernel_size: int = 5
  n_groups: int = 8
  cond_predict_scale: bool = True
  impl: str = "im2col"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x, cond):
    out = Conv1dBlock(self.features, self.kernel_size, self.n_groups, self.impl, self.dtype)(x)
    n_cond = 2 * self.features if self.cond_predict_scale else self.features
    embed = Dense(n_cond, dtype=self.dtype)(mish(cond))[:, None, :]  # (B, 1, n_cond)
    if self.cond_predict_scale:
      scale, bias = embed[..., :self.features], embed[..., self.features:]
      out = scale * out + bias
    else:
      out = out + embed
    out = Conv1dBlock(self.features, self.kernel_size, self.n_groups, self.impl, self.dtype)(out)
    if x.shape[-1] != self.features:
      x = Conv1D(self.features, 1, impl=self.impl, dtype=self.dtype)(x)
    return out + x


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
  """(B,) timesteps -> (B, dim) [sin, cos] embedding (Diffusion Policy's SinusoidalPosEmb)."""
  half = dim // 2
  freqs = jnp.exp(jnp.arange(half) * -(math.log(10000.0) / (half - 1)))
  args = t.astype(jnp.float32)[:, None] * freqs[None, :]
  return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


class ConditionalUnet1D(nn.Module):
  """Diffusion Policy's 1-D temporal U-Net, conditioned on the diffusion step and a global cond.

  Attributes:
    input_dim: action dimension.
    down_dims: channels per level, (256, 512, 1024) in the reference.
    diffusion_step_embed_dim: 256 in the reference (256 -> 1024 -> 256 MLP).
    kernel_size: 5 in the reference's low-dim configs.
    n_groups: GroupNorm groups.
    cond_predict_scale: FiLM with scale and bias (True in the reference configs).
    conv_impl: "im2col" (fast on CPU and GPU) or "xla" (lax.conv).
    dtype: computation dtype, float32 (training and default inference) or bfloat16 (inference:
      see the module docstring); parameters are float32 either way and eps is returned in float32.
  """
  input_dim: int
  down_dims: Sequence[int] = (256, 512, 1024)
  diffusion_step_embed_dim: int = 256
  kernel_size: int = 5
  n_groups: int = 8
  cond_predict_scale: bool = True
  conv_impl: str = "im2col"
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, timesteps: jax.Array, global_cond: jax.Array) -> jax.Array:
    """Predicts epsilon.

    Args:
      x: (B, T_p, input_dim) noisy action chunk; T_p divisible by 2**(len(down_dims) - 1).
      timesteps: (B,) or scalar int diffusion step.
      global_cond: (B, cond_dim) flattened observation history.

    Returns:
      (B, T_p, input_dim) predicted noise.
    """
    if self.conv_impl not in CONV_IMPLS:
      raise ValueError(f"unknown conv_impl {self.conv_impl!r}; expected one of {CONV_IMPLS}")
    if x.ndim != 3 or x.shape[-1] != self.input_dim:
      raise ValueError(f"x must be (B, T_p, {self.input_dim}), got {x.shape}")
    factor = 2 ** (len(self.down_dims) - 1)
    if x.shape[1] % factor:
      raise ValueError(f"horizon T_p={x.shape[1]} must be divisible by {factor} for down_dims {tuple(self.down_dims)}")
    timesteps = jnp.broadcast_to(jnp.asarray(timesteps), (x.shape[0],))
    dsed = self.diffusion_step_embed_dim
    g = sinusoidal_embedding(timesteps, dsed)
    g = Dense(dsed * 4, dtype=self.dtype)(g)
    g = Dense(dsed, dtype=self.dtype)(mish(g))
    cond = jnp.concatenate([g, jnp.asarray(global_cond, self.dtype)], axis=-1)

    block = lambda f: ConditionalResidualBlock1D(f, self.kernel_size, self.n_groups,
                                                 self.cond_predict_scale, self.conv_impl, self.dtype)
    skips = []
    levels = len(self.down_dims)
    for i, dim in enumerate(self.down_dims):
      x = block(dim)(x, cond)
      x = block(dim)(x, cond)
      skips.append(x)
      if i < levels - 1:
        x = Conv1D(dim, 3, stride=2, padding=1, impl=self.conv_impl, dtype=self.dtype)(x)
    for _ in range(2):
      x = block(self.down_dims[-1])(x, cond)
    # As in the reference, the up path has len(down_dims) - 1 levels, each upsampling; the skip of
    # the first level is never used.
    for i, dim in enumerate(reversed(self.down_dims[:-1])):
      x = jnp.concatenate([x, skips.pop()], axis=-1)
      x = block(dim)(x, cond)
      x = block(dim)(x, cond)
      x = Upsample1d(dim, impl=self.conv_impl, dtype=self.dtype)(x)
    x = Conv1dBlock(self.down_dims[0], self.kernel_size, self.n_groups, self.conv_impl, self.dtype)(x)
    eps = Conv1D(self.input_dim, 1, impl=self.conv_impl, dtype=self.dtype)(x)
    return eps.astype(jnp.float32)  # the sampler's update stays in float32
