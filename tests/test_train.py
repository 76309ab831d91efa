"""Training: EMA schedule, checkpoint series, resume, and a toy learning test.

The trainings (the toy policy and its rerun, the interrupted and resumed short run) run in one
process of their own, tests/helpers/train_toy.py; the tests read and sample their checkpoints."""
import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig
from ppguide_jax.diffusion.train import (TrainConfig, ema_decay, init_train_state, make_train_epoch,
                                         policy_params_like)

from helpers.sweep import ROOT, full_compile_env
from helpers.train_toy import CENTER, POLICY, SLOPE


def test_ema_decay_matches_reference_schedule():
  cfg = TrainConfig()
  d = np.asarray(jax.vmap(lambda s: ema_decay(s, cfg))(jnp.array([0, 1, 2, 11, 10 ** 7])))
  # DP's EMAModel: step n -> max(0, n - 1); 0 -> decay 0; else 1 - (1 + n')^-0.75 capped at 0.9999.
  np.testing.assert_allclose(d, [0.0, 0.0, 1 - 2 ** -0.75, 1 - 11 ** -0.75, 0.9999], rtol=1e-6)
  # The other knobs of the reference's formula: inv_gamma divides the step, and the first updates
  # (n' = 0) have decay 0 even above a positive floor, which clamps the later ones.
  other = dataclasses.replace(cfg, ema_inv_gamma=2.0, ema_power=0.5, ema_min=0.3)
  d = np.asarray(jax.vmap(lambda s: ema_decay(s, other))(jnp.array([0, 1, 2, 7])))
  np.testing.assert_allclose(d, [0.0, 0.0, max(0.3, 1 - 1.5 ** -0.5), 1 - 4.0 ** -0.5], rtol=1e-6)


def test_training_loop_ema_matches_a_hand_rolled_average():
  """The EMA the training loop carries (what is saved) against one computed here from the raw
  parameters of each optimiser step: one step an epoch (the batch holds the whole data set), so
  every step's raw parameters are seen. Decay as Diffusion Policy's EMAModel.get_decay: step n ->
  max(0, n - 1); 0 -> 0; else 1 - (1 + n')^-power, capped."""
  policy = DiffusionPolicy(PolicyConfig(obs_dim=1, act_dim=2, obs_horizon=1, pred_horizon=4, action_horizon=2,
                                        down_dims=(8, 16), diffusion_step_embed_dim=8, num_train_steps=10))
  cfg = TrainConfig(num_epochs=6, checkpoint_epochs=(6,), batch_size=16, learning_rate=3e-3, warmup_steps=1)
  rng = np.random.default_rng(0)
  cond = jnp.asarray(rng.normal(size=(16, 1)), jnp.float32)
  actions = jnp.asarray(rng.normal(size=(16, 4, 2)), jnp.float32)
  epoch, optimizer, steps_per_epoch = make_train_epoch(policy, cfg, 16)
  assert steps_per_epoch == 1
  state = init_train_state(policy, optimizer, jax.random.key(0))
  ema = jax.tree.map(lambda p: np.asarray(p, np.float64), state.params)
  for step in range(cfg.num_epochs):
    state, _ = epoch(state, cond, actions)
    n = max(0, step - 1)
    decay = 0.0 if n <= 0 else min(max(1 - (1 + n / cfg.ema_inv_gamma) ** -cfg.ema_power, cfg.ema_min), cfg.ema_max)
    ema = jax.tree.map(lambda e, p: decay * e + (1 - decay) * np.asarray(p, np.float64), ema, state.params)
  assert int(state.step) == cfg.num_epochs
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), state.ema_params, ema)
  # The check has teeth: after 6 steps the average is far from the raw parameters (the weights of
  # the last raw step are 1 - 0.70 = 0.30 of it).
  gap = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            for a, b in zip(jax.tree.leaves(state.ema_params), jax.tree.leaves(state.params)))
  assert gap > 1e-3, gap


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
