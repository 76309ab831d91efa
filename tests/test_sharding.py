"""The evaluation's item axis sharded over 4 (forced host) devices gives the numbers of 1 device.

The default test runs the sweep's evaluator (fixed batch and lane refill, one lane pool per
device) on a physics-free env; the slow one runs MJX's square task, whose compile for 1 and 4
devices takes most of 3 minutes on 2 cores."""
import os
import subprocess
import sys

import numpy as np
import pytest

from helpers.sweep import FAST_COMPILE_FLAGS, ROOT


def start(tmp_path, devices, mode):
  out = tmp_path / f"items_{mode}_{devices}.npz"
  # Mostly compiles: the test workers' cheaper-compile flags, and the host device count.
  flags = " ".join((f"--xla_force_host_platform_device_count={devices}",) + FAST_COMPILE_FLAGS)
  env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
  proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "helpers", "sharded_rollout.py"), str(out), mode],
                          cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  return proc, out


def finish(proc, out, devices):
  text, _ = proc.communicate(timeout=900)
  assert proc.returncode == 0, text[-6000:]
  assert f"devices {devices}" in text
  return dict(np.load(out))


def both(tmp_path, mode):
  # Both processes at once: each is mostly one compile, which uses one core.
  runs = {d: start(tmp_path, d, mode) for d in (1, 4)}
  return [finish(*runs[d], d) for d in (1, 4)]


def check_sums(one, four, tol):
  assert one["sums"].shape == (2, 8) and np.all(np.isfinite(one["sums"]))
  assert np.unique(one["sums"][0]).size == 8  # items differ, so a permutation would be caught
  np.testing.assert_allclose(four["sums"], one["sums"], rtol=tol, atol=tol)


@pytest.mark.slow  # ~70 s on 2 cores: a process with four XLA CPU devices compiles the sweep's evaluator
def test_four_devices_match_one_with_the_sweep_evaluator(tmp_path):
  one, four = both(tmp_path, "toy")
  # The toy feeds the running sum of the actions back into the observation, so the last-bit
  # differences of dots over 8 rows (one device) and 2 rows (four) grow over its 6 calls: 1.6e-4
  # at most here (2-core AMD EPYC); a wrong or permuted item differs by O(1).
  check_sums(one, four, tol=1e-3)
  assert one["fixed"].shape == (2, 8) and 0 < one["fixed"].sum() < one["fixed"].size  # both outcomes occur
  for name in ("fixed", "refill"):  # four lane pools of two lanes each against one pool of eight
    np.testing.assert_array_equal(four[name], one[name], err_msg=name)
  np.testing.assert_array_equal(one["refill"], one["fixed"])


@pytest.mark.slow
def test_four_devices_match_one_on_square(tmp_path):
  check_sums(*both(tmp_path, "square"), tol=1e-5)
