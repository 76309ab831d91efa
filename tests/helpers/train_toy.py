"""The training tests' runs, in a process of their own: the toy bimodal policy and the
interrupted-then-resumed short run (tests/test_train.py).

    python tests/helpers/train_toy.py OUT_DIR

Training runs far more than it compiles, so the process goes without the test workers'
cheaper-compile XLA flags (tests/helpers/sweep.py): on 2 CPU cores this script took 108 s with
them and 76 s without. Writes OUT_DIR/toy (the toy run's checkpoints), OUT_DIR/full and
OUT_DIR/cut (the short run whole, and killed after epoch 3 then resumed) and OUT_DIR/runs.json
(the toy run's saved epochs, the epochs its rerun and the resumed run trained).
"""
import json
import os
import sys

import jax
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig
from ppguide_jax.diffusion.train import TrainConfig, train_policy
from ppguide_jax.diffusion.windows import Windows

POLICY = PolicyConfig(obs_dim=1, act_dim=2, obs_horizon=1, pred_horizon=4, action_horizon=2,
                      down_dims=(32, 64), diffusion_step_embed_dim=32, num_train_steps=20)
TRAIN = TrainConfig(num_epochs=40, checkpoint_epochs=(20, 40), batch_size=256, learning_rate=3e-3,
                    warmup_steps=20, resume_every=10)
# The resume run (bitwise resume needs no learning): 256 windows, 4 steps an epoch.
SHORT = TrainConfig(num_epochs=6, checkpoint_epochs=(3, 6), batch_size=64, learning_rate=3e-3,
                    warmup_steps=4, resume_every=3)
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


class Kill(Exception):
  """Stands for a process killed in the middle of training."""


def main(out):
  policy = DiffusionPolicy(POLICY)
  toy_data, toy_dir = toy_windows(2048, 0), os.path.join(out, "toy")
  toy = train_policy(policy, toy_data, TRAIN, toy_dir, jax.random.key(0), progress=False)
  rerun = []  # the finished run again: no epoch
  train_policy(policy, toy_data, TRAIN, toy_dir, jax.random.key(0), progress=False, log_fn=lambda e, l: rerun.append(e))
  windows = toy_windows(256, 0)
  full = train_policy(policy, windows, SHORT, os.path.join(out, "full"), jax.random.key(0), progress=False)

  def die_at_4(epoch, loss):
    if epoch == 4:
      raise Kill()

  cut = os.path.join(out, "cut")
  try:
    train_policy(policy, windows, SHORT, cut, jax.random.key(0), progress=False, log_fn=die_at_4)
    raise AssertionError("the short run was not interrupted")
  except Kill:
    pass
  after_kill = checkpoint.saved_steps(os.path.join(cut, "series"))
  resumed = []
  train_policy(policy, windows, SHORT, cut, jax.random.key(0), progress=False,
               log_fn=lambda e, l: resumed.append(e))
  with open(os.path.join(out, "runs.json"), "w") as f:
    json.dump({"toy_epochs": toy, "toy_rerun_epochs": rerun, "full_epochs": full, "cut_after_kill": after_kill,
               "resumed_epochs": resumed}, f)


if __name__ == "__main__":
  main(sys.argv[1])
