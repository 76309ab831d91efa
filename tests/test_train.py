"""Training: EMA schedule, checkpoint series, resume, and a toy learning test.

The trainings (the toy policy and its rerun, the interrupted and resumed short run) run in one
process of their own, tests/helpers/train_toy.py; the tests read and sample their checkpoints."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.diffusion.train import TrainConfig, ema_decay, policy_params_like

from helpers.sweep import ROOT, full_compile_env
from helpers.train_toy import CENTER, POLICY, SLOPE


def test_ema_decay_matches_reference_schedule():
  cfg = TrainConfig()
  d = np.asarray(jax.vmap(lambda s: ema_decay(s, cfg))(jnp.array([0, 1, 2, 11, 10 ** 7])))
  # DP's EMAModel: step n -> max(0, n - 1); 0 -> decay 0; else 1 - (1 + n')^-0.75 capped at 0.9999.
  np.testing.assert_allclose(d, [0.0, 0.0, 1 - 2 ** -0.75, 1 - 11 ** -0.75, 0.9999], rtol=1e-6)


def test_bad_train_config():
  with pytest.raises(ValueError, match="learning_rate"):
    TrainConfig(learning_rate=-1e-4)
  with pytest.raises(ValueError, match="checkpoint_epochs"):
    TrainConfig(num_epochs=10, checkpoint_epochs=(20,))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The helper's trainings (without the test workers' cheaper-compile flags): its folder and runs.json."""
  out = tmp_path_factory.mktemp("train")
  proc = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "helpers", "train_toy.py"), str(out)],
                        cwd=ROOT, env=full_compile_env(), capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
  with open(out / "runs.json") as f:
    return out, json.load(f)


@pytest.fixture(scope="module")
def trained(runs):
  out, record = runs
  return DiffusionPolicy(POLICY), str(out / "toy"), record["toy_epochs"]


def test_toy_policy_covers_both_modes(trained):
  policy, ckpt, epochs = trained
  assert epochs == [20, 40]
  params = checkpoint.restore(os.path.join(ckpt, "series"), 40, policy_params_like(policy))
  # Held-out conditions; 400 samples each.
  for o in (-0.8, 0.0, 0.6):
    obs = jnp.full((400, 1, 1), o)
    a = np.asarray(policy.act_batch(params, obs, jax.random.key(int(10 * o) + 5)))[:, 0]
    centers = np.stack([CENTER + o * SLOPE, -CENTER + o * SLOPE])
    dist = np.linalg.norm(a[:, None, :] - centers[None], axis=-1)
    mode = dist.argmin(1)
    # Tolerances: each mode holds 30-70% of samples (true 50%, n = 400: 3 sigma = 7.5%, plus
    # model error); samples lie within 0.15 of their mode centre on average (true noise 0.05*sqrt(2)*E|z|
    # = 0.063); each mode's mean is within 0.1 of the true centre (held-out statistics).
    frac = mode.mean()
    assert 0.3 < frac < 0.7, (o, frac)
    assert dist.min(1).mean() < 0.15, (o, dist.min(1).mean())
    for k in (0, 1):
      np.testing.assert_allclose(a[mode == k].mean(0), centers[k], atol=0.1)


def test_rerun_does_not_redo_epochs(runs):
  assert runs[1]["toy_rerun_epochs"] == []


def test_interrupted_training_resumes_to_identical_weights(runs):
  """The short run killed in epoch 4 keeps its epoch-3 checkpoint, resumes at epoch 4 and ends with
  the uninterrupted run's weights."""
  out, record = runs
  assert record["full_epochs"] == [3, 6] and record["cut_after_kill"] == [3]
  assert record["resumed_epochs"] == list(range(4, 7))
  policy = DiffusionPolicy(POLICY)
  like = policy_params_like(policy)
  a = checkpoint.restore(str(out / "full" / "series"), 6, like)
  b = checkpoint.restore(str(out / "cut" / "series"), 6, like)
  jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6), a, b)


def test_missing_and_corrupt_checkpoints(trained, tmp_path):
  policy, ckpt, _ = trained
  like = policy_params_like(policy)
  with pytest.raises(checkpoint.CheckpointError, match="no checkpoint for step 30"):
    checkpoint.restore(os.path.join(ckpt, "series"), 30, like)
  import shutil
  bad = tmp_path / "series"
  shutil.copytree(os.path.join(ckpt, "series"), bad)
  for root, _, files in os.walk(bad / "40"):
    for f in files:
      p = os.path.join(root, f)
      if os.path.getsize(p) > 1000:
        with open(p, "r+b") as fh:
          fh.truncate(100)
  with pytest.raises(checkpoint.CheckpointError, match="cannot read checkpoint step 40"):
    checkpoint.restore(str(bad), 40, like)
