"""Gated-attention MIL: masking invariances, attention normalisation, and a learning test."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax.mil.bags import Bags
from ppguide_jax.mil.model import GatedAttentionMIL, masked_softmax
from ppguide_jax.mil.train import MILConfig, bag_loss, fit_mil, mil_attention, mil_predict, train_mil
from ppguide_jax.sections import RunConfig

T_O, OBS_DIM, T_P, ACT_DIM = 2, 3, 4, 2


def _random_bags(key, n, l, lengths):
  key_o, key_a, key_s = jax.random.split(key, 3)
  mask = np.arange(l)[None, :] < np.asarray(lengths)[:, None]
  return Bags(obs_chunks=jax.random.normal(key_o, (n, l, T_O, OBS_DIM)),
              act_chunks=jax.random.normal(key_a, (n, l, T_P, ACT_DIM)),
              mask=jnp.asarray(mask),
              success=jax.random.bernoulli(key_s, 0.5, (n,)))


@pytest.fixture(scope="module")
def model_and_params():
  model = GatedAttentionMIL(encoder_dims=(32, 16), attention_dim=8)
  bags = _random_bags(jax.random.key(0), 1, 3, [3])
  params = jax.jit(model.init)(jax.random.key(1), bags.obs_chunks, bags.act_chunks, bags.mask)
  # Jitted: eager op-by-op dispatch is slower on CPU than one compile per shape.
  return jax.jit(model.apply), params


@pytest.mark.parametrize("extra", [1, 3, 17])
def test_padding_changes_nothing(model_and_params, extra):
  apply, params = model_and_params
  bags = _random_bags(jax.random.key(2), 4, 6, [6, 4, 1, 3])
  logits, att = apply(params, bags.obs_chunks, bags.act_chunks, bags.mask)
  # Extra padded slots filled with garbage, including huge values and NaN.
  junk_o = jnp.full((4, extra, T_O, OBS_DIM), 1e6).at[:, 0].set(jnp.nan)
  junk_a = jax.random.normal(jax.random.key(3), (4, extra, T_P, ACT_DIM)) * 1e3
  padded = Bags(obs_chunks=jnp.concatenate([bags.obs_chunks, junk_o], 1),
                act_chunks=jnp.concatenate([bags.act_chunks, junk_a], 1),
                mask=jnp.concatenate([bags.mask, jnp.zeros((4, extra), bool)], 1),
                success=bags.success)
  logits_p, att_p = apply(params, padded.obs_chunks, padded.act_chunks, padded.mask)
  np.testing.assert_allclose(logits_p, logits, rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(att_p[:, :6], att, rtol=1e-6, atol=1e-7)
  assert np.all(np.asarray(att_p[:, 6:]) == 0.0)


def test_permuting_instances_permutes_attention(model_and_params):
  apply, params = model_and_params
  bags = _random_bags(jax.random.key(4), 3, 7, [7, 5, 2])
  logits, att = apply(params, bags.obs_chunks, bags.act_chunks, bags.mask)
  perm = np.asarray(jax.random.permutation(jax.random.key(5), 7))
  logits_p, att_p = apply(params, bags.obs_chunks[:, perm], bags.act_chunks[:, perm],
                                bags.mask[:, perm])
  np.testing.assert_allclose(att_p, att[:, perm], rtol=1e-6, atol=1e-7)
  np.testing.assert_allclose(logits_p, logits, rtol=1e-6, atol=1e-6)


def test_attention_is_a_distribution_over_valid_instances(model_and_params):
  apply, params = model_and_params
  bags = _random_bags(jax.random.key(6), 4, 5, [5, 3, 1, 0])
  logits, att = apply(params, bags.obs_chunks, bags.act_chunks, bags.mask)
  att, mask = np.asarray(att), np.asarray(bags.mask)
  np.testing.assert_allclose(att.sum(-1)[:3], 1.0, rtol=1e-6)
  assert np.all(att[~mask] == 0.0)
  assert np.all(att[mask] > 0.0)
  assert att[3].sum() == 0.0  # the all-masked bag: zeros, not NaN
  assert np.isfinite(np.asarray(logits)).all()


def _reference_forward(params, obs_chunks, act_chunks, mask):
  """Ilse et al.'s gated attention in numpy (float64) from the model's own parameters:
  a = softmax_valid(w^T (tanh(V h) * sigmoid(U h))), logit = c^T (sum_t a_t h_t)."""
  p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
  n, l = mask.shape
  h = np.concatenate([np.asarray(obs_chunks).reshape(n, l, -1), np.asarray(act_chunks).reshape(n, l, -1)], -1)
  for i in range(len([k for k in p if k.startswith("encoder_")])):
    h = np.maximum(h @ p[f"encoder_{i}"]["kernel"] + p[f"encoder_{i}"]["bias"], 0.0)
  gate_v = np.tanh(h @ p["attention_V"]["kernel"] + p["attention_V"]["bias"])
  gate_u = 1.0 / (1.0 + np.exp(-(h @ p["attention_U"]["kernel"] + p["attention_U"]["bias"])))
  scores = ((gate_v * gate_u) @ p["attention_w"]["kernel"] + p["attention_w"]["bias"])[..., 0]
  mask = np.asarray(mask)
  e = np.where(mask, np.exp(scores - np.where(mask, scores, -np.inf).max(-1, keepdims=True)), 0.0)
  att = e / e.sum(-1, keepdims=True)
  pooled = np.einsum("nl,nld->nd", att, h)
  return (pooled @ p["classifier"]["kernel"] + p["classifier"]["bias"])[..., 0], att


def test_gated_attention_matches_a_numpy_reference(model_and_params):
  apply, params = model_and_params
  bags = _random_bags(jax.random.key(11), 4, 6, [6, 4, 1, 3])
  # Larger-than-init gate weights, so that a swapped or dropped gate changes the scores clearly.
  params = jax.tree_util.tree_map_with_path(
      lambda path, a: a * 3.0 if "attention" in jax.tree_util.keystr(path) else a, params)
  logits, att = apply(params, bags.obs_chunks, bags.act_chunks, bags.mask)
  ref_logits, ref_att = _reference_forward(params, bags.obs_chunks, bags.act_chunks, bags.mask)
  np.testing.assert_allclose(att, ref_att, rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(logits, ref_logits, rtol=1e-5, atol=1e-6)
  # The attention is not near-uniform (else a wrong gate could still match): the scores spread.
  assert np.abs(ref_att[0] - 1 / 6).max() > 0.02, ref_att[0]


def test_masked_softmax_gradient_is_finite_for_empty_rows():
  scores = jnp.array([[1.0, 2.0, 3.0], [0.5, -1.0, 0.0]])
  mask = jnp.array([[True, False, True], [False, False, False]])
  g = jax.grad(lambda s: jnp.sum(masked_softmax(s, mask) * jnp.arange(3.0)))(scores)
  assert np.isfinite(np.asarray(g)).all()
  assert np.all(np.asarray(g)[~np.asarray(mask)] == 0.0)


def _planted_bags(key, n=96, l=10):
  """One planted instance per bag decides the label; the rest is label-independent noise.

  The planted instance carries +2 (success) or -2 (failure) on action channel 0; all other
  instances have N(0, 0.5^2) there, and every other feature is N(0, 1) noise.
  """
  key_len, key_pos, key_lab, key_o, key_a = jax.random.split(key, 5)
  lengths = np.asarray(jax.random.randint(key_len, (n,), 5, l + 1))
  pos = np.floor(np.asarray(jax.random.uniform(key_pos, (n,))) * lengths).astype(int)
  success = np.asarray(jax.random.bernoulli(key_lab, 0.5, (n,)))
  obs = np.asarray(jax.random.normal(key_o, (n, l, T_O, OBS_DIM)))
  act = np.array(jax.random.normal(key_a, (n, l, T_P, ACT_DIM)))
  act[..., 0] *= 0.5
  act[np.arange(n), pos, :, 0] = np.where(success, 2.0, -2.0)[:, None]
  mask = np.arange(l)[None, :] < lengths[:, None]
  return Bags(jnp.asarray(obs), jnp.asarray(act), jnp.asarray(mask), jnp.asarray(success)), pos


def test_training_attends_to_the_planted_instance():
  bags, pos = _planted_bags(jax.random.key(7))
  cfg = MILConfig(encoder_dims=(64,), attention_dim=32, num_steps=300, batch_size=32)
  params, losses = train_mil(jax.random.key(8), bags, cfg, learning_rate=3e-3)
  losses = np.asarray(losses)
  assert losses.shape == (300,) and np.isfinite(losses).all()
  logits, att = mil_predict(params, bags, cfg)
  np.testing.assert_array_equal(mil_attention(params, bags, cfg), att)
  att = np.asarray(att)
  planted = att[np.arange(len(pos)), pos]
  uniform = 1.0 / np.asarray(bags.mask).sum(-1)
  # Uniform attention would give the planted instance 1/n_valid (0.1 to 0.2); we require the
  # trained model to give it > 0.7 of the mass on average (measured 0.93) and the argmax in
  # >= 90% of bags (measured 100%).
  assert planted.mean() > 0.7, (planted.mean(), uniform.mean())
  assert np.mean(att.argmax(-1) == pos) >= 0.9
  assert np.mean((np.asarray(logits) > 0) == np.asarray(bags.success)) >= 0.95


def test_bad_inputs_raise():
  bags, _ = _planted_bags(jax.random.key(10), n=4, l=6)
  cfg = MILConfig(encoder_dims=(8,), attention_dim=4, num_steps=2)
  key = jax.random.key(0)
  with pytest.raises(ValueError, match="obs_chunks"):
    train_mil(key, bags.replace(obs_chunks=bags.obs_chunks[:, :5]), cfg)
  with pytest.raises(ValueError, match="success"):
    train_mil(key, bags.replace(success=bags.success[:3]), cfg)
  with pytest.raises(ValueError, match="act_chunks.*NaN"):
    train_mil(key, bags.replace(act_chunks=bags.act_chunks.at[0, 0, 0, 0].set(jnp.nan)), cfg)
  with pytest.raises(ValueError, match="steps"):
    train_mil(key, bags, MILConfig(num_steps=0))
  with pytest.raises(ValueError, match="learning_rate"):
    train_mil(key, bags, cfg, learning_rate=0.0)
  with pytest.raises(ValueError, match="learning_rate"):
    train_mil(key, bags, cfg, learning_rate=-1e-3)
  # NaN in padding is fine (padding never reaches the model); this also runs full-batch mode.
  padded = bags.replace(mask=bags.mask.at[0, -1].set(False),
                        obs_chunks=bags.obs_chunks.at[0, -1].set(jnp.nan))
  params, losses = train_mil(key, padded, cfg)
  assert losses.shape == (2,) and np.isfinite(np.asarray(losses)).all()


def _random_label_bags(key, n):
  """Bags whose labels no feature predicts: held-out loss can only get worse with training."""
  bags, _ = _planted_bags(key, n=n, l=6)
  flip = np.asarray(jax.random.bernoulli(jax.random.fold_in(key, 1), 0.5, (n,)))
  return bags.replace(success=jnp.asarray(flip))


def test_fit_mil_tracks_held_out_loss_and_selects_its_best_step():
  train = _random_label_bags(jax.random.key(20), 64)
  val = _random_label_bags(jax.random.key(21), 32)
  cfg = MILConfig(encoder_dims=(32,), attention_dim=16, num_steps=200)
  key = jax.random.key(22)
  last, hist = fit_mil(key, train, cfg, val_bags=val, learning_rate=3e-3)
  base_params, base_losses = train_mil(key, train, cfg, learning_rate=3e-3)
  # Held-out bags are never trained on: the last parameters and the training curve are those
  # of training without them.
  np.testing.assert_array_equal(np.asarray(hist.train_loss), np.asarray(base_losses))
  for a, b in zip(jax.tree.leaves(last), jax.tree.leaves(base_params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  val_curve = np.asarray(hist.val_loss)
  assert val_curve.shape == (200,) and np.isfinite(val_curve).all()
  assert int(hist.selected_step) == 200
  # Random labels: the MIL memorises (training loss falls) while the held-out loss rises.
  assert np.asarray(hist.train_loss)[-1] < 0.3
  assert val_curve[-1] > val_curve.min() + 0.2
  def val_loss_of(params):
    logits, _ = mil_predict(params, val, cfg)
    return float(bag_loss(logits, val.success, val.mask))
  np.testing.assert_allclose(val_loss_of(last), val_curve[-1], rtol=1e-4)
  best, hist_b = fit_mil(key, train, cfg, val_bags=val, select="best_val", learning_rate=3e-3)
  np.testing.assert_array_equal(np.asarray(hist_b.val_loss), val_curve)
  assert int(hist_b.best_step) == int(np.argmin(val_curve))
  assert int(hist_b.selected_step) == int(hist_b.best_step) + 1 < 200
  np.testing.assert_allclose(val_loss_of(best), val_curve.min(), rtol=1e-4)


def test_fit_mil_bad_select_and_val_bags_raise():
  bags, _ = _planted_bags(jax.random.key(10), n=4, l=6)
  cfg = MILConfig(encoder_dims=(8,), attention_dim=4, num_steps=2)
  key = jax.random.key(0)
  with pytest.raises(ValueError, match="select"):
    fit_mil(key, bags, cfg, val_bags=bags, select="best")
  with pytest.raises(ValueError, match="best_val.*val_bags"):
    fit_mil(key, bags, cfg, select="best_val")
  with pytest.raises(ValueError, match="val_bags.obs_chunks.*NaN"):
    fit_mil(key, bags, cfg, val_bags=bags.replace(obs_chunks=bags.obs_chunks.at[0, 0, 0, 0].set(jnp.nan)))
  with pytest.raises(ValueError, match="val_bags instances"):
    fit_mil(key, bags, cfg, val_bags=bags.replace(obs_chunks=bags.obs_chunks[:, :, :1], ))
  _, hist = fit_mil(key, bags, cfg)
  assert np.isnan(np.asarray(hist.val_loss)).all() and int(hist.selected_step) == 2


def test_mil_split_is_seeded_disjoint_and_complete():
  from ppguide_jax.pipeline.mil import mil_split
  key = jax.random.key(3)
  train, val = mil_split(50, 0.2, key)
  assert val.size == 10 and train.size == 40
  np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(50))
  again = mil_split(50, 0.2, key)
  np.testing.assert_array_equal(again[0], train)
  np.testing.assert_array_equal(again[1], val)
  other = mil_split(50, 0.2, jax.random.key(4))
  assert not np.array_equal(other[1], val)
  # No hold-out at 0; never every bag held out.
  assert mil_split(50, 0.0, key)[1].size == 0
  tr, va = mil_split(2, 0.9, key)
  assert tr.size == 1 and va.size == 1


def test_mil_split_keeps_an_episode_seed_on_one_side():
  """The rollouts' bags of one seed (5 checkpoints x 10 seeds, bag i = seed i % 10) share their
  initial state: the split holds out whole seeds, 2 of 10 at 0.2; without groups it splits bags
  as before (the grouped split with one group per bag is the same split)."""
  from ppguide_jax.pipeline.mil import mil_split
  key = jax.random.key(3)
  seeds = np.arange(50) % 10
  train, val = mil_split(50, 0.2, key, groups=seeds)
  assert val.size == 10 and train.size == 40
  assert not set(seeds[train]) & set(seeds[val]) and len(set(seeds[val])) == 2
  np.testing.assert_array_equal(np.sort(np.concatenate([train, val])), np.arange(50))
  ungrouped = mil_split(50, 0.2, key)
  one_each = mil_split(50, 0.2, key, groups=np.arange(50))
  np.testing.assert_array_equal(ungrouped[1], one_each[1])
  # An ungrouped split of the same bags mixes seeds (what the grouping prevents).
  assert set(seeds[ungrouped[0]]) & set(seeds[ungrouped[1]])


@pytest.mark.parametrize("signal", [False, True])
def test_stage_mil_held_out_accuracy_measures_generalisation(tmp_path, signal):
  """Random labels: the MIL memorises its training bags but the held-out accuracy stays low;
  labels carried by one instance's feature: the held-out accuracy is high too."""
  from ppguide_jax import checkpoint
  from ppguide_jax.config import base_config
  from ppguide_jax.pipeline.mil import stage_mil
  rng = np.random.default_rng(0)
  n, l = 160, 6
  obs = rng.normal(size=(n, l, 2, 4)).astype(np.float32)
  act = rng.normal(size=(n, l, 16, 2)).astype(np.float32)
  success = rng.random(n) < 0.5
  if signal:
    obs[:, 2, :, 0] = np.where(success, 3.0, -3.0)[:, None]
  mask = np.ones((n, l), bool)
  rollouts = tmp_path / "rollouts"
  rollouts.mkdir()
  checkpoint.save_arrays(str(rollouts / "bags.npz"),
                         {"obs_chunks": obs, "act_chunks": act, "mask": mask, "success": success})
  cfg = base_config("square", "ci")
  cfg.mil.num_steps, cfg.mil.val_fraction = 400, 0.25
  out = tmp_path / "mil"
  out.mkdir()
  summary = stage_mil(RunConfig.of(cfg), str(rollouts), str(out))
  assert summary["num_val_bags"] == 40
  assert summary["select"] == "last" and summary["selected_step"] == 400
  assert 1 <= summary["val_loss_min_step"] <= 400 and summary["val_loss_min"] <= summary["val_loss"] + 1e-5
  assert summary["train_bag_accuracy"] >= 0.95
  if signal:
    assert summary["val_bag_accuracy"] >= 0.85
  else:
    assert summary["val_bag_accuracy"] <= 0.7
  saved = checkpoint.load_arrays(str(out / "attention.npz"))
  assert saved["attention"].shape == (n, l) and saved["val_index"].shape == (40,)
  assert saved["val_loss"].shape == (400,)
  np.testing.assert_allclose(saved["val_loss"][-1], summary["val_loss"], rtol=1e-4)


def test_stage_mil_warns_about_too_few_bags_of_one_outcome(tmp_path, capsys):
  from ppguide_jax import checkpoint
  from ppguide_jax.config import base_config
  from ppguide_jax.pipeline.mil import stage_mil
  rng = np.random.default_rng(1)
  n, l = 48, 4
  success = np.zeros(n, bool)
  success[:3] = True  # 3 successful bags of 48, as a weak smoke policy gives
  rollouts = tmp_path / "rollouts"
  rollouts.mkdir()
  checkpoint.save_arrays(str(rollouts / "bags.npz"), {
      "obs_chunks": rng.normal(size=(n, l, 2, 4)).astype(np.float32),
      "act_chunks": rng.normal(size=(n, l, 16, 2)).astype(np.float32), "mask": np.ones((n, l), bool),
      "success": success})
  cfg = base_config("square", "ci")
  cfg.mil.num_steps, cfg.mil.val_fraction = 20, 0.2
  out = tmp_path / "mil"
  out.mkdir()
  summary = stage_mil(RunConfig.of(cfg), str(rollouts), str(out))
  captured = capsys.readouterr()
  text = captured.out + captured.err
  assert "only 3 of 48 rollout bags are successful: too few" in text
  if summary["val_majority_accuracy"] >= 1.0:  # the held-out bags are all failures
    assert "all have one label" in text and "memorised" not in text


def test_masked_softmax_is_stable_for_large_scores_and_batched_rows():
  """The row maximum is subtracted before the exponential (scores near 1000 give exp overflow
  otherwise, with or without a masked entry in the row), over the last axis of any batch shape."""
  scores = jnp.array([[1000.0, 999.0, 5.0], [-1000.0, -1001.0, 0.0]])
  mask = jnp.array([[True, True, False], [True, True, True]])
  want = np.array([[1.0, np.exp(-1.0), 0.0], [np.exp(-1000.0), np.exp(-1001.0), 1.0]])
  want /= want.sum(-1, keepdims=True)
  got = np.asarray(masked_softmax(scores, mask))
  assert np.isfinite(got).all()
  np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-30)
  rng = np.random.default_rng(0)
  s3 = rng.normal(size=(2, 3, 4)).astype(np.float32)
  m3 = rng.random((2, 3, 4)) < 0.7
  m3[..., 0] = True
  e = np.where(m3, np.exp(s3 - np.where(m3, s3, -np.inf).max(-1, keepdims=True)), 0.0)
  np.testing.assert_allclose(np.asarray(masked_softmax(jnp.asarray(s3), jnp.asarray(m3))),
                             e / e.sum(-1, keepdims=True), rtol=1e-5, atol=1e-7)


def test_model_refuses_chunks_of_another_bag_shape_or_rank(model_and_params):
  """Each chunk array must be (N, L, T, dim): a wrong L at the right rank, or the right (N, L) at
  another rank, is refused naming the array."""
  apply, params = model_and_params
  b = _random_bags(jax.random.key(2), 2, 3, [3, 2])
  bad = {"obs_chunks": (b.obs_chunks[:, :2], b.obs_chunks.reshape(2, 3, -1)),
         "act_chunks": (b.act_chunks[:, :2], b.act_chunks.reshape(2, 3, -1))}
  for name, arrays in bad.items():
    for a in arrays:
      args = {"obs_chunks": b.obs_chunks, "act_chunks": b.act_chunks, "mask": b.mask}
      args[name] = a
      with pytest.raises(ValueError, match=f"{name} has shape"):
        apply(params, **args)
