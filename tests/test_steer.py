"""Guidance: exact zero at zero strength, finite differences, and the sign proven by sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.diffusion import sampler
from ppguide_jax.diffusion import schedule as schedule_lib
from ppguide_jax.guidance.classifier import GuideClassifier, GuideTrainConfig, train_guide_classifiers
from ppguide_jax.guidance.steer import _log1mexp, guidance_objective, make_guidance, make_x0_guidance
from ppguide_jax.mil.relabel import FR, SR

from helpers.schedules import cosine_alphas_cumprod

T_O, OBS_DIM, T_P, ACT_DIM = 2, 3, 4, 2
OBS_SHAPE = (T_O, OBS_DIM)


ALPHAS_CUMPROD = jnp.asarray(cosine_alphas_cumprod(30), jnp.float32)


@pytest.fixture(scope="module")
def random_classifier():
  model = GuideClassifier(hidden_dims=(16, 16), step_embed_dim=8)
  key_p, key_c, key_x = jax.random.split(jax.random.key(0), 3)
  cond = jax.random.normal(key_c, (3, T_O * OBS_DIM))
  x = jax.random.normal(key_x, (3, T_P, ACT_DIM))
  params = jax.jit(model.init)(key_p, cond.reshape(3, *OBS_SHAPE), x, jnp.zeros(3, jnp.int32))
  return model.apply, params, cond, x


def test_zero_strength_gives_exactly_zero(random_classifier):
  apply, params, cond, x = random_classifier
  for scale in (False, True):
    g = make_guidance(apply, params, jnp.float32(0), jnp.float32(0), alphas_cumprod=ALPHAS_CUMPROD,
                      obs_shape=OBS_SHAPE, scale_by_sigma=scale)
    delta = jax.jit(g)(cond, x, jnp.int32(12))
    assert delta.shape == x.shape and delta.dtype == x.dtype
    assert np.all(np.asarray(delta) == 0.0)


def test_matches_finite_differences(random_classifier):
  apply, params, cond, x = random_classifier
  w_sr, w_fr, k = 0.3, 0.7, 12
  obs = cond.reshape(3, *OBS_SHAPE)

  @jax.jit
  def objective(x):
    logp = jax.nn.log_softmax(apply(params, obs, x, jnp.full((3,), k)), axis=-1)
    return jnp.sum(w_sr * logp[:, SR] - w_fr * logp[:, FR])

  h = 1e-2
  eye = np.eye(x.size, dtype=np.float32).reshape((x.size,) + x.shape)
  fd = np.array([(objective(x + h * e) - objective(x - h * e)) / (2 * h) for e in eye]).reshape(x.shape)
  sigma = float(jnp.sqrt(1 - ALPHAS_CUMPROD[k]))
  for scale, s in ((False, 1.0), (True, sigma)):
    g = make_guidance(apply, params, w_sr, w_fr, alphas_cumprod=ALPHAS_CUMPROD, obs_shape=OBS_SHAPE,
                      scale_by_sigma=scale)
    np.testing.assert_allclose(g(cond, x, jnp.int32(k)), -s * fd, rtol=2e-2, atol=2e-4)


def test_per_sample_and_linear_in_traced_weights(random_classifier):
  apply, params, cond, x = random_classifier
  k = jnp.int32(5)

  @jax.jit
  def delta(w_sr, w_fr, cond, x, k):
    return make_guidance(apply, params, w_sr, w_fr, obs_shape=OBS_SHAPE)(cond, x, k)

  full = delta(jnp.float32(0.2), jnp.float32(0.9), cond, x, k)
  # Samples are independent: each row equals the gradient computed on that sample alone.
  for i in range(3):
    np.testing.assert_allclose(full[i:i + 1], delta(jnp.float32(0.2), jnp.float32(0.9), cond[i:i + 1], x[i:i + 1], k),
                               rtol=1e-5, atol=1e-7)
  # A vmapped grid of strengths, one compile; the correction is linear in (w_sr, w_fr).
  ws = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.2, 0.9]])
  grid = jax.vmap(lambda w: delta(w[0], w[1], cond, x, k))(ws)
  np.testing.assert_allclose(grid[2], 0.2 * grid[0] + 0.9 * grid[1], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(grid[2], full, rtol=1e-5, atol=1e-7)


def test_bad_arguments_raise(random_classifier):
  apply, params, cond, x = random_classifier
  with pytest.raises(ValueError, match="alphas_cumprod"):
    make_guidance(apply, params, 0.1, 0.1, obs_shape=OBS_SHAPE, scale_by_sigma=True)
  with pytest.raises(ValueError, match="w_sr"):
    make_guidance(apply, params, jnp.ones(2), 0.1, obs_shape=OBS_SHAPE)
  g = make_guidance(apply, params, 0.1, 0.1, obs_shape=OBS_SHAPE)
  with pytest.raises(ValueError, match="cond"):
    g(cond[:, :5], x, jnp.int32(0))
  with pytest.raises(ValueError, match="x_k"):
    g(cond, x[:2], jnp.int32(0))


# ---- The sign, by sampling -------------------------------------------------------------------
# Toy setting: clean actions x_0 ~ N(0, S^2 I), for which the optimal eps network is analytic:
# E[eps | x_k] = sqrt(1 - abar_k) x_k / (abar_k S^2 + 1 - abar_k). The toy classifier has
# orthogonal SR and FR directions (a, b) in the flattened action space, so attraction to SR and
# repulsion from FR are checked separately.
S = 0.3
_DIR = np.linalg.qr(np.random.default_rng(0).normal(size=(T_P * ACT_DIM, 2)))[0].T * 3.0
TOY_PARAMS = {"a": jnp.asarray(_DIR[0], jnp.float32), "b": jnp.asarray(_DIR[1], jnp.float32),
              "c": jnp.full((T_O * OBS_DIM,), 0.1, jnp.float32)}


def toy_classifier(params, obs, act, k):
  del k
  x = act.reshape(act.shape[0], -1)
  o = obs.reshape(obs.shape[0], -1)
  sr = x @ params["a"] + o @ params["c"]
  fr = x @ params["b"]
  return jnp.stack([sr, fr, jnp.zeros_like(sr)], axis=-1)


def toy_eps(x, k):
  abar = ALPHAS_CUMPROD[k]
  return jnp.sqrt(1 - abar) * x / (abar * S ** 2 + 1 - abar)


def toy_eps_schedule(alphas_cumprod, x, t):
  """toy_eps for a per-sample timestep t (B,), as the library sampler calls its network."""
  abar = alphas_cumprod[t][:, None, None]
  return jnp.sqrt(1 - abar) * x / (abar * S ** 2 + 1 - abar)


def ddpm_sample(key, cond, guidance):
  """Plain DDPM (fixed_small variance, no clipping) as one lax.scan; eps_hat = eps + guidance."""
  abar = ALPHAS_CUMPROD
  key, key_init = jax.random.split(key)
  x = jax.random.normal(key_init, (cond.shape[0], T_P, ACT_DIM))

  def step(carry, k):
    x, key = carry
    key, key_noise = jax.random.split(key)
    eps = toy_eps(x, k)
    if guidance is not None:
      eps = eps + guidance(cond, x, k)
    abar_k = abar[k]
    abar_prev = jnp.where(k > 0, abar[jnp.maximum(k - 1, 0)], 1.0)
    alpha_k = abar_k / abar_prev
    beta_k = 1 - alpha_k
    x0 = (x - jnp.sqrt(1 - abar_k) * eps) / jnp.sqrt(abar_k)
    mean = (jnp.sqrt(abar_prev) * beta_k / (1 - abar_k)) * x0 + (
        jnp.sqrt(alpha_k) * (1 - abar_prev) / (1 - abar_k)) * x
    std = jnp.sqrt((1 - abar_prev) / (1 - abar_k) * beta_k)
    x = mean + jnp.where(k > 0, std, 0.0) * jax.random.normal(key_noise, x.shape)
    return (x, key), None

  (x, _), _ = jax.lax.scan(step, (x, key), jnp.arange(abar.shape[0] - 1, -1, -1))
  return x


def _class_probs(apply, params, cond, x):
  return jax.nn.softmax(apply(params, cond.reshape(cond.shape[0], *OBS_SHAPE), x,
                              jnp.zeros(cond.shape[0], jnp.int32)), axis=-1)


@pytest.mark.parametrize("scale_by_sigma", [False, True])
def test_guided_samples_move_toward_sr_and_away_from_fr(scale_by_sigma):
  key_cond, key = jax.random.split(jax.random.key(1))
  cond = jax.random.normal(key_cond, (512, T_O * OBS_DIM))
  run = jax.jit(lambda w_sr, w_fr: ddpm_sample(key, cond, make_guidance(
      toy_classifier, TOY_PARAMS, w_sr, w_fr, alphas_cumprod=ALPHAS_CUMPROD, obs_shape=OBS_SHAPE,
      scale_by_sigma=scale_by_sigma)))
  probs = {}
  for name, (w_sr, w_fr) in {"none": (0.0, 0.0), "sr": (0.3, 0.0), "fr": (0.0, 0.3),
                             "both": (0.1, 0.3)}.items():
    x = run(jnp.float32(w_sr), jnp.float32(w_fr))
    probs[name] = np.asarray(_class_probs(toy_classifier, TOY_PARAMS, cond, x)).mean(0)
  base = probs["none"]
  # Same starting noise and same sampling noise: the differences are the guidance alone.
  # Measured mean P(SR), P(FR): unguided .33/.35; w_sr only .60/.17 (scaled .47/.25);
  # w_fr only .86/.015 (scaled .65/.10). The margins asked for are 0.1.
  assert probs["sr"][SR] > base[SR] + 0.1, probs
  assert probs["fr"][FR] < base[FR] - 0.1, probs
  assert probs["both"][SR] > base[SR] + 0.1 and probs["both"][FR] < base[FR] - 0.1, probs


def test_trained_classifier_steers_the_library_sampler():
  """End to end: noise-trained GuideClassifier + ppguide_jax.diffusion.sampler.sample."""
  schedule = schedule_lib.make_schedule("squaredcos_cap_v2", 30)
  # Labelled instances: SR chunks sit at +0.6 along action channel 0, FR at -0.6, IR around 0.
  key = jax.random.key(2)
  key_y, key_o, key_a, key_train, key_cond, key_sample = jax.random.split(key, 6)
  m = 1024
  y = np.asarray(jax.random.choice(key_y, 3, (m,), p=jnp.array([0.1, 0.1, 0.8])))
  obs = jax.random.normal(key_o, (m, T_O, OBS_DIM))
  shift = jnp.asarray(np.where(y == SR, 0.6, np.where(y == FR, -0.6, 0.0)), jnp.float32)
  act = (S * jax.random.normal(key_a, (m, T_P, ACT_DIM))).at[:, :, 0].add(shift[:, None])
  cfg = GuideTrainConfig(hidden_dims=(32, 32), step_embed_dim=16, steps=200, batch_size=256)
  params, _ = train_guide_classifiers(key_train, obs, act, jnp.asarray(y)[None], cfg,
                                      alphas_cumprod=schedule.alphas_cumprod, learning_rate=3e-3)
  params = jax.tree.map(lambda a: a[0], params)
  apply = cfg.model().apply

  def eps_fn(_, x, t, cond):
    return toy_eps_schedule(schedule.alphas_cumprod, x, t)

  cond = jax.random.normal(key_cond, (512, T_O * OBS_DIM))
  # Strengths traced through one outer jit: a single compile serves both runs.
  run = jax.jit(lambda w_sr, w_fr: sampler.sample(
      eps_fn, None, cond, key_sample, schedule, action_shape=(T_P, ACT_DIM),
      guidance=make_guidance(apply, params, w_sr, w_fr, obs_shape=OBS_SHAPE)))
  results = {}
  for name, (w_sr, w_fr) in {"none": (0.0, 0.0), "guided": (0.1, 0.5)}.items():
    x = run(jnp.float32(w_sr), jnp.float32(w_fr))
    results[name] = np.asarray(_class_probs(apply, params, cond, x)).mean(0)
  # Measured mean P(SR), P(FR) under the classifier at k = 0: unguided .15/.16, guided .83/.007.
  assert results["guided"][SR] > results["none"][SR] + 0.1, results
  assert results["guided"][FR] < results["none"][FR] - 0.1, results



@pytest.mark.parametrize("kw", [dict(method="ddim", num_inference_steps=10), dict(stochastic_steps=3)],
                         ids=["ddim", "stochastic"])
def test_guidance_sign_under_ddim_and_stochastic_sampling(kw):
  """The sign test above through the library sampler with DDIM (the strided steps) and with ITPS
  stochastic sampling (guidance in every inner step too): the same direction of steering."""
  schedule = schedule_lib.make_schedule("squaredcos_cap_v2", 30)
  np.testing.assert_allclose(schedule.alphas_cumprod, ALPHAS_CUMPROD, rtol=1e-6)
  key_cond, key = jax.random.split(jax.random.key(1))
  cond = jax.random.normal(key_cond, (512, T_O * OBS_DIM))

  def eps_fn(_, x, t, cond):
    return toy_eps_schedule(schedule.alphas_cumprod, x, t)

  run = jax.jit(lambda w_sr, w_fr: sampler.sample(
      eps_fn, None, cond, key, schedule, action_shape=(T_P, ACT_DIM), clip_sample=False,
      guidance=make_guidance(toy_classifier, TOY_PARAMS, w_sr, w_fr, obs_shape=OBS_SHAPE), **kw))
  probs = {name: np.asarray(_class_probs(toy_classifier, TOY_PARAMS, cond, run(jnp.float32(a), jnp.float32(b)))).mean(0)
           for name, (a, b) in {"none": (0.0, 0.0), "sr": (0.3, 0.0), "fr": (0.0, 0.3)}.items()}
  base = probs["none"]
  assert probs["sr"][SR] > base[SR] + 0.1, probs
  assert probs["fr"][FR] < base[FR] - 0.1, probs


# ---- The objective's alternative terms, the shift form and x0 guidance, against numpy --------

def test_objective_terms_match_numpy():
  logits = np.array([[2.0, -1.0, 0.5], [-3.0, 4.0, 0.0], [0.1, 0.2, 9.0]], np.float32)
  p = np.exp(logits.astype(np.float64) - logits.max(1, keepdims=True))  # float64: log(1 - p) near p = 1
  p /= p.sum(1, keepdims=True)
  w_sr, w_fr = 0.7, 0.3
  terms = {("log_p", "log_p"): w_sr * np.log(p[:, SR]) - w_fr * np.log(p[:, FR]),
           ("neg_log_not_p", "log_p"): -w_sr * np.log(1 - p[:, SR]) - w_fr * np.log(p[:, FR]),
           ("log_p", "log_not_p"): w_sr * np.log(p[:, SR]) + w_fr * np.log(1 - p[:, FR]),
           ("neg_log_not_p", "log_not_p"): -w_sr * np.log(1 - p[:, SR]) + w_fr * np.log(1 - p[:, FR])}
  for (att, rep), want in terms.items():
    got = guidance_objective(jnp.asarray(logits), w_sr, w_fr, attraction=att, repulsion=rep)
    np.testing.assert_allclose(got, want, rtol=1e-4, err_msg=f"{att}, {rep}")
    # The traced bool form selects the same terms.
    got = guidance_objective(jnp.asarray(logits), w_sr, w_fr, attraction=jnp.asarray(att != "log_p"),
                             repulsion=jnp.asarray(rep != "log_p"))
    np.testing.assert_allclose(got, want, rtol=1e-4, err_msg=f"traced {att}, {rep}")
  with pytest.raises(ValueError, match="attraction"):
    guidance_objective(jnp.asarray(logits), w_sr, w_fr, attraction="log")
  with pytest.raises(ValueError, match="repulsion must be a string or a bool scalar"):
    guidance_objective(jnp.asarray(logits), w_sr, w_fr, repulsion=jnp.ones(2, bool))


def test_log1mexp_matches_numpy_on_both_branches():
  logp = np.array([-1e-6, -1e-3, -0.3, -0.69, -0.7, -2.0, -30.0], np.float32)
  np.testing.assert_allclose(_log1mexp(jnp.asarray(logp)), np.log(-np.expm1(logp.astype(np.float64))), rtol=2e-4)


def test_shift_form_moves_the_predicted_clean_chunk_by_the_shift(random_classifier):
  apply, params, cond, x = random_classifier
  k, shift = 12, 0.05
  abar = float(ALPHAS_CUMPROD[k])
  raw = make_guidance(apply, params, 0.3, 0.7, obs_shape=OBS_SHAPE)(cond, x, jnp.int32(k))
  g = make_guidance(apply, params, 0.3, 0.7, alphas_cumprod=ALPHAS_CUMPROD, obs_shape=OBS_SHAPE,
                    shift=jnp.float32(shift))
  delta = np.asarray(g(cond, x, jnp.int32(k)))
  # x0_hat moves by -sqrt(1 - abar) / sqrt(abar) delta_eps: exactly `shift` RMS per sample, along
  # the raw correction's direction.
  moved = np.sqrt(1 - abar) / np.sqrt(abar) * delta
  np.testing.assert_allclose(np.sqrt((moved ** 2).mean(axis=(1, 2))), shift, rtol=1e-5)
  cos = (delta * np.asarray(raw)).sum((1, 2)) / np.linalg.norm(delta, axis=(1, 2)) / np.linalg.norm(raw, axis=(1, 2))
  np.testing.assert_allclose(cos, 1.0, rtol=1e-5)
  # shift <= 0 is the raw form, so one compile serves both.
  zero = make_guidance(apply, params, 0.3, 0.7, alphas_cumprod=ALPHAS_CUMPROD, obs_shape=OBS_SHAPE,
                       shift=jnp.float32(0.0))
  np.testing.assert_allclose(zero(cond, x, jnp.int32(k)), raw, rtol=1e-6)


def test_x0_guidance_matches_finite_differences_through_the_denoiser(random_classifier):
  apply, params, cond, x = random_classifier
  w_sr, w_fr, k = 0.3, 0.7, 12
  abar = ALPHAS_CUMPROD[k]
  obs = cond.reshape(3, *OBS_SHAPE)

  def eps_fn(x, t, cond):  # a denoiser that depends on x (so the chain rule is exercised)
    return 0.5 * x + 0.1 * jnp.sum(cond) + 0.01 * t[:, None, None]

  @jax.jit
  def objective(x):
    x0 = (x - jnp.sqrt(1 - abar) * eps_fn(x, jnp.full((3,), k), cond)) / jnp.sqrt(abar)
    logp = jax.nn.log_softmax(apply(params, obs, x0, jnp.zeros(3, jnp.int32)), axis=-1)
    return jnp.sum(w_sr * logp[:, SR] - w_fr * logp[:, FR])

  h = 1e-2
  eye = np.eye(x.size, dtype=np.float32).reshape((x.size,) + x.shape)
  fd = np.array([(objective(x + h * e) - objective(x - h * e)) / (2 * h) for e in eye]).reshape(x.shape)
  g = make_x0_guidance(apply, params, w_sr, w_fr, eps_fn=eps_fn, alphas_cumprod=ALPHAS_CUMPROD, obs_shape=OBS_SHAPE)
  np.testing.assert_allclose(g(cond, x, jnp.int32(k)), -float(jnp.sqrt(1 - abar)) * fd, rtol=2e-2, atol=2e-4)


def test_log1mexp_gradient_is_finite_and_exact_on_both_branches():
  # Each branch sees a safe placeholder where it is not selected: no NaN leaks into the gradient.
  logp = jnp.array([-1e-3, -0.3, -2.0, -30.0])
  grad = np.asarray(jax.grad(lambda l: jnp.sum(_log1mexp(l)))(logp))
  e = np.exp(np.asarray(logp, np.float64))
  np.testing.assert_allclose(grad, -e / (1 - e), rtol=1e-3)


def test_non_scalar_shift_raises(random_classifier):
  apply, params, _, _ = random_classifier
  with pytest.raises(ValueError, match="shift must be a scalar"):
    make_guidance(apply, params, 0.1, 0.1, alphas_cumprod=ALPHAS_CUMPROD, obs_shape=OBS_SHAPE, shift=jnp.ones(2))


def test_x0_guidance_checks_its_alphas_cumprod_with_or_without_shift(random_classifier):
  """x0 guidance always needs the schedule's alpha-bar (its x0 estimate divides by it): a (K,) array
  is checked whether or not ``shift`` is given."""
  apply, params, _, _ = random_classifier
  eps_fn = lambda x, k, cond: jnp.zeros_like(x)
  for shift in (None, 0.1):
    with pytest.raises(ValueError, match=r"alphas_cumprod must be \(K,\)"):
      make_x0_guidance(apply, params, 0.1, 0.1, eps_fn=eps_fn, alphas_cumprod=np.ones((2, 3), np.float32),
                       obs_shape=OBS_SHAPE, shift=shift)


def test_options_are_keyword_only():
  """The objective's forms, x0 guidance's model and schedule, and the scaling's options are passed
  by name only: a positional argument in their place is refused, so a call cannot bind a weight or a
  form to the wrong parameter."""
  from ppguide_jax.guidance import steer
  logits = jnp.zeros((2, 3))
  np.testing.assert_allclose(guidance_objective(logits, 0.1, 0.2, attraction="log_p", repulsion="log_p"),
                             guidance_objective(logits, 0.1, 0.2))
  with pytest.raises(TypeError):
    guidance_objective(logits, 0.1, 0.2, "log_p")
  g, acp = jnp.ones((2, 4, 1)), jnp.linspace(0.99, 0.01, 10)
  apply, eps_fn = lambda p, o, a, k: jnp.zeros((a.shape[0], 3)), lambda x, k, c: x
  make_x0_guidance(apply, {}, 0.1, 0.2, eps_fn=eps_fn, alphas_cumprod=acp, obs_shape=(2, 3))
  with pytest.raises(TypeError):
    make_x0_guidance(apply, {}, 0.1, 0.2, eps_fn, alphas_cumprod=acp, obs_shape=(2, 3))
  np.testing.assert_allclose(steer._scale(g, 3, shift=None, scale_by_sigma=False, alphas_cumprod=acp), -g)  # ascent
  with pytest.raises(TypeError):
    steer._scale(g, 3, None, False, acp)
