"""Guidance variants: each raises the objective it claims, shift units, x0 guidance, re-ranking."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.guidance.classifier import GuideClassifier
from ppguide_jax.guidance.rerank import classifier_score, rerank_chunk
from ppguide_jax.guidance.steer import guidance_objective, make_guidance, make_x0_guidance

T_O, OBS_DIM, T_P, ACT_DIM, B = 2, 3, 4, 2, 5
OBS_SHAPE = (T_O, OBS_DIM)
ABAR = jnp.asarray(np.cumprod(1 - np.linspace(1e-3, 0.2, 20)), jnp.float32)


@pytest.fixture(scope="module")
def clf():
  model = GuideClassifier(hidden_dims=(16, 16), step_embed_dim=0)
  key_p, key_c, key_x = jax.random.split(jax.random.key(1), 3)
  cond = jax.random.normal(key_c, (B, T_O * OBS_DIM))
  x = jax.random.normal(key_x, (B, T_P, ACT_DIM))
  params = model.init(key_p, cond.reshape(B, *OBS_SHAPE), x)
  return model.apply, params, cond, x


def _objective(apply, params, cond, x, attraction, repulsion, w_sr=0.3, w_fr=1.0):
  logits = apply(params, cond.reshape(B, *OBS_SHAPE), x, jnp.zeros((B,), jnp.int32))
  return np.asarray(guidance_objective(logits, w_sr, w_fr, attraction=attraction, repulsion=repulsion))


@pytest.mark.parametrize("attraction", ["log_p", "neg_log_not_p"])
@pytest.mark.parametrize("repulsion", ["log_p", "log_not_p"])
@pytest.mark.parametrize("shift", [None, 0.05])
def test_guided_step_raises_its_objective(clf, attraction, repulsion, shift):
  apply, params, cond, x = clf
  g = make_guidance(apply, params, 0.3, 1.0, alphas_cumprod=ABAR, obs_shape=OBS_SHAPE,
                    attraction=attraction, repulsion=repulsion, shift=shift)
  k = 7
  delta = g(cond, x, jnp.int32(k))
  # A DDPM step moves x_{k-1} by -c_k * delta_eps (c_k > 0): a small step along -delta_eps.
  h = 1e-3 / float(jnp.sqrt(jnp.mean(delta ** 2)))
  before = _objective(apply, params, cond, x, attraction, repulsion)
  after = _objective(apply, params, cond, x - h * delta, attraction, repulsion)
  assert np.all(after > before)


def test_traced_choices_match_static_ones(clf):
  apply, params, cond, x = clf
  k = jnp.int32(5)
  for rep, flag in (("log_p", False), ("log_not_p", True)):
    static = jax.jit(lambda: make_guidance(apply, params, 0.3, 1.0, obs_shape=OBS_SHAPE, repulsion=rep)(cond, x, k))()
    traced = jax.jit(lambda f, s: make_guidance(apply, params, 0.3, 1.0, alphas_cumprod=ABAR, obs_shape=OBS_SHAPE,
                                                repulsion=f, shift=s)(cond, x, k))(jnp.asarray(flag), jnp.float32(0))
    np.testing.assert_allclose(np.asarray(traced), np.asarray(static), rtol=1e-5, atol=1e-8)


def test_shift_gives_the_stated_rms_change_of_x0(clf):
  apply, params, cond, x = clf
  for k, shift in ((0, 0.05), (9, 0.2), (19, 0.01)):
    delta = make_guidance(apply, params, 0.3, 1.0, alphas_cumprod=ABAR, obs_shape=OBS_SHAPE,
                          repulsion="log_not_p", shift=shift)(cond, x, jnp.int32(k))
    abar = float(ABAR[k])
    dx0 = -np.sqrt(1 - abar) / np.sqrt(abar) * np.asarray(delta)  # x0_hat's change for eps + delta
    np.testing.assert_allclose(np.sqrt(np.mean(dx0 ** 2, axis=(1, 2))), shift, rtol=1e-4)


def test_log_not_p_does_not_saturate_where_p_fr_is_high():
  # One logit direction: P(FR) = sigmoid-like in a; at high P(FR) the paper's gradient vanishes.
  a = jnp.linspace(-2.0, 6.0, 9)
  logits = jnp.stack([jnp.zeros_like(a), a, jnp.zeros_like(a)], -1)
  g_paper = jax.vmap(jax.grad(lambda s: guidance_objective(
      jnp.stack([0.0, s, 0.0])[None], 0.0, 1.0, repulsion="log_p")[0]))(a)
  g_alt = jax.vmap(jax.grad(lambda s: guidance_objective(
      jnp.stack([0.0, s, 0.0])[None], 0.0, 1.0, repulsion="log_not_p")[0]))(a)
  p_fr = jax.nn.softmax(logits, -1)[:, 1]
  assert float(p_fr[-1]) > 0.99
  assert abs(float(g_paper[-1])) < 0.01 and abs(float(g_alt[-1])) > 0.9
  assert np.all(np.asarray(g_paper) < 0) and np.all(np.asarray(g_alt) < 0)  # both repel


def test_x0_guidance_raises_objective_of_x0_and_is_zero_for_action_blind_classifier(clf):
  apply, params, cond, x = clf
  w = jax.random.normal(jax.random.key(3), (T_P, ACT_DIM, T_P, ACT_DIM)) * 0.2
  eps_fn = lambda xx, k, c: jnp.einsum("bta,tauv->buv", xx, w) + 0.1 * jnp.sum(c) * 0  # a toy linear denoiser
  k = 6
  abar = float(ABAR[k])
  g = make_x0_guidance(apply, params, 0.3, 1.0, eps_fn=eps_fn, alphas_cumprod=ABAR, obs_shape=OBS_SHAPE,
                       repulsion="log_not_p")
  delta = g(cond, x, jnp.int32(k))

  def j_of(xx):
    x0 = (xx - np.sqrt(1 - abar) * eps_fn(xx, None, cond)) / np.sqrt(abar)
    return _objective(apply, params, cond, x0, "log_p", "log_not_p")

  h = 1e-3 / float(jnp.sqrt(jnp.mean(delta ** 2)))
  assert np.all(j_of(x - h * delta) > j_of(x))
  blind = lambda p, o, a, kk: apply(p, o, jnp.zeros_like(a), kk)
  for shift in (None, 0.1):
    zero = make_x0_guidance(blind, params, 0.3, 1.0, eps_fn=eps_fn, alphas_cumprod=ABAR, obs_shape=OBS_SHAPE,
                            shift=shift)(cond, x, jnp.int32(k))
    assert np.all(np.asarray(zero) == 0.0)


def test_rerank_picks_the_best_and_n1_is_the_sample(clf):
  apply, params, cond, _ = clf
  sample_fn = lambda c, key: jax.random.normal(key, (c.shape[0], T_P, ACT_DIM))
  score = classifier_score(apply, params, OBS_SHAPE)
  key = jax.random.key(4)
  one = rerank_chunk(sample_fn, score, cond[:1], key, 1)
  np.testing.assert_array_equal(np.asarray(one), np.asarray(sample_fn(cond[:1], key)))
  best = rerank_chunk(sample_fn, score, cond[:1], key, 6)
  cands = sample_fn(jnp.repeat(cond[:1], 6, 0), key)
  s = np.asarray(score(jnp.repeat(cond[:1], 6, 0), cands))
  np.testing.assert_array_equal(np.asarray(best[0]), np.asarray(cands[int(np.argmax(s))]))
  with pytest.raises(ValueError, match="num_candidates"):
    rerank_chunk(sample_fn, score, cond[:1], key, 0)


def test_bad_objective_names():
  with pytest.raises(ValueError, match="repulsion"):
    guidance_objective(jnp.zeros((1, 3)), 0.1, 0.1, repulsion="log(1-p)")
  with pytest.raises(ValueError, match="attraction"):
    guidance_objective(jnp.zeros((1, 3)), 0.1, 0.1, attraction="nope")
