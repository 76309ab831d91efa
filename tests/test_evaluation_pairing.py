"""The evaluation's pairing and selection, on the stage itself with a stand-in evaluator.

Paired evaluation needs three things that no number in a report shows: validation and test
episodes on disjoint keys, every method's test episodes on DP's test keys, and each method's
reported cell the argmax of its validation success. The stand-in evaluator records the keys and
the cell of every call and returns a success that depends on both (a hash), so the argmax has a
known answer; nothing is compiled (the stage's chunking and device placement run as they are).
"""
import dataclasses
import importlib.util
import os
import types

import jax
import numpy as np
import pytest

from ppguide_jax import checkpoint, evaluate
from ppguide_jax.evaluate import TEST_SPLIT, VAL_SPLIT, get_method, method_cells
from ppguide_jax.pipeline import adapters, artifacts, evaluation
from ppguide_jax.sections import RunConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ("DP", "DP-SS", "PPGuide-SS", "PPGuide-CG", "PPGuide", "Value-shift")
EPOCHS = 2  # the fork's ci preset evaluates two checkpoints


def _fork_ci(**eval_fields) -> RunConfig:
  spec = importlib.util.spec_from_file_location("cfg_fork_pairing", os.path.join(ROOT, "configs", "fork.py"))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  c = mod.get_config("ci")
  c.eval.methods = METHODS
  for name, value in eval_fields.items():
    setattr(c.eval, name, value)
  return RunConfig.of(c)


def _rows(keys) -> set:
  return {tuple(int(v) for v in k) for k in np.asarray(keys)}


@pytest.mark.parametrize("n_val,n_test", [(32, 64), (250, 1000)])
def test_validation_and_test_keys_are_disjoint_and_prefix_stable(n_val, n_test):
  cfg = _fork_ci()
  val, test = adapters.episode_keys(cfg, VAL_SPLIT, n_val), adapters.episode_keys(cfg, TEST_SPLIT, n_test)
  assert val.shape == (n_val, 2) and test.shape == (n_test, 2) and val.dtype == np.uint32
  assert len(_rows(val)) == n_val and len(_rows(test)) == n_test  # no episode twice within a split
  assert not _rows(val) & _rows(test)
  # Episode i's key depends on (seed, split, i) only: more episodes extend a split, never reseed it.
  np.testing.assert_array_equal(adapters.episode_keys(cfg, TEST_SPLIT, n_test // 2), test[:n_test // 2])
  # The library's function under any base key, and another seed's episodes are others.
  lib_val, lib_test = (evaluate.episode_keys(jax.random.key(7), s, n) for s, n in ((VAL_SPLIT, n_val), (TEST_SPLIT, n_test)))
  assert len(_rows(lib_val)) == n_val and len(_rows(lib_test)) == n_test and not _rows(lib_val) & _rows(lib_test)
  assert VAL_SPLIT != TEST_SPLIT
  assert not _rows(adapters.episode_keys(dataclasses.replace(cfg, seed=cfg.seed + 1), TEST_SPLIT, n_test)) & _rows(test)


def _success(keys, z_idx, w_sr, w_fr, shift, num_ckpt) -> np.ndarray:
  """(C, n) bool: a deterministic function of each item's key and cell (and the checkpoint)."""
  keys = np.asarray(keys).astype(np.uint64)
  cell = (np.asarray(z_idx, np.float64) * 7 + np.asarray(w_sr) * 1000 + np.asarray(w_fr) * 100
          + np.asarray(shift) * 10)
  mixed = (keys[:, 0] * 2654435761 + keys[:, 1] * 40503 + (cell * 1e4).astype(np.uint64)) % np.uint64(1000003)
  rate = 0.2 + 0.6 * ((cell * 0.37) % 1.0)  # each cell its own success rate
  return np.stack([(mixed + c * 7919) % 1000 < 1000 * rate for c in range(num_ckpt)])


ORDER = ("PPGuide",)  # run first, as --eval_order would: the pairing must not depend on the order
RUN_ORDER = ORDER + tuple(m for m in METHODS if m not in ORDER)


@pytest.fixture
def stage_with_stand_in(monkeypatch, tmp_path):
  """Runs the evaluation stage of the fork's ci config with the stand-in evaluator: returns the config,
  the calls [(method, keys, z_idx, w_sr, w_fr, shift)] and the output folder."""
  cfg = _fork_ci()
  out = tmp_path / "evaluation"
  out.mkdir()
  calls = []

  def make_evaluator(*args, **kwargs):
    def fn(params, guide_params, keys, z_idx, w_sr, w_fr, shift, rep_alt, mask, **kw):
      # Methods run one after the other, each writing its file when done: the one running is the
      # first in run order without a file.
      name = next(m for m in RUN_ORDER if not (out / f"{m}.npz").exists())
      keys, z_idx, w_sr, w_fr, shift = (np.asarray(x) for x in (keys, z_idx, w_sr, w_fr, shift))
      calls.append((name, keys, z_idx, w_sr, w_fr, shift))
      return _success(keys, z_idx, w_sr, w_fr, shift, EPOCHS)
    return fn

  params = {"w": np.zeros((EPOCHS, 1), np.float32)}
  monkeypatch.setattr(artifacts, "load_policy_series", lambda *a, **k: params)
  monkeypatch.setattr(artifacts, "load_guides", lambda *a, **k: {"mil": None, "value": None})
  monkeypatch.setattr(adapters, "make_evaluator", make_evaluator)
  monkeypatch.setattr(evaluation, "make_evaluator", make_evaluator, raising=False)
  monkeypatch.setattr(evaluation, "reports_route", lambda env: False)  # the stand-in returns success only
  policy = types.SimpleNamespace(config=types.SimpleNamespace(num_train_steps=cfg.policy.num_train_steps,
                                                               num_inference_steps=cfg.policy.num_inference_steps))
  env = types.SimpleNamespace(episode_length=10)
  evaluation.stage_evaluation(cfg, env, policy, "", "", str(out), order=ORDER)
  return cfg, calls, out


def test_every_method_runs_its_test_episodes_on_dps_test_keys(stage_with_stand_in):
  cfg, calls, out = stage_with_stand_in
  n_val, n_test = cfg.eval.val_episodes, cfg.eval.test_episodes
  val_keys = adapters.episode_keys(cfg, VAL_SPLIT, n_val)
  test_keys = adapters.episode_keys(cfg, TEST_SPLIT, n_test)
  by_method = {}
  for name, keys, *cell in calls:
    by_method.setdefault(name, []).append((keys, cell))
  assert sorted(by_method) == sorted(METHODS)
  for name in METHODS:
    method = get_method(name)
    keys = np.concatenate([k for k, _ in by_method[name]])
    g = len(method_cells(cfg, method)) if (method.guided or cfg.eval.baselines_on_val) else 0
    # Every chunk is padded with copies of its first item: drop the padding by count.
    val_part, test_part = keys[:_padded(cfg, g * n_val)], keys[_padded(cfg, g * n_val):]
    if g:
      np.testing.assert_array_equal(val_part[:g * n_val], np.concatenate([val_keys] * g), err_msg=name)
    np.testing.assert_array_equal(test_part[:n_test], test_keys, err_msg=f"{name}: not DP's test keys")
    r = checkpoint.load_arrays(os.path.join(out, f"{name}.npz"))
    assert r["test"].shape == (EPOCHS, n_test)


def _padded(cfg, n: int) -> int:
  """Items the stage runs for n items: whole calls of the test split's batch size (0 for none)."""
  if n == 0:
    return 0
  batch, _ = evaluate.call_shape(cfg, cfg.eval.test_episodes, len(jax.local_devices()))
  return -(-n // batch) * batch


def test_the_reported_cell_is_the_validation_argmax(stage_with_stand_in):
  cfg, calls, out = stage_with_stand_in
  n_val, n_test = cfg.eval.val_episodes, cfg.eval.test_episodes
  val_keys = adapters.episode_keys(cfg, VAL_SPLIT, n_val)
  test_keys = adapters.episode_keys(cfg, TEST_SPLIT, n_test)
  for name in METHODS:
    method = get_method(name)
    cells = method_cells(cfg, method)
    r = checkpoint.load_arrays(os.path.join(out, f"{name}.npz"))
    if "val" not in r:
      assert not method.guided
      continue
    g = len(cells)
    # The stand-in's validation success of every cell, computed here: its argmax (first on ties).
    f32 = lambda n, v: np.full(n, v, np.float32)  # the stage's per-item dtype
    expect = np.stack([_success(val_keys, np.full(n_val, c.z_index, np.int32), f32(n_val, c.w_sr), f32(n_val, c.w_fr),
                                f32(n_val, c.shift), EPOCHS) for c in map(cells.cell, range(g))], axis=1)
    np.testing.assert_array_equal(r["val"], expect, err_msg=name)
    best = int(np.flatnonzero(expect.mean(axis=(0, 2)) == expect.mean(axis=(0, 2)).max())[0])
    assert int(r["best"]) == best, (name, r["best"], expect.mean(axis=(0, 2)))
    np.testing.assert_array_equal(r["cell_values"], cells.values())
    chosen = cells.cell(best)
    zi, z, w_sr, w_fr, shift = chosen.z_index, chosen.z, chosen.w_sr, chosen.w_fr, chosen.shift
    np.testing.assert_array_equal(r["test"], _success(test_keys, np.full(n_test, zi, np.int32), f32(n_test, w_sr),
                                                      f32(n_test, w_fr), f32(n_test, shift), EPOCHS))
    if method.guided:  # the reported cell is the chosen one (the value guide has no z: NaN)
      assert float(r["z"]) == pytest.approx(float(z), nan_ok=True), name
      if method.strength == "shift":
        assert float(r["shift"]) == pytest.approx(float(shift)), name
      elif method.family != "rerank":
        assert (float(r["w_sr"]), float(r["w_fr"])) == (pytest.approx(float(w_sr)), pytest.approx(float(w_fr))), name
    if g > 1:  # the stand-in gives the cells different rates, so the choice is a real one
      assert np.ptp(expect.mean(axis=(0, 2))) > 0.05, (name, expect.mean(axis=(0, 2)))
