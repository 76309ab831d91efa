"""Training: EMA schedule, checkpoint series, resume, and a toy learning test."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.windows import Windows
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig
from ppguide_jax.diffusion.train import TrainConfig, ema_decay, policy_params_like, train_policy

POLICY = PolicyConfig(obs_dim=1, act_dim=2, obs_horizon=1, pred_horizon=4, action_horizon=2,
                      down_dims=(32, 64), diffusion_step_embed_dim=32, num_train_steps=20)
TRAIN = TrainConfig(num_epochs=40, checkpoint_epochs=(20, 40), batch_size=256, learning_rate=3e-3,
                    warmup_steps=20, resume_every=10)
CENTER = np.array([0.5, 0.5])
SLOPE = np.array([0.3, -0.3])


def toy_windows(n, seed):
  """Bimodal 2-D actions: a = m * CENTER + o * SLOPE + noise, mode m = +-1 with p = 1/2, o ~ U(-1, 1)."""
  rng = np.random.default_rng(seed)
  o = rng.uniform(-1, 1, size=(n, 1))
  m = rng.choice([-1.0, 1.0], size=(n, 1))
  a = m * CENTER + o * SLOPE + 0.05 * rng.normal(size=(n, 2))
  return Windows(obs=o[:, None, :].astype(np.float32),
                 actions=np.repeat(a[:, None, :], POLICY.pred_horizon, axis=1).astype(np.float32))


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
def trained(tmp_path_factory):
  ckpt = str(tmp_path_factory.mktemp("toy"))
  policy = DiffusionPolicy(POLICY)
  epochs = train_policy(policy, toy_windows(2048, 0), TRAIN, ckpt, jax.random.key(0), progress=False)
  return policy, ckpt, epochs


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


def test_rerun_does_not_redo_epochs(trained):
  policy, ckpt, _ = trained
  seen = []
  train_policy(policy, toy_windows(2048, 0), TRAIN, ckpt, jax.random.key(0), progress=False,
               log_fn=lambda e, l: seen.append(e))
  assert seen == []


# A short run for the resume test (bitwise resume needs no learning): 256 windows, 4 steps an epoch.
SHORT = TrainConfig(num_epochs=6, checkpoint_epochs=(3, 6), batch_size=64, learning_rate=3e-3,
                    warmup_steps=4, resume_every=3)


def test_interrupted_training_resumes_to_identical_weights(tmp_path):
  policy = DiffusionPolicy(POLICY)
  windows = toy_windows(256, 0)
  full = str(tmp_path / "full")
  assert train_policy(policy, windows, SHORT, full, jax.random.key(0), progress=False) == [3, 6]

  class Kill(Exception):
    pass

  def die_at_4(epoch, loss):
    if epoch == 4:
      raise Kill()

  cut = str(tmp_path / "cut")
  with pytest.raises(Kill):
    train_policy(policy, windows, SHORT, cut, jax.random.key(0), progress=False, log_fn=die_at_4)
  assert checkpoint.saved_steps(os.path.join(cut, "series")) == [3]
  seen = []
  train_policy(policy, windows, SHORT, cut, jax.random.key(0), progress=False,
               log_fn=lambda e, l: seen.append(e))
  assert seen == list(range(4, 7))
  like = policy_params_like(policy)
  a = checkpoint.restore(os.path.join(full, "series"), 6, like)
  b = checkpoint.restore(os.path.join(cut, "series"), 6, like)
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
