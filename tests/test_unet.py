import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.diffusion.unet import ConditionalUnet1D, Conv1D, Upsample1d

from helpers.unet_params import random_params


def test_reference_parameter_count():
  net = ConditionalUnet1D(input_dim=7)
  shapes = jax.eval_shape(lambda: net.init(jax.random.key(0), jnp.zeros((1, 16, 7)),
                                           jnp.zeros((1,), jnp.int32), jnp.zeros((1, 2 * 23))))
  assert sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes)) == 65_878_279


def test_upsample_matches_transposed_conv_definition():
  x = jax.random.normal(jax.random.key(1), (2, 5, 3))
  for impl in ("im2col", "xla"):
    up = Upsample1d(4, impl=impl)
    params = up.init(jax.random.key(2), x)
    w, b = np.asarray(params["params"]["kernel"]), np.asarray(params["params"]["bias"])
    # ConvTranspose1d(k=4, stride=2, padding=1): out[2i + j - 1] += x[i] @ w[j].
    ref = np.zeros((2, 10, 4)) + b
    for i in range(5):
      for j in range(4):
        if 0 <= 2 * i + j - 1 < 10:
          ref[:, 2 * i + j - 1] += np.asarray(x[:, i]) @ w[j]
    np.testing.assert_allclose(up.apply(params, x), ref, atol=1e-5)


@pytest.mark.parametrize("kernel,stride,pad", [(5, 1, 2), (3, 2, 1), (1, 1, 0)])
def test_im2col_conv_equals_xla_conv(kernel, stride, pad):
  x = jax.random.normal(jax.random.key(3), (3, 8, 6))
  a = Conv1D(5, kernel, stride=stride, padding=pad, impl="im2col")
  params = a.init(jax.random.key(4), x)
  b = Conv1D(5, kernel, stride=stride, padding=pad, impl="xla")
  np.testing.assert_allclose(a.apply(params, x), b.apply(params, x), atol=1e-5)


def test_unet_impls_agree_and_shapes():
  net = ConditionalUnet1D(input_dim=3, down_dims=(16, 32, 64), diffusion_step_embed_dim=16)
  x = jax.random.normal(jax.random.key(5), (2, 16, 3))
  cond = jax.random.normal(jax.random.key(6), (2, 10))
  t = jnp.array([3, 70])
  # Random parameters without the init's compile, applied jitted: eager im2col compiles each of
  # its small ops once (the two took 19 s of this test on 2 cores).
  params = random_params(net, x, t, cond, seed=7)
  out = jax.jit(net.apply)(params, x, t, cond)
  assert out.shape == x.shape and out.dtype == jnp.float32
  out_xla = jax.jit(net.clone(conv_impl="xla").apply)(params, x, t, cond)
  np.testing.assert_allclose(out, out_xla, atol=1e-4)


def test_unet_bad_shapes():
  net = ConditionalUnet1D(input_dim=3, down_dims=(16, 32, 64), diffusion_step_embed_dim=16)
  with pytest.raises(ValueError, match="divisible"):
    net.init(jax.random.key(0), jnp.zeros((1, 6, 3)), jnp.zeros((1,), jnp.int32), jnp.zeros((1, 4)))
  with pytest.raises(ValueError, match="x must be"):
    net.init(jax.random.key(0), jnp.zeros((1, 16, 4)), jnp.zeros((1,), jnp.int32), jnp.zeros((1, 4)))
