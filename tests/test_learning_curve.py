"""Learning curves of the guides on branch outcomes (pipeline.learning_curve), on synthetic branch
arrays whose answer is known: a decisive candidate feature, and none."""
import jax
import numpy as np
import pytest

from ppguide_jax.analysis.branch_stats import within_state_auc
from ppguide_jax.guidance.classifier import GuideTrainConfig
from ppguide_jax.pipeline import learning_curve as lc

E, PER, N, R = 60, 3, 4, 4  # episodes, states per episode, candidates, continuations


def _arrays(decisive: bool, seed: int = 0) -> dict:
  """S = E x PER states; candidate n's first action sets its continuation success (0.9 if > 0, else
  0.1) when ``decisive``, else every candidate succeeds at 0.5."""
  rng = np.random.default_rng(seed)
  s = E * PER
  cands = rng.normal(size=(s, N, 4, 1)).astype(np.float32)
  p = np.where(cands[:, :, 0, 0] > 0, 0.9, 0.1) if decisive else np.full((s, N), 0.5)
  return {"obs": rng.normal(size=(s, 2, 2)).astype(np.float32), "cand_chunks": cands,
          "success": rng.random((s, N, R)) < p[..., None], "bag": np.repeat(np.arange(E) * 7 + 3, PER), "p": p}


def _setup(steps: int = 150) -> lc.CurveSetup:
  small = GuideTrainConfig(hidden_dims=(16, 16), step_embed_dim=0, steps=steps, batch_size=64, imbalance="none",
                           noise_actions=False)
  return lc.CurveSetup(value_config=small, label_config=small, alphas_cumprod=np.ones(1, np.float32),
                       learning_rate=3e-3, label_margin=0.25)


def test_the_split_is_by_episode_and_a_larger_size_takes_a_superset():
  a = _arrays(True)
  del a["p"]
  split = lc.episode_split(a["bag"], jax.random.key(0))
  for part in (1, 2):  # no state of a validation or test episode is a training state
    assert not np.isin(a["bag"][split == part], a["bag"][split == 0]).any()
  assert not np.isin(a["bag"][split == 1], a["bag"][split == 2]).any()
  n_ep = [np.unique(a["bag"][split == i]).size for i in range(3)]
  assert n_ep == [30, 12, 18]  # 50% / 20% / 30% of 60 episodes
  small = lc.training_subset(a["bag"], split, 10, jax.random.key(1))
  big = lc.training_subset(a["bag"], split, 40, jax.random.key(1))
  assert 10 <= small.sum() < 10 + PER and 40 <= big.sum() < 40 + PER and (big >= small).all()
  assert (split[big] == 0).all()
  assert lc.training_subset(a["bag"], split, 10 ** 6, jax.random.key(1)).sum() == (split == 0).sum()
  with pytest.raises(ValueError, match="at least 3 episodes"):
    lc.episode_split(np.zeros(5, int), jax.random.key(0))


def test_a_decisive_candidate_feature_is_learnt_and_no_feature_stays_at_chance():
  """Decisive: with the most states both guides rank held-out candidates (AUC interval above 0.5,
  within 0.05 of the oracle that scores by the true success probability: pairs of two candidates
  of the same probability are coin flips for any scorer); the curve's sizes are capped at the
  training states. Null: every interval covers 0.5."""
  sizes = (9, 10 ** 4)
  arrays = _arrays(True)
  oracle = float(within_state_auc(arrays.pop("p"), arrays["success"], jax.random.key(9)).auc)
  good = lc.learning_curve(_setup(), arrays, sizes, jax.random.key(2))
  assert good["split"]["test"]["episodes"] == 18 and good["split"]["train"]["states"] == 90
  rows = {(r["guide"], r["size"]): r for r in good["rows"]}
  for guide in ("value", "branch labels"):
    top = rows[(guide, 10 ** 4)]
    assert top["states"] == 90 and top["lo"] > 0.5 and top["auc"] > oracle - 0.05, (top, oracle)
    assert rows[(guide, 9)]["states"] == 9
  assert 1 <= rows[("value", 10 ** 4)]["steps"] <= 150
  null = _arrays(False, seed=1)
  del null["p"]
  null = lc.learning_curve(_setup(), null, sizes, jax.random.key(3))
  for r in null["rows"]:
    assert r["lo"] <= 0.5 <= r["hi"], r
