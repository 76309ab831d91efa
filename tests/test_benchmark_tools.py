"""The small pure helpers of benchmarks/ that decide what a GPU run reports."""
import argparse
import json

import numpy as np
import pytest

from benchmarks import common
from benchmarks import repro


def test_bool_flag():
  assert common.bool_flag("true") and common.bool_flag("1") and common.bool_flag("Yes")
  assert not common.bool_flag("false") and not common.bool_flag("0")
  with pytest.raises(argparse.ArgumentTypeError, match="expected true or false"):
    common.bool_flag("maybe")


def test_digest_sees_one_flipped_bit_and_dtype():
  tree = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array([True, False])}
  same = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array([True, False])}
  assert repro.digest(tree) == repro.digest(same)
  flipped = tree["a"].copy().view(np.uint32)
  flipped[1, 2] ^= 1  # last bit of one float
  assert repro.digest({"a": flipped.view(np.float32), "b": tree["b"]}) != repro.digest(tree)
  assert repro.digest({"a": tree["a"].astype(np.float64), "b": tree["b"]}) != repro.digest(tree)


def _run(path, det, digests, med):
  with open(path, "w") as f:
    json.dump({"flags": {"deterministic": det}, "env": {"device_kind": "cpu"}, "median_s_after_first": med,
               "calls": [{"digest": d} for d in digests]}, f)
  return str(path)


def test_compare_counts_distinct_digests_across_processes(tmp_path):
  paths = [_run(tmp_path / "d1.json", True, ["x", "x"], 2.0), _run(tmp_path / "d2.json", True, ["x", "y"], 2.0),
           _run(tmp_path / "n1.json", False, ["z", "z"], 1.0)]
  text = repro.compare(paths)
  assert "deterministic kernels: 2 distinct digest(s) over 4 calls in 2 process(es)" in text
  assert "XLA default kernels: 1 distinct digest(s) over 2 calls in 1 process(es)" in text
  assert "2.000x" in text
