import json

import numpy as np
import pytest


from ppguide_jax.pipeline import artifacts, batches


@pytest.mark.parametrize("n,chunk,shapes", [(1200, 1024, [600, 600]), (200, 1024, [200]), (5, 2, [2, 2, 2]),
                                            (64, 32, [32, 32])])
def test_run_items_splits_evenly_and_keeps_item_order(n, chunk, shapes):
  seen = []

  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, mask):
    seen.append(keys.shape[0])
    # (C=2, chunk): a deterministic function of each item alone.
    v = np.asarray(keys)[:, 0].astype(np.int64) + 1000 * np.asarray(z_idx)
    return np.stack([v % 3 == 0, v % 5 == 0])

  keys = np.stack([np.arange(n, dtype=np.uint32), np.zeros(n, np.uint32)], 1)
  z = (np.arange(n) % 4).astype(np.int32)
  w = np.zeros(n, np.float32)
  out = batches.run_items(fn, None, None, None, keys, z, w, w, chunk, "test")
  assert seen == shapes
  v = np.arange(n) + 1000 * z
  np.testing.assert_array_equal(out, np.stack([v % 3 == 0, v % 5 == 0]))


def test_load_bags_skip_calls_masks_first_calls_but_keeps_one(tmp_path):
  from ppguide_jax import checkpoint
  mask = np.array([[1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 1, 1]], bool)
  checkpoint.save_arrays(str(tmp_path / "bags.npz"), {
      "obs_chunks": np.zeros((3, 4, 2, 1), np.float32), "act_chunks": np.zeros((3, 4, 16, 1), np.float32),
      "mask": mask, "success": np.array([1, 0, 1], bool)})
  np.testing.assert_array_equal(artifacts.load_bags(str(tmp_path)).mask, mask)
  skipped = artifacts.load_bags(str(tmp_path), skip_calls=1).mask
  np.testing.assert_array_equal(skipped, [[0, 1, 1, 0], [1, 0, 0, 0], [0, 1, 1, 1]])
  skipped = artifacts.load_bags(str(tmp_path), skip_calls=3).mask
  np.testing.assert_array_equal(skipped, [[0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])


def test_run_items_fixed_batch_pads_to_one_shape():
  seen = []

  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, shift, mask):
    seen.append(keys.shape[0])
    return np.stack([np.asarray(keys)[:, 0] % 2 == 0, np.asarray(shift) > 0])

  for n in (3, 8, 9):
    keys = np.stack([np.arange(n, dtype=np.uint32), np.zeros(n, np.uint32)], 1)
    w = np.zeros(n, np.float32)
    out = batches.run_items(fn, None, None, None, keys, w.astype(np.int32), w, w, 1024, "test",
                             extra=(np.arange(n) % 3 == 1,), batch=4)
    np.testing.assert_array_equal(out, np.stack([np.arange(n) % 2 == 0, np.arange(n) % 3 == 1]))
  assert set(seen) == {4}


def _counting_fn(calls):
  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, mask):
    calls.append(np.asarray(keys)[:, 0].copy())
    v = np.asarray(keys)[:, 0].astype(np.int64) + 1000 * np.asarray(z_idx)
    return np.stack([v % 3 == 0, v % 5 == 0])
  return fn


def test_run_items_cache_resumes_at_the_last_finished_batch(tmp_path):
  n, chunk = 10, 4  # 3 chunks of 4 (the last padded)
  keys = np.stack([np.arange(n, dtype=np.uint32), np.zeros(n, np.uint32)], 1)
  z = (np.arange(n) % 2).astype(np.int32)
  w = np.zeros(n, np.float32)
  mask = np.array([True, False, True])
  cache = str(tmp_path / "DP.test")
  calls = []
  want = batches.run_items(_counting_fn(calls), None, None, mask, keys, z, w, w, chunk, "t", batch=chunk, cache=cache)
  assert len(calls) == 3 and len(list(tmp_path.glob("DP.test.*.npz"))) == 3
  # An interrupted run: chunk 1's file lost, chunk 2's written for other items (another mask).
  (tmp_path / "DP.test.001.npz").unlink()
  batches.run_items(_counting_fn([]), None, None, ~mask, keys, z, w, w, chunk, "t", batch=chunk,
                     cache=str(tmp_path / "other"))
  (tmp_path / "other.002.npz").replace(tmp_path / "DP.test.002.npz")
  calls = []
  got = batches.run_items(_counting_fn(calls), None, None, mask, keys, z, w, w, chunk, "t", batch=chunk, cache=cache)
  np.testing.assert_array_equal(got, want)
  assert [c[0] for c in calls] == [4, 8]  # batch 0 came from its file; 1 (missing) and 2 (stale) re-ran
  calls = []
  np.testing.assert_array_equal(
      batches.run_items(_counting_fn(calls), None, None, mask, keys, z, w, w, chunk, "t", batch=chunk, cache=cache), want)
  assert calls == []
  assert batches.batches_wall_s(cache) >= 0.0
  batches.clear_batches(cache)
  assert not list(tmp_path.glob("DP.test.*.npz"))


def test_run_items_joins_and_caches_an_outcome_evaluators_dict(tmp_path):
  """An outcome evaluator returns a dict of (C, B, ...) arrays: run_items joins each along the item
  axis (padding dropped) and a rerun reads every finished batch back from its cache, all keys."""
  def fn(params, guide_params, keys, z_idx, w_sr, w_fr, mask):
    fn.calls += 1
    k = np.asarray(keys)[:, 0].astype(np.float32)
    chunk = np.stack([k, -k])[..., None, None] * np.ones((1, 1, 4, 2))
    return {"success": np.stack([k % 2 == 0, k % 3 == 0]), "first_chunk": chunk, "route": np.stack([k, k + 1])}
  fn.calls = 0
  n = 7
  keys = np.stack([np.arange(n, dtype=np.uint32), np.zeros(n, np.uint32)], 1)
  z = np.zeros(n, np.int32)
  w = np.zeros(n, np.float32)
  cache = str(tmp_path / "cell.batch")
  out = batches.run_items(fn, None, None, None, keys, z, w, w, 3, "t", batch=3, cache=cache)
  k = np.arange(n, dtype=np.float32)
  np.testing.assert_array_equal(out["success"], np.stack([k % 2 == 0, k % 3 == 0]))
  np.testing.assert_array_equal(out["route"], np.stack([k, k + 1]))
  assert out["first_chunk"].shape == (2, n, 4, 2) and (out["first_chunk"][1, :, 0, 0] == -k).all()
  assert fn.calls == 3
  again = batches.run_items(fn, None, None, None, keys, z, w, w, 3, "t", batch=3, cache=cache)
  assert fn.calls == 3 and sorted(again) == sorted(out)
  for name in out:
    np.testing.assert_array_equal(again[name], out[name])


def test_cell_store_resumes_one_identity_and_refuses_another(tmp_path):
  """api.CellStore: a finished cell's arrays come back; a folder of another run's identity is
  refused in one line naming the differing key, its cells left in place; a migration maps an
  older identity's keys before the comparison."""
  from ppguide_jax.pipeline import api
  identity = {"episodes": 64, "eval": {"scale_by_sigma": False}}
  store = api.CellStore(str(tmp_path / "run"), identity)
  assert store.load("DP") is None
  store.save("PPGuide w_fr=0.25", {"success": np.array([[True, False]]), "route": None})
  store = api.CellStore(str(tmp_path / "run"), identity)
  got = store.load("PPGuide w_fr=0.25")
  assert sorted(got) == ["success"] and got["success"].tolist() == [[True, False]]
  assert store.path("PPGuide w_fr=0.25").endswith("PPGuide_w_fr=0.25.npz")
  with pytest.raises(ValueError, match=r"holds cells of another run \(differs in episodes\)") as e:
    api.CellStore(str(tmp_path / "run"), dict(identity, episodes=128))
  assert "\n" not in str(e.value) and store.load("PPGuide w_fr=0.25") is not None
  old = {"episodes": 64, "eval": {}, "candidates": 8}
  for name in ("old", "old_unmigrated"):
    (tmp_path / name).mkdir()
    (tmp_path / name / "run.json").write_text(json.dumps(old))
  migrate = lambda o: {"episodes": o["episodes"], "eval": dict(o["eval"], scale_by_sigma=False)}
  api.CellStore(str(tmp_path / "old"), identity, migrate=migrate)
  with pytest.raises(ValueError, match=r"differs in candidates, eval\)"):
    api.CellStore(str(tmp_path / "old_unmigrated"), identity)


def test_a_cached_batch_of_the_other_output_kind_runs_again(tmp_path):
  """A success-only evaluator's batch files resumed by an outcome evaluator (``fn.outcomes``), e.g. an
  evaluation cut before an upgrade: those batches run again instead of mixing arrays and dicts."""
  n = 4
  keys = np.stack([np.arange(n, dtype=np.uint32), np.zeros(n, np.uint32)], 1)
  z, w = np.zeros(n, np.int32), np.zeros(n, np.float32)
  cache = str(tmp_path / "DP.test")
  plain = lambda params, guide_params, keys, *rest: np.stack([np.asarray(keys)[:, 0] % 2 == 0])
  batches.run_items(plain, None, None, None, keys, z, w, w, 2, "t", batch=2, cache=cache)

  def outcomes(params, guide_params, keys, *rest):
    outcomes.calls += 1
    return {"success": plain(None, None, keys), "route": np.stack([np.asarray(keys)[:, 0].astype(np.float32)])}
  outcomes.calls, outcomes.outcomes = 0, True
  got = batches.run_items(outcomes, None, None, None, keys, z, w, w, 2, "t", batch=2, cache=cache)
  assert outcomes.calls == 2 and got["route"].tolist() == [[0, 1, 2, 3]]
