"""The small pure helpers of benchmarks/ that decide what a GPU run reports."""
import argparse
import json

import numpy as np
import pytest

from benchmarks import common
from benchmarks import repro
from test_config import preset_config  # tests/ is on sys.path under pytest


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


def test_sweep_figure_counts_current_stages_and_resumed_evaluation(tmp_path):
  """benchmarks/sweep.py: stale stages are left out, a resumed evaluation counts its methods' times."""
  from benchmarks import sweep
  from ppguide_jax import checkpoint
  from ppguide_jax import pipeline
  from ppguide_jax.pipeline import workdir

  cfg = preset_config("square", "ci")
  workdir.save_config(str(tmp_path), cfg)
  wd = workdir.Workdir(str(tmp_path), workdir.fingerprints(cfg))
  walls = {"demos": 10.0, "policy": 100.0, "rollouts": 50.0, "mil": 5.0, "relabel": 1.0, "classifiers": 4.0,
           "evaluation": 30.0}
  method_walls = {name: 20.0 + i for i, name in enumerate(cfg.eval.methods)}
  for stage, wall in walls.items():
    part = wd.begin(stage)
    if stage == "evaluation":  # as if a second process resumed it: 30 s recorded, the methods took more
      for name, mw in method_walls.items():
        checkpoint.save_arrays(f"{part}/{name}.npz", {"test": np.ones((2, 4), bool), "wall_s": np.float32(mw),
                                                      "episodes": np.int64(8)})
    wd.commit(stage, wall, {})
  with open(tmp_path / "mil" / "stage.json") as f:  # mil from another config: not counted
    rec = json.load(f)
  rec["fingerprint"] = "stale"
  with open(tmp_path / "mil" / "stage.json", "w") as f:
    json.dump(rec, f)

  data = sweep.collect(str(tmp_path))
  # mil is stale; the report (and the branches, where the preset enables them) never ran.
  assert data["missing"] == [s for s in pipeline.STAGES if s in wd.fps and (s == "mil" or s not in walls)]
  assert set(data["methods"]) == set(cfg.eval.methods)
  total_methods = sum(method_walls.values())
  assert sweep.evaluation_wall(data) == pytest.approx(total_methods)
  text = sweep.report(data, target_min=15.0)
  after = walls["rollouts"] + walls["relabel"] + walls["classifiers"] + total_methods
  assert f"{after:.1f} s" in text and "target 15 min: ok" in text and "partial" in text
  assert "target 1 min: MISS" in sweep.report(data, target_min=1.0)
  n = 8 * len(method_walls)
  assert f"{n} episodes in {total_methods:.1f} s" in text


def test_sweep_figure_rejects_a_folder_that_is_not_a_workdir(tmp_path):
  from benchmarks import sweep
  with pytest.raises(SystemExit, match="no config.json"):
    sweep.collect(str(tmp_path))
  with pytest.raises(SystemExit):
    sweep.parse_args(["--workdir", str(tmp_path), "--run"])  # --run without the sweep's --config


def test_bf16_gate_passes_only_inside_three_points():
  from benchmarks.evaluation import bf16_gate
  rng = np.random.default_rng(0)
  f32 = rng.random((2, 1000)) < 0.55
  same = bf16_gate(f32, f32)
  assert same["passed"] and same["diff"] == 0.0 and same["n"] == 2000
  worse = f32.copy()
  worse[:, :200] = False  # ~90 successes of 2000 lost: -4.5 points
  g = bf16_gate(f32, worse)
  assert not g["passed"] and g["ci_high"] < 0 and g["n_worse"] > 0 and g["n_better"] == 0
  few = bf16_gate(f32[:, :100], f32[:, :100])  # identical but too few seeds: no pass
  assert not few["passed"] and not few["enough_seeds"]


def test_restore_eval_checks_rebuilt_stages_before_putting_files_back(tmp_path):
  from benchmarks import restore_eval
  from ppguide_jax import checkpoint

  def stages(root, attention):
    checkpoint.save_arrays(str(root / "mil" / "attention.npz"), {"attention": attention})
    (root / "mil" / "params.msgpack").write_bytes(b"\x01\x02")
    (root / "mil" / "fingerprint").write_text("abc")
    (root / "mil" / "stage.json").write_text("{}")  # wall times: not compared

  for d in ("returned/mil", "source/evaluation.partial", "fresh/mil", "other/mil"):
    (tmp_path / d).mkdir(parents=True)
  att = np.arange(6, dtype=np.float32)
  stages(tmp_path / "returned", att)
  (tmp_path / "source" / "evaluation.partial" / "DP.npz").write_bytes(b"dp")
  (tmp_path / "source" / "evaluation.partial" / "fingerprint").write_text("eval")
  restore_eval.main(["digest", f"--workdir={tmp_path / 'returned'}", f"--out={tmp_path / 'source' / 'digests.json'}"])
  assert sorted(json.loads((tmp_path / "source" / "digests.json").read_text())) == [
      "mil/attention.npz", "mil/fingerprint", "mil/params.msgpack"]
  # A rebuild with the same arrays (an .npz written at another time) matches: the files are restored.
  stages(tmp_path / "fresh", att.copy())
  msg = restore_eval.restore(str(tmp_path / "fresh"), str(tmp_path / "source"))
  assert "restored ['DP.npz']" in msg
  assert (tmp_path / "fresh" / "evaluation.partial" / "DP.npz").read_bytes() == b"dp"
  assert "already has an evaluation" in restore_eval.restore(str(tmp_path / "fresh"), str(tmp_path / "source"))
  # One array that differs in its last bit: named, and nothing is copied.
  flipped = att.copy().view(np.uint32)
  flipped[3] ^= 1
  stages(tmp_path / "other", flipped.view(np.float32))
  with pytest.raises(SystemExit, match=r"different: \['mil/attention.npz'\]"):
    restore_eval.restore(str(tmp_path / "other"), str(tmp_path / "source"))
  assert not (tmp_path / "other" / "evaluation.partial").exists()


def test_restore_eval_takes_a_whole_returned_stage_only_when_its_files_check_out(tmp_path):
  from benchmarks import restore_eval
  from ppguide_jax import checkpoint
  from ppguide_jax.pipeline.workdir import file_checksums

  def mil(root):
    (root / "mil").mkdir(parents=True)
    checkpoint.save_arrays(str(root / "mil" / "attention.npz"), {"attention": np.arange(4.0)})

  def branches(root):
    d = root / "branches"
    d.mkdir(parents=True)
    checkpoint.save_arrays(str(d / "branches.npz"), {"success": np.array([1, 0, 1], np.int8)})
    (d / "value_guide.msgpack").write_bytes(b"\x07\x08")
    (d / "stage.json").write_text(json.dumps({"fingerprint": "f", "files": file_checksums(str(d))}))

  mil(tmp_path / "returned")
  branches(tmp_path / "returned")
  src = tmp_path / "source"
  (src / "evaluation.partial").mkdir(parents=True)
  (src / "evaluation.partial" / "DP.npz").write_bytes(b"dp")
  (src / "evaluation.partial" / "fingerprint").write_text("eval")
  restore_eval.main(["digest", f"--workdir={tmp_path / 'returned'}", f"--out={src / 'digests.json'}"])
  import shutil
  shutil.copytree(tmp_path / "returned" / "branches", src / "branches")
  # A rebuild that stopped before branches: the returned stage comes in whole, stage.json too.
  mil(tmp_path / "fresh")
  msg = restore_eval.restore(str(tmp_path / "fresh"), str(src))
  assert "stages taken whole: ['branches']" in msg and "restored ['DP.npz']" in msg
  assert (tmp_path / "fresh" / "branches" / "stage.json").exists()
  assert (tmp_path / "fresh" / "branches" / "value_guide.msgpack").read_bytes() == b"\x07\x08"
  # A returned stage whose file no longer matches its stage.json is not taken: nothing is copied.
  (src / "branches" / "value_guide.msgpack").write_bytes(b"\x07\x09")
  mil(tmp_path / "other")
  with pytest.raises(SystemExit, match=r"missing: \['branches/branches.npz', 'branches/value_guide.msgpack'\]"):
    restore_eval.restore(str(tmp_path / "other"), str(src))
  assert not (tmp_path / "other" / "branches").exists() and not (tmp_path / "other" / "evaluation.partial").exists()


def test_restore_eval_puts_back_a_cut_branches_stage_after_the_stages_before_it(tmp_path):
  """A branches stage cut short on one machine (its fingerprint and finished batches) comes back on
  another once the rebuilt stages match; a source with no unfinished stage is refused in one line."""
  from benchmarks import restore_eval
  from ppguide_jax import checkpoint

  def mil(root, value=1.0):
    (root / "mil").mkdir(parents=True)
    checkpoint.save_arrays(str(root / "mil" / "attention.npz"), {"attention": np.full(4, value)})

  mil(tmp_path / "returned")
  src = tmp_path / "source"
  src.mkdir()
  restore_eval.main(["digest", f"--workdir={tmp_path / 'returned'}", f"--out={src / 'digests.json'}"])
  with pytest.raises(SystemExit, match="holds no unfinished stage"):
    restore_eval.restore(str(tmp_path / "returned"), str(src))
  (src / "branches.partial" / "chunks").mkdir(parents=True)
  (src / "branches.partial" / "fingerprint").write_text("branches-fp")
  checkpoint.save_arrays(str(src / "branches.partial" / "chunks" / "0000.npz"), {"success": np.ones(3, bool)})
  mil(tmp_path / "fresh")
  msg = restore_eval.restore(str(tmp_path / "fresh"), str(src))
  assert "restored ['chunks/0000.npz']" in msg
  got = tmp_path / "fresh" / "branches.partial"
  assert (got / "fingerprint").read_text() == "branches-fp"
  np.testing.assert_array_equal(checkpoint.load_arrays(str(got / "chunks" / "0000.npz"))["success"], np.ones(3, bool))
  assert "nothing restored" in restore_eval.restore(str(tmp_path / "fresh"), str(src))
  # A rebuild that differs: nothing is put back.
  mil(tmp_path / "other", value=2.0)
  with pytest.raises(SystemExit, match=r"different: \['mil/attention.npz'\]"):
    restore_eval.restore(str(tmp_path / "other"), str(src))
  assert not (tmp_path / "other" / "branches.partial").exists()
