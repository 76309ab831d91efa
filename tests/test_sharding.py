"""The evaluation's item axis sharded over 4 (forced host) devices gives the numbers of 1 device."""
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(tmp_path, devices):
  out = tmp_path / f"items_{devices}.npy"
  env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
  proc = subprocess.run([sys.executable, os.path.join(ROOT, "tests", "helpers", "sharded_rollout.py"), str(out)],
                        cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  assert f"devices {devices}" in proc.stdout
  return np.load(out)


def test_four_devices_match_one(tmp_path):
  one, four = run(tmp_path, 1), run(tmp_path, 4)
  assert one.shape == (2, 8) and np.all(np.isfinite(one))
  assert np.unique(one[0]).size == 8  # items differ, so a permutation would be caught
  np.testing.assert_allclose(four, one, rtol=1e-5, atol=1e-5)
