"""Labels from branch outcomes (stage branch_labels): known answers on synthetic branch arrays."""
import numpy as np
import pytest

from ppguide_jax.mil.relabel import FR, IR, SR
from ppguide_jax.pipeline.branch_labels import branch_labels


def test_decisive_candidate_is_sr_and_its_opposite_fr():
  # 3 states x 4 candidates x 4 continuations. State 0: candidate 2 always succeeds, candidate 0
  # always fails, the others half the time (state mean 0.5). State 1: all succeed (nothing to
  # learn). State 2: all fail.
  s = np.zeros((3, 4, 4), bool)
  s[0, 1, :2] = s[0, 3, :2] = True
  s[0, 2] = True
  s[1] = True
  labels = branch_labels(s, margin=0.25)
  np.testing.assert_array_equal(labels[0], [FR, IR, SR, IR])
  np.testing.assert_array_equal(labels[1], [IR] * 4)
  np.testing.assert_array_equal(labels[2], [IR] * 4)
  # The margin is strict: at 0.5 the decisive pair (deviations exactly +-0.5) is no longer labelled.
  np.testing.assert_array_equal(branch_labels(s, margin=0.5)[0], [IR] * 4)


def test_no_action_effect_gives_few_labels_and_shuffles_keep_the_counts_balanced():
  """Coin-flip outcomes independent of the candidate (no effect): SR and FR appear only through
  continuation noise, in equal numbers in expectation, and a larger margin removes them."""
  rng = np.random.default_rng(0)
  s = rng.random((2000, 8, 2)) < 0.5
  labels = branch_labels(s, margin=0.25)
  sr, fr = np.sum(labels == SR), np.sum(labels == FR)
  assert abs(sr - fr) < 4 * np.sqrt(sr + fr)
  assert not np.isin(branch_labels(s, margin=0.99), (SR, FR)).any()


@pytest.mark.parametrize("margin", [0.0, 0.25])
def test_labels_follow_the_rate_not_the_index(margin):
  rng = np.random.default_rng(1)
  s = rng.random((50, 6, 4)) < rng.random((50, 6, 1))
  perm = rng.permutation(6)
  np.testing.assert_array_equal(branch_labels(s[:, perm], margin), branch_labels(s, margin)[:, perm])


@pytest.mark.slow  # ~18 s: three classifier trainings
def test_stage_learns_a_decisive_action_and_ranks_held_out_states(tmp_path):
  """A synthetic branches.npz whose candidates succeed when their first action coordinate is
  positive: the stage's classifier, scored out of fold (states split by episode), ranks the
  held-out states' candidates well above chance; the same outcomes shuffled within each state
  (no action effect) give an AUC interval that contains 0.5."""
  import importlib.util
  import json
  import os

  from ppguide_jax import checkpoint, envs
  from ppguide_jax.diffusion.policy import DiffusionPolicy
  from ppguide_jax.pipeline.adapters import policy_config
  from ppguide_jax.pipeline.branch_labels import stage_branch_labels
  from ppguide_jax.sections import RunConfig

  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  spec = importlib.util.spec_from_file_location("fork_cfg", os.path.join(root, "configs", "fork.py"))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  c = mod.get_config("ci")
  c.classifier.num_steps = 150
  cfg = RunConfig.of(c)
  env = envs.make_env("fork")
  policy = DiffusionPolicy(policy_config(cfg, env))
  pc = policy.config
  rng = np.random.default_rng(0)
  s, n, r = 96, 8, 2
  obs = rng.normal(size=(s, pc.obs_horizon, pc.obs_dim)).astype(np.float32)
  cands = rng.normal(size=(s, n, pc.pred_horizon, pc.act_dim)).astype(np.float32)
  good = cands[..., 0].mean(-1) > 0
  succ = np.repeat(good[..., None], r, -1) & (rng.random((s, n, r)) < 0.9)
  results = {}
  for name, outcome in (("effect", succ), ("shuffled", np.stack([o[rng.permutation(n)] for o in succ]))):
    bdir, out = tmp_path / name / "branches", tmp_path / name / "out"
    bdir.mkdir(parents=True), out.mkdir(parents=True)
    checkpoint.save_arrays(str(bdir / "branches.npz"), {"success": outcome, "obs": obs, "cand_chunks": cands,
                                                        "bag": np.arange(s) // 2})
    results[name] = stage_branch_labels(cfg, policy, str(bdir), str(out))
    labels = np.load(out / "labels.npz")
    # No state is scored by a classifier that trained on its episode: the folds split the episodes.
    fold, bag = labels["fold"], np.arange(s) // 2
    assert all(len(set(fold[bag == b])) == 1 for b in np.unique(bag))
    assert os.path.exists(out / "branch_guide.msgpack")
  auc = results["effect"]["auc_out_of_fold"]
  assert auc["lo"] > 0.7, auc
  null = results["shuffled"]["auc_out_of_fold"]
  assert null["lo"] < 0.5 < null["hi"], null
  json.dumps(results)  # the summary is JSON (the stage record)
