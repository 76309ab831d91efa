"""Guide classifier: class-imbalance handling, vmapped training over label sets, noised training."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.guidance.classifier import (GuideClassifier, GuideTrainConfig, _instance_sampler,
                                             class_weights, sinusoidal_embedding,
                                             train_guide_classifiers)
from ppguide_jax.mil.relabel import FR, IR, SR

from helpers.schedules import cosine_alphas_cumprod


def _cosine_alphas_cumprod(num_steps):
  return jnp.asarray(cosine_alphas_cumprod(num_steps), jnp.float32)


def _imbalanced(key, m):
  """IR 92%, SR 4%, FR 4% (IR = 11.5 x (SR + FR)); classes overlap along action channel 0.

  SR ~ N(+1.5, 1), FR ~ N(-1.5, 1), IR ~ N(0, 1) there; every other feature is noise. The
  Bayes rule under the true priors calls SR only above 2.84 (SR recall about 9%); under equal
  priors above 0.75 (recall about 77%).
  """
  key_y, key_o, key_a = jax.random.split(key, 3)
  u = np.asarray(jax.random.uniform(key_y, (m,)))
  y = np.where(u < 0.04, SR, np.where(u < 0.08, FR, IR)).astype(np.int32)
  obs = np.asarray(jax.random.normal(key_o, (m, 1, 2)))
  act = np.array(jax.random.normal(key_a, (m, 2, 1)))
  act[:, 0, 0] += np.where(y == SR, 1.5, np.where(y == FR, -1.5, 0.0))
  return jnp.asarray(obs), jnp.asarray(act), y


# Every imbalance mode trains the same architecture: one jitted apply (one compile) serves all.
_SMALL = GuideClassifier(hidden_dims=(32, 32), step_embed_dim=0)
_small_apply = jax.jit(_SMALL.apply)


def _recalls(params, i, obs, act, y):
  p = jax.tree.map(lambda a: a[i], params)
  pred = np.asarray(_small_apply(p, obs, act).argmax(-1))
  return np.array([np.mean(pred[y == c] == c) for c in (SR, FR, IR)])


@pytest.fixture(scope="module")
def imbalanced_data():
  return _imbalanced(jax.random.key(0), 4000), _imbalanced(jax.random.key(1), 4000)


def test_class_weights_hand_numbers():
  # 1 SR, 1 FR, 5 IR valid (7 in all): weights 7/3, 7/3, 7/15; -1 is ignored.
  w = class_weights(jnp.array([SR, IR, IR, IR, -1, FR, IR, IR]))
  np.testing.assert_allclose(w, [7 / 3, 7 / 3, 7 / 15], rtol=1e-6)
  np.testing.assert_allclose(class_weights(jnp.array([IR, IR, -1])), [0, 0, 1], rtol=1e-6)


@pytest.mark.parametrize("imbalance", ["weighted", "balanced"])
def test_instance_sampler_frequencies(imbalance):
  # 2 ignored rows, 1 SR, 1 FR, 8 IR.
  labels = jnp.array([-1, IR, IR, SR, IR, -1, FR, IR, IR, IR, IR, IR], jnp.int32)
  idx = np.asarray(jax.jit(_instance_sampler(labels, imbalance, 6000))(jax.random.key(0)))
  drawn = np.asarray(labels)[idx]
  assert np.all(drawn >= 0)
  freq = np.bincount(drawn, minlength=3) / len(drawn)
  expected = [1 / 3] * 3 if imbalance == "balanced" else [0.1, 0.1, 0.8]
  np.testing.assert_allclose(freq, expected, atol=0.03)


def test_inverse_frequency_weighting_recovers_sr_fr_recall(imbalanced_data):
  (obs, act, y), (obs_t, act_t, y_t) = imbalanced_data
  swapped = np.where(y == SR, FR, np.where(y == FR, SR, y))
  labels = jnp.asarray(np.stack([y, swapped]))
  recalls = {}
  for mode in ("none", "weighted", "balanced"):
    cfg = GuideTrainConfig(hidden_dims=_SMALL.hidden_dims, step_embed_dim=0, steps=300,
                           batch_size=256, imbalance=mode, noise_actions=False)
    params, losses = train_guide_classifiers(jax.random.key(2), obs, act, labels, cfg,
                                             learning_rate=3e-3)
    assert losses.shape == (2, 300) and np.isfinite(np.asarray(losses)).all()
    assert all(leaf.shape[0] == 2 for leaf in jax.tree.leaves(params))
    recalls[mode] = _recalls(params, 0, obs_t, act_t, y_t)
    # The second classifier of the same vmapped call learnt the swapped labels.
    swapped_t = np.where(y_t == SR, FR, np.where(y_t == FR, SR, y_t))
    np.testing.assert_allclose(_recalls(params, 1, obs_t, act_t, swapped_t), recalls[mode],
                               atol=0.2)
  # Measured (held-out SR / FR / IR recall): none .06/.07/.99, weighted .66/.74/.59,
  # balanced .67/.79/.54 (the price is IR recall, as expected from equal effective priors).
  none, weighted, balanced = recalls["none"], recalls["weighted"], recalls["balanced"]
  assert np.all(none[:2] < 0.25), recalls
  assert np.all(weighted[:2] > 0.5), recalls
  assert np.all(balanced[:2] > 0.5), recalls
  assert np.all(weighted[:2] - none[:2] > 0.35), recalls


def test_noised_training_with_step_input():
  (obs, act, y) = _imbalanced(jax.random.key(3), 512)
  # Row 0 is padding (label -1 in every set) holding NaN: never drawn, so harmless.
  obs, y = obs.at[0, 0, 0].set(jnp.nan), y.copy()
  y[0] = -1
  cfg = GuideTrainConfig(hidden_dims=(16,), step_embed_dim=8, steps=20, batch_size=64)
  params, losses = train_guide_classifiers(jax.random.key(4), obs, act, jnp.asarray(y)[None], cfg,
                                           alphas_cumprod=_cosine_alphas_cumprod(50))
  assert losses.shape == (1, 20) and np.isfinite(np.asarray(losses)).all()
  assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree.leaves(params))
  p = jax.tree.map(lambda a: a[0], params)
  apply = jax.jit(cfg.model().apply)
  logits = apply(p, obs[1:6], act[1:6], jnp.arange(5))
  assert logits.shape == (5, 3) and np.isfinite(np.asarray(logits)).all()
  # k=None means clean chunks, k = 0.
  np.testing.assert_array_equal(jax.jit(lambda p, o, a: cfg.model().apply(p, o, a))(p, obs[1:6], act[1:6]),
                                apply(p, obs[1:6], act[1:6], jnp.zeros(5, jnp.int32)))


def test_sinusoidal_embedding_values():
  e = sinusoidal_embedding(jnp.array([0, 3]), 6)
  freqs = 10000.0 ** (-np.arange(3) / 2)
  np.testing.assert_allclose(e[0], [0, 0, 0, 1, 1, 1], atol=1e-7)
  np.testing.assert_allclose(e[1], np.concatenate([np.sin(3 * freqs), np.cos(3 * freqs)]), rtol=1e-5)


def test_bad_inputs_raise():
  obs, act, y = _imbalanced(jax.random.key(5), 64)
  labels = jnp.asarray(y)[None]
  key = jax.random.key(0)
  clean = GuideTrainConfig(hidden_dims=(8,), step_embed_dim=0, steps=2, batch_size=8, noise_actions=False)
  with pytest.raises(ValueError, match="alphas_cumprod"):
    train_guide_classifiers(key, obs, act, labels, GuideTrainConfig(steps=2))
  with pytest.raises(ValueError, match="labels must be \\(N_z, M\\)"):
    train_guide_classifiers(key, obs, act, labels[:, :10], clean)
  with pytest.raises(ValueError, match="labels must be \\(N_z, M\\)"):
    train_guide_classifiers(key, obs, act, labels[0], clean)
  with pytest.raises(ValueError, match="act must be"):
    train_guide_classifiers(key, obs, act[:10], labels, clean)
  with pytest.raises(ValueError, match="labels must be in"):
    train_guide_classifiers(key, obs, act, labels.at[0, 0].set(3), clean)
  with pytest.raises(ValueError, match="without any valid label"):
    train_guide_classifiers(key, obs, act, jnp.concatenate([labels, -jnp.ones_like(labels)]), clean)
  with pytest.raises(ValueError, match="step_embed_dim"):
    train_guide_classifiers(key, obs, act, labels, GuideTrainConfig(noise_actions=False))
  with pytest.raises(ValueError, match="imbalance"):
    train_guide_classifiers(key, obs, act, labels, GuideTrainConfig(imbalance="focal", noise_actions=False, step_embed_dim=0))
  with pytest.raises(ValueError, match="learning_rate"):
    train_guide_classifiers(key, obs, act, labels, clean, learning_rate=0.0)
  with pytest.raises(ValueError, match="obs has NaN"):
    train_guide_classifiers(key, obs.at[0, 0, 0].set(jnp.nan), act, labels, clean)


def test_classifier_shape_check():
  model = GuideClassifier(hidden_dims=(4,), step_embed_dim=0)
  with pytest.raises(ValueError, match="same B"):
    model.init(jax.random.key(0), jnp.zeros((2, 1, 3)), jnp.zeros((3, 2, 1)))


def test_value_guide_held_out_curve_and_early_stop():
  """The held-out loss curve is the loss of the trained params on the held-out rows; with labels
  that are noise the curve's minimum comes before the end (the guide overfits), with a signal the
  held-out loss falls below the loss of the constant prediction."""
  import dataclasses as dc
  import optax
  from ppguide_jax.guidance.classifier import GuideTrainConfig, train_value_guide
  rng = np.random.default_rng(0)
  m, v = 64, 64
  obs = rng.normal(size=(m + v, 2, 3)).astype(np.float32)
  act = rng.normal(size=(m + v, 4, 2)).astype(np.float32)
  cfg = dc.replace(GuideTrainConfig(), hidden_dims=(64, 64), steps=300, batch_size=32, noise_actions=False,
                   step_embed_dim=0)
  noise = (rng.uniform(size=m + v) < 0.5).astype(np.float32)
  tr, va = slice(0, m), slice(m, m + v)
  params, (train_l, held) = train_value_guide(jax.random.key(0), obs[tr], act[tr], noise[tr], cfg,
                                              val=(obs[va], act[va], noise[va]), learning_rate=3e-3)
  assert held.shape == train_l.shape == (300,)
  logits = cfg.model().apply(params, obs[va], act[va], np.zeros((v,), np.int32))
  y = np.stack([noise[va], 1 - noise[va], 0 * noise[va]], -1)
  np.testing.assert_allclose(held[-1], np.mean(optax.softmax_cross_entropy(logits, y)), rtol=1e-5)
  assert int(np.argmin(held)) < 299 and held[-1] > held.min() + 0.05  # overfits noise: stop early pays
  plain, _ = train_value_guide(jax.random.key(0), obs[tr], act[tr], noise[tr], cfg, learning_rate=3e-3)
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), params, plain)  # val changes nothing else
  signal = (act[:, 0, 0] > 0).astype(np.float32)
  _, (_, held_s) = train_value_guide(jax.random.key(0), obs[tr], act[tr], signal[tr], cfg,
                                     val=(obs[va], act[va], signal[va]), learning_rate=3e-3)
  assert held_s.min() < 0.75 * np.log(2)  # the constant prediction 1/2 scores log 2


def test_noise_aware_classifier_learns_the_bayes_posterior_of_noised_chunks():
  """The noise-aware mode against the exact posterior of the noised chunk it is queried on.

  Balanced classes with action element [0, 0] ~ N(mu_c, 1), mu = (+1.5, -1.5, 0) for (SR, FR, IR),
  every other feature N(0, 1) noise: then x_k[0, 0] | c ~ N(sqrt(abar_k) mu_c, 1) at every k, and
  P(c | x_k) = softmax_c(-(x - sqrt(abar_k) mu_c)^2 / 2). The classifier must match it at a
  clean, a middle and the noisiest step: confident where the classes are apart, near 1/3 where
  the noise has erased them. Training on clean chunks, on the wrong noise level, or without the
  step input cannot match all three.
  """
  from ppguide_jax.guidance.classifier import classifier_mode_config
  num_steps, m = 50, 6000
  abar = _cosine_alphas_cumprod(num_steps)
  mu = np.zeros(3)
  mu[SR], mu[FR] = 1.5, -1.5

  def draw(key, n):
    key_y, key_o, key_a = jax.random.split(key, 3)
    y = np.asarray(jax.random.randint(key_y, (n,), 0, 3))
    obs = np.asarray(jax.random.normal(key_o, (n, 1, 2)))
    act = np.array(jax.random.normal(key_a, (n, 2, 1)))
    act[:, 0, 0] += mu[y]
    return jnp.asarray(obs), jnp.asarray(act), y

  obs, act, y = draw(jax.random.key(20), m)
  cfg = classifier_mode_config("noise_aware", hidden_dims=(32, 32), steps=600, batch_size=256)
  params, _ = train_guide_classifiers(jax.random.key(21), obs, act, jnp.asarray(y)[None], cfg,
                                      alphas_cumprod=abar, learning_rate=3e-3)
  params = jax.tree.map(lambda a: a[0], params)
  apply = jax.jit(cfg.model().apply)
  obs_t, act_t, _ = draw(jax.random.key(22), 2000)
  errors = {}
  for k in (0, 25, num_steps - 1):
    a_k = float(abar[k])
    x_k = np.sqrt(a_k) * np.asarray(act_t) + np.sqrt(1 - a_k) * np.asarray(
        jax.random.normal(jax.random.key(23 + k), act_t.shape))
    logit = -(x_k[:, 0, 0, None] - np.sqrt(a_k) * mu[None]) ** 2 / 2
    bayes = np.exp(logit - logit.max(1, keepdims=True))
    bayes /= bayes.sum(1, keepdims=True)
    p = np.asarray(jax.nn.softmax(apply(params, obs_t, jnp.asarray(x_k, jnp.float32), jnp.full((2000,), k)), -1))
    errors[k] = float(np.abs(p - bayes).sum(1).mean())
  # Mean L1 distance to the posterior, measured: 0.052, 0.056, 0.116 at k = 0, 25, 49; trained on
  # clean chunks 0.057, 0.175, 0.627; without the step input 0.19, 0.27, 0.41.
  assert np.mean(list(errors.values())) < 0.12 and max(errors.values()) < 0.2, errors
