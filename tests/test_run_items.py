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
