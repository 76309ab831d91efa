"""The cosine noise schedule written out from its definition (Nichol & Dhariwal, s = 0.008),
independently of ppguide_jax.diffusion.schedule, for tests that need a realistic alpha-bar."""
import math

import numpy as np


def cosine_betas(num_steps: int) -> np.ndarray:
  """beta_i = min(1 - abar((i + 1) / N) / abar(i / N), 0.999), abar(t) = cos((t + s) / (1 + s) * pi / 2)^2."""
  f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
  return np.array([min(1 - f((i + 1) / num_steps) / f(i / num_steps), 0.999) for i in range(num_steps)])


def cosine_alphas_cumprod(num_steps: int) -> np.ndarray:
  """(N,) float64 alpha-bar of the cosine schedule."""
  return np.cumprod(1 - cosine_betas(num_steps))
