"""Schedule and step math against numbers worked by hand (Diffusers' definitions)."""
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.diffusion import schedule as S


def test_cosine_betas_short_schedule():
  s = S.make_schedule("squaredcos_cap_v2", 4)
  # beta_i = min(1 - abar((i+1)/4) / abar(i/4), 0.999), abar(t) = cos((t + .008) / 1.008 * pi / 2)^2
  np.testing.assert_allclose(s.betas, [0.15298784, 0.41695809, 0.70785871, 0.999], rtol=1e-6)
  np.testing.assert_allclose(s.alphas_cumprod, np.cumprod(1 - np.array([0.15298784, 0.41695809, 0.70785871, 0.999])), rtol=1e-5)


def test_linear_schedule():
  s = S.make_schedule("linear", 3, beta_start=0.1, beta_end=0.3)
  np.testing.assert_allclose(s.betas, [0.1, 0.2, 0.3], rtol=1e-6)
  np.testing.assert_allclose(s.alphas, [0.9, 0.8, 0.7], rtol=1e-6)
  np.testing.assert_allclose(s.alphas_cumprod, [0.9, 0.72, 0.504], rtol=1e-6)


@pytest.fixture
def lin3():
  return S.make_schedule("linear", 3, beta_start=0.1, beta_end=0.3)


def test_ddpm_step_hand_computed(lin3):
  x, eps = jnp.array([0.3]), jnp.array([0.2])
  out = S.ddpm_step(lin3, x, eps, 2, 1, jnp.array([-0.5]))
  # x0 = 0.224171, mean = 0.256742, std = 0.411527
  np.testing.assert_allclose(out, [0.0509782249], rtol=1e-5)
  # Clipping of x0 does not bite here (x0 = 0.9126) but noise does: mean 0.940662 + std 0.411527.
  out = S.ddpm_step(lin3, jnp.array([1.0]), jnp.array([0.5]), 2, 1, jnp.array([1.0]))
  np.testing.assert_allclose(out, [1.3521894677], rtol=1e-5)


def test_ddpm_final_step_returns_x0_without_noise(lin3):
  out = S.ddpm_step(lin3, jnp.array([0.3]), jnp.array([0.2]), 0, -1, jnp.array([5.0]))
  np.testing.assert_allclose(out, [0.2495610994], rtol=1e-5)


def test_ddpm_clips_x0(lin3):
  x0 = S.predict_x0(lin3, jnp.array([3.0]), jnp.array([0.0]), 2)
  assert float(x0[0]) == 1.0
  assert float(S.predict_x0(lin3, jnp.array([3.0]), jnp.array([0.0]), 2, clip_sample=False)[0]) > 1.0


def test_ddim_steps_hand_computed(lin3):
  x, eps = jnp.array([0.3]), jnp.array([0.2])
  np.testing.assert_allclose(S.ddim_step(lin3, x, eps, 2, 0, jnp.array([1.0]), eta=0.0), [0.2759126264], rtol=1e-5)
  np.testing.assert_allclose(S.ddim_step(lin3, x, eps, 2, 0, jnp.array([1.0]), eta=0.5), [0.4173813202], rtol=1e-5)


def test_inference_timesteps_leading_spacing():
  t, tp = S.inference_timesteps(100, 10)
  np.testing.assert_array_equal(t, np.arange(90, -1, -10))
  np.testing.assert_array_equal(tp, np.arange(80, -11, -10))
  t, tp = S.inference_timesteps(4)
  np.testing.assert_array_equal(t, [3, 2, 1, 0])
  np.testing.assert_array_equal(tp, [2, 1, 0, -1])


def test_bad_schedule_inputs():
  with pytest.raises(ValueError, match="unknown noise schedule"):
    S.make_schedule("cosine_typo", 10)
  with pytest.raises(ValueError, match="num_steps"):
    S.make_schedule("linear", 0)
  with pytest.raises(ValueError, match="num_inference_steps"):
    S.inference_timesteps(10, 11)


def test_ddim_clipped_case_keeps_model_eps_by_default(lin3):
  # x0 = 3 / sqrt(0.504) = 4.23 clips to 1. Diffusers' default (use_clipped_model_output=False,
  # Diffusion Policy's DDIM): x_prev = sqrt(0.9) * 1 + sqrt(0.1) * eps with the network's eps = 0.
  x, eps = jnp.array([3.0]), jnp.array([0.0])
  np.testing.assert_allclose(S.ddim_step(lin3, x, eps, 2, 0, jnp.array([0.0])), [0.9486832981], rtol=1e-6)
  # With eps re-derived from the clipped x0: eps' = (3 - sqrt(0.504)) / sqrt(0.496) = 3.2517.
  np.testing.assert_allclose(S.ddim_step(lin3, x, eps, 2, 0, jnp.array([0.0]), use_clipped_model_output=True),
                             [1.9769552744], rtol=1e-6)


def test_add_noise_scalar_and_per_sample_steps(lin3):
  x0, noise = jnp.array([[0.5, -0.2], [0.1, 0.9]]), jnp.array([[0.2, 1.0], [-1.0, 0.3]])
  # abar = 0.9, 0.72, 0.504; t < 0 is the clean end (abar = 1).
  want = lambda a, x, n: np.sqrt(a) * np.asarray(x) + np.sqrt(1 - a) * np.asarray(n)
  np.testing.assert_allclose(S.add_noise(lin3, x0, noise, 2), want(0.504, x0, noise), rtol=1e-6)
  per_sample = S.add_noise(lin3, x0[:, None], noise[:, None], jnp.array([0, -1]))  # (B, T_p = 1, A)
  assert per_sample.shape == (2, 1, 2)
  np.testing.assert_allclose(per_sample[:, 0], np.stack([want(0.9, x0[0], noise[0]), np.asarray(x0[1])]), rtol=1e-6)


def test_ddpm_step_clips_x0_by_default(lin3):
  # x0 = 3 / sqrt(0.504) = 4.23 clips to 1; t = 2 -> 1: abar 0.504 -> 0.72, alpha 0.7, beta 0.3.
  mean = np.sqrt(0.72) * 0.3 / 0.496 * 1.0 + np.sqrt(0.7) * 0.28 / 0.496 * 3.0
  np.testing.assert_allclose(S.ddpm_step(lin3, jnp.array([3.0]), jnp.array([0.0]), 2, 1, jnp.array([0.0])),
                             [mean], rtol=1e-6)


def test_ddpm_final_step_adds_no_noise_however_large(lin3):
  quiet = S.ddpm_step(lin3, jnp.array([0.3]), jnp.array([0.2]), 0, -1, jnp.array([0.0]))
  np.testing.assert_array_equal(S.ddpm_step(lin3, jnp.array([0.3]), jnp.array([0.2]), 0, -1, jnp.array([1e9])), quiet)


def test_ddim_clipped_model_output_is_the_models_eps_when_nothing_clips(lin3):
  # x0 = (0.3 - sqrt(0.496) 0.2) / sqrt(0.504) = 0.224 is inside [-1, 1]: eps re-derived from it is eps.
  x, eps = jnp.array([0.3]), jnp.array([0.2])
  np.testing.assert_allclose(S.ddim_step(lin3, x, eps, 2, 0, jnp.array([1.0]), eta=0.5, use_clipped_model_output=True),
                             S.ddim_step(lin3, x, eps, 2, 0, jnp.array([1.0]), eta=0.5), rtol=1e-6)


def test_one_step_schedule_is_valid():
  s = S.make_schedule("linear", 1, beta_start=0.1, beta_end=0.3)
  np.testing.assert_allclose(s.betas, [0.1], rtol=1e-6)
  assert s.num_steps == 1


def test_linear_schedule_bounds():
  np.testing.assert_allclose(S.make_schedule("linear", 3, beta_start=0.1, beta_end=0.1).betas, [0.1] * 3, rtol=1e-6)
  for start, end in ((0.0, 0.2), (0.1, 1.0), (0.3, 0.2)):
    with pytest.raises(ValueError, match="linear schedule needs"):
      S.make_schedule("linear", 3, beta_start=start, beta_end=end)


def test_one_inference_step():
  t, tp = S.inference_timesteps(10, 1)
  np.testing.assert_array_equal(t, [0])
  np.testing.assert_array_equal(tp, [-10])
  with pytest.raises(ValueError, match="num_inference_steps"):
    S.inference_timesteps(10, 0)
