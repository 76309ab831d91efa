"""The sampler against an exact epsilon model: data x0 ~ N(mu, sigma^2) per coordinate.

For Gaussian data E[eps | x_t] = sqrt(1 - abar) (x_t - sqrt(abar) mu) / (abar sigma^2 + 1 - abar), so
a correct sampler must return samples with mean mu and std sigma (up to Monte-Carlo error).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.diffusion import sampler as sampler_lib
from ppguide_jax.diffusion.schedule import make_schedule

MU, SIGMA = 0.3, 0.1
SCHED = make_schedule("squaredcos_cap_v2", 100)


def exact_eps(abar, x, t, cond):
  a = abar[t][:, None, None]
  return jnp.sqrt(1 - a) * (x - jnp.sqrt(a) * MU) / (a * SIGMA ** 2 + 1 - a)


def draw(key, batch=4000, **kw):
  cond = jnp.zeros((batch, 1))
  return sampler_lib.sample(exact_eps, SCHED.alphas_cumprod, cond, key, SCHED, action_shape=(2, 1), **kw)


def chain_moments(num_train, num_inference=None, eta=0.0, method="ddpm", stochastic_steps=1):
  """Exact mean and variance of the sampler's output for Gaussian data (float64, by hand).

  With the exact eps every update is affine in x_t plus independent noise, so the moments
  propagate in closed form: eps = c (x - sqrt(a) mu), x0_hat = alpha x + beta. Each of the
  M - 1 re-noising inner steps of stochastic sampling (every visited step but the last) maps
  x_t to sqrt(a) x0_hat + sqrt(1 - a) n with fresh n.
  """
  from ppguide_jax.diffusion.schedule import inference_timesteps
  abar = np.asarray(make_schedule("squaredcos_cap_v2", num_train).alphas_cumprod, np.float64)
  m, v = 0.0, 1.0
  timesteps, prev_timesteps = inference_timesteps(num_train, num_inference)
  for i, (t, tp) in enumerate(zip(timesteps, prev_timesteps)):
    a, ap = abar[t], (abar[tp] if tp >= 0 else 1.0)
    c = np.sqrt(1 - a) / (a * SIGMA ** 2 + 1 - a)
    alpha, beta = (1 - np.sqrt(1 - a) * c) / np.sqrt(a), np.sqrt(1 - a) * c * MU
    for _ in range(stochastic_steps - 1 if i < len(timesteps) - 1 else 0):
      m, v = np.sqrt(a) * (alpha * m + beta), a * alpha ** 2 * v + (1 - a)
    x0_m, x0_g = alpha * m + beta, alpha   # mean of x0_hat and its gain on x_t
    if method == "ddpm":
      at, bt = a / ap, 1 - a / ap
      k0, kx = np.sqrt(ap) * bt / (1 - a), np.sqrt(at) * (1 - ap) / (1 - a)
      var_noise = (1 - ap) / (1 - a) * bt if t > 0 else 0.0
      m, v = k0 * x0_m + kx * m, (k0 * x0_g + kx) ** 2 * v + var_noise
    else:
      sig2 = eta ** 2 * (1 - ap) / (1 - a) * (1 - a / ap)
      kd = np.sqrt(1 - ap - sig2)
      m = np.sqrt(ap) * x0_m + kd * c * (m - np.sqrt(a) * MU)
      v = (np.sqrt(ap) * x0_g + kd * c) ** 2 * v + sig2
  return m, np.sqrt(v)


@pytest.mark.parametrize("n,kw", [(100, dict(method="ddpm")), (100, dict(method="ddim", num_inference_steps=10)),
                                  (100, dict(method="ddim", num_inference_steps=16, eta=1.0)),
                                  (1000, dict(method="ddpm"))])
def test_sampler_matches_exact_chain_moments(n, kw):
  sched = make_schedule("squaredcos_cap_v2", n)
  x = np.asarray(sampler_lib.sample(exact_eps, sched.alphas_cumprod, jnp.zeros((4000, 1)), jax.random.key(0),
                                    sched, action_shape=(2, 1), **kw))
  m, s = chain_moments(n, kw.get("num_inference_steps"), kw.get("eta", 0.0), kw["method"])
  # 8000 draws: standard error 0.0011 on the mean and ~0.8% on the std.
  assert abs(x.mean() - m) < 0.005, (x.mean(), m)
  assert abs(x.std() / s - 1) < 0.03, (x.std(), s)
  if n == 1000:  # a fine DDPM chain recovers the data distribution itself
    assert abs(m - MU) < 0.002 and abs(s / SIGMA - 1) < 0.03


@pytest.mark.parametrize("kw", [dict(method="ddpm", stochastic_steps=4),
                                dict(method="ddim", num_inference_steps=10, stochastic_steps=3)])
def test_stochastic_sampling_matches_exact_chain_moments(kw):
  # ITPS re-noising contracts the spread toward the x0 estimate: the exact std of DDPM-100 with
  # M = 4 is 0.0714 against 0.0872 without re-noising (DDIM-10, M = 3: 0.0591 against 0.0640), so
  # the 3% tolerance (8000 draws: ~0.8% standard error on the std) tells the two apart; the mean
  # stays that of the data.
  x = np.asarray(draw(jax.random.key(0), **kw))
  m, s = chain_moments(100, kw.get("num_inference_steps"), method=kw["method"],
                       stochastic_steps=kw["stochastic_steps"])
  m1, s1 = chain_moments(100, kw.get("num_inference_steps"), method=kw["method"])
  assert abs(s / s1 - 1) > 0.06, (s, s1)  # the check below can tell re-noising from none
  assert abs(x.mean() - m) < 0.005 and abs(m - MU) < 0.005, (x.mean(), m)
  assert abs(x.std() / s - 1) < 0.03, (x.std(), s)


def test_sampler_deterministic_and_key_dependent():
  a, b = draw(jax.random.key(1), batch=8), draw(jax.random.key(1), batch=8)
  c = draw(jax.random.key(2), batch=8)
  np.testing.assert_array_equal(a, b)
  assert not np.allclose(a, c)


def test_guidance_only_runs_on_masked_steps():
  calls = []

  def guidance(cond, x, k):
    jax.debug.callback(lambda k: calls.append(int(k)), k)
    return jnp.full_like(x, 0.01)

  mask = sampler_lib.make_guide_mask("alternating", 100)
  assert mask.sum() == 50 and mask[-1]  # even timesteps, k = 0 included
  x_guided = draw(jax.random.key(3), batch=4, guidance=guidance, guide_mask=jnp.asarray(mask))
  jax.block_until_ready(x_guided)
  assert sorted(calls) == list(range(0, 100, 2))

  calls.clear()
  off = draw(jax.random.key(3), batch=4, guidance=guidance, guide_mask=jnp.zeros(100, bool))
  jax.block_until_ready(off)
  assert calls == []
  np.testing.assert_array_equal(off, draw(jax.random.key(3), batch=4))
  assert not np.allclose(x_guided, off)


def test_guidance_with_stochastic_steps_runs_per_inner_step():
  calls = []

  def guidance(cond, x, k):
    jax.debug.callback(lambda k: calls.append(int(k)), k)
    return jnp.zeros_like(x)

  jax.block_until_ready(draw(jax.random.key(4), batch=2, guidance=guidance, stochastic_steps=4,
                             guide_mask=jnp.asarray(sampler_lib.make_guide_mask("constant", 100))))
  assert len(calls) == 99 * 4 + 1


def test_guide_mask_kinds_and_errors():
  # DDIM visits 90, 80, ..., 0: alternating guides 80, 60, ..., 0 (not every even timestep).
  np.testing.assert_array_equal(sampler_lib.make_guide_mask("alternating", 100, 10), np.arange(10) % 2 == 1)
  assert not sampler_lib.make_guide_mask("none", 100).any()
  with pytest.raises(ValueError, match="guidance schedule"):
    sampler_lib.make_guide_mask("every_other", 100)
  with pytest.raises(ValueError, match="guide_mask"):
    draw(jax.random.key(0), batch=2, guide_mask=jnp.ones(7, bool))
  with pytest.raises(ValueError, match="sampler method"):
    draw(jax.random.key(0), batch=2, method="euler")


def test_guidance_adds_to_eps_on_every_step_when_no_mask_is_given():
  """A guidance term d is added to the model's eps (eps + d, not eps - d), on every step when
  guidance comes without a mask: the guided draw of an eps model equals the unguided draw of the
  model eps + d, and differs from eps - d."""
  d = 0.05

  def shifted(sign):
    return lambda abar, x, t, cond: exact_eps(abar, x, t, cond) + sign * d

  def sample(apply_fn, **kw):
    return sampler_lib.sample(apply_fn, SCHED.alphas_cumprod, jnp.zeros((8, 1)), jax.random.key(5), SCHED,
                              action_shape=(2, 1), **kw)

  guided = sample(exact_eps, guidance=lambda cond, x, k: jnp.full_like(x, d))
  np.testing.assert_allclose(guided, sample(shifted(+1)), rtol=0, atol=1e-5)
  assert not np.allclose(guided, sample(shifted(-1)), atol=1e-3)
  assert not np.allclose(guided, sample(exact_eps), atol=1e-3)


def test_sampler_clips_predicted_x0_by_default():
  """``clip_sample`` defaults to True: with an eps model of 0 the predicted x0 = x_t / sqrt(abar)
  is far outside [-1, 1] at the first steps, so clipping changes the draw."""
  zero_eps = lambda abar, x, t, cond: jnp.zeros_like(x)

  def sample(**kw):
    return sampler_lib.sample(zero_eps, SCHED.alphas_cumprod, jnp.zeros((8, 1)), jax.random.key(6), SCHED,
                              action_shape=(2, 1), **kw)

  default = sample()
  np.testing.assert_array_equal(default, sample(clip_sample=True))
  assert not np.allclose(default, sample(clip_sample=False), atol=1e-3)
