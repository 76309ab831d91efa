"""Random U-Net parameters without compiling the net's init (9-13 s of XLA:CPU compile for its
random initialisers on 2 cores, jitted or not)."""
import jax
import numpy as np


def random_params(net, x, t, cond, seed):
  """The net's parameter tree (its shapes from ``jax.eval_shape``, nothing compiled) filled with
  seeded random values at init-like scales: kernels N(0, 1 / fan_in), GroupNorm scales 1 + N(0, 0.09),
  other vectors N(0, 0.09) (a flax init's 1 and 0 would hide a scale / bias swap). A jitted or
  eager ``net.init`` costs 9-13 s on 2 cores (its random initialisers' compile)."""
  shapes = jax.eval_shape(net.init, jax.random.key(0), x, t, cond)
  rng = np.random.default_rng(seed)

  def fill(path, leaf):
    z = rng.standard_normal(leaf.shape).astype(np.float32)
    if len(leaf.shape) >= 2:
      return z / np.sqrt(np.prod(leaf.shape[:-1]))
    return (1.0 if getattr(path[-1], "key", "") == "scale" else 0.0) + 0.3 * z
  return jax.tree_util.tree_map_with_path(fill, shapes)
