"""The evaluation's item axis sharded over 4 (forced host) devices gives the numbers of 1 device."""
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start(tmp_path, devices):
  out = tmp_path / f"items_{devices}.npy"
  env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
  proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "helpers", "sharded_rollout.py"), str(out)],
                          cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  return proc, out


def finish(proc, out, devices):
  text, _ = proc.communicate(timeout=900)
  assert proc.returncode == 0, text[-6000:]
  assert f"devices {devices}" in text
  return np.load(out)


def test_four_devices_match_one(tmp_path):
  # Both processes at once: each is mostly one compile of the MJX rollout, which uses one core.
  runs = {d: start(tmp_path, d) for d in (1, 4)}
  one, four = (finish(*runs[d], d) for d in (1, 4))
  assert one.shape == (2, 8) and np.all(np.isfinite(one))
  assert np.unique(one[0]).size == 8  # items differ, so a permutation would be caught
  np.testing.assert_allclose(four, one, rtol=1e-5, atol=1e-5)
