"""Stage evaluation: the grid search on validation seeds, then each method's cell on test seeds.

The evaluator (``evaluate.make_evaluator``, built from the config by ``adapters.make_evaluator``)
is one jitted function over (checkpoint, item); ``batches.run_items`` feeds it equal batches of
items sharded over the local devices; episode keys depend only on (seed, split, episode), so
every method and cell sees the same episodes (paired evaluation). The grid of each method is
``evaluate.method_cells``.
"""
from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint, runtime
from ppguide_jax.evaluate import TEST_SPLIT, VAL_SPLIT, call_shape, evaluator_key, get_method, method_cells, method_episodes
from ppguide_jax.pipeline import artifacts
from ppguide_jax.evaluate.shift import make_first_call_shift, match_scale, pooled_shift
from ppguide_jax.pipeline.adapters import episode_keys, log, make_evaluator, method_policy_args
from ppguide_jax.pipeline.batches import batches_wall_s, clear_batches, run_cell, run_items
from ppguide_jax.sections import RunConfig


def stage_evaluation(cfg: RunConfig, env, policy, policy_dir: str, classifiers_dir: str, out: str,
                     branches_dir: str | None = None, order: tuple[str, ...] = (),
                     truth_dir: str | None = None, branch_labels_dir: str | None = None) -> dict:
  """Grid search on validation seeds, then the chosen cell of each method on fresh test seeds.

  The methods run in ``eval.methods`` order, those named in ``order`` first. Each method's
  episodes use the same seeds whatever runs before it (the pairing with DP), so the order changes
  no number. A ``cell_of`` method (the tables' matched control) runs right after its source method,
  on the test seeds only, at the cell that method chose.

  Writes ``<method>.npz`` per method (resumable): ``val`` (C, G, E_val) success over the grid
  cells (guided methods; DP and DP-SS with G = 1 when ``eval.baselines_on_val``), ``cell_values``
  (G, 4) (z, w_sr, w_fr, shift), ``best``, ``test`` (C, E_test) success, and the chosen cell; for a
  task whose env reports ``metrics['route']`` (the fork's decision) also ``test_route`` (C, E_test)
  float32, the route each test episode took (evaluators without lane refill).
  """
  epochs = tuple(cfg.eval.epochs)
  params = artifacts.load_policy_series(policy, policy_dir, epochs)
  guides = artifacts.load_guides(cfg, policy, classifiers_dir, branches_dir, [get_method(m) for m in cfg.eval.methods],
                                 truth_dir=truth_dir, branch_labels_dir=branch_labels_dir)
  n_val, n_test = cfg.eval.val_episodes, cfg.eval.test_episodes
  val_keys, test_keys = episode_keys(cfg, VAL_SPLIT, n_val), episode_keys(cfg, TEST_SPLIT, n_test)
  ndev = len(jax.local_devices())
  batch, lanes = call_shape(cfg, n_test, ndev)
  routes = not lanes and reports_route(env)
  evaluators, summary, timing = {}, {}, {}
  names = run_order(cfg.eval.methods, order)
  for name in names:
    path = os.path.join(out, f"{name}.npz")
    if os.path.exists(path):
      log(f"[evaluation] {name}: cached")
      continue
    method = get_method(name)
    ek = evaluator_key(cfg, method)
    if ek not in evaluators:
      log(f"[evaluation] {name}: compiling its evaluator (the first batch's progress includes the compile)")
      evaluators[ek] = make_evaluator(cfg, env, policy, ek.stochastic_steps, family=ek.family, guide=ek.guide,
                                      num_candidates=ek.num_candidates, num_lanes=lanes, direction=ek.direction,
                                      num_groups=ndev if lanes else 1, outcomes=routes)
    fn = evaluators[ek]
    guide_params = guides[method.guide]
    mask = jnp.asarray(method.guide_mask(policy.config.num_train_steps, policy.config.num_inference_steps))
    rep_alt = method.repulsion == "log_not_p"
    cells = method_cells(cfg, method)
    log(f"[evaluation] method {names.index(name) + 1}/{len(names)} {name}: "
        f"{method_episodes(cfg, method)} episodes")
    # Each finished batch of items (at most eval.chunk) is kept until the method's file is written,
    # so a method cut mid-way (a time limit, Ctrl-C) resumes at its last finished batch; its wall
    # time counts the earlier runs' batches.
    caches = [os.path.join(out, f"{name}.{phase}") for phase in ("val", "test")]
    earlier_s = sum(batches_wall_s(c) for c in caches)
    start, compiled = time.time(), runtime.compile_totals()
    result, cell = _choose_cell(cfg, (env, policy), method, (fn, params, guide_params, mask), val_keys, cells,
                                rep_alt, out, batch, caches[0])
    test = run_cell(fn, params, guide_params, mask, test_keys, cell.z_index, cell.w_sr, cell.w_fr, cfg.eval.chunk,
                    f"{name} test", shift=cell.shift, rep_alt=rep_alt, batch=batch, cache=caches[1])
    if routes:
      result["test_route"], test = np.asarray(test["route"], np.float32), test["success"]
    n_items = test.size + (result["val"].size if "val" in result else 0)
    wall = earlier_s + time.time() - start
    guided, weighted = method.guided, method.guided and method.family != "rerank"
    nan = lambda v, real: np.float32(v if real else np.nan)
    result.update(test=test, z=nan(cell.z, guided), w_sr=nan(cell.w_sr, weighted), w_fr=nan(cell.w_fr, weighted),
                  shift=nan(cell.shift, weighted and cell.shift > 0), wall_s=np.float32(wall), episodes=np.int64(n_items))
    checkpoint.save_arrays(path, result)
    for c in caches:
      clear_batches(c)
    log(f"[evaluation] {name}: test success {test.mean():.3f} over {test.size} episodes "
        f"({n_items / wall:.1f} episodes/s incl. compile; this run: "
        f"{runtime.describe_compiles(runtime.compile_since(compiled))})")
  for name in cfg.eval.methods:
    r = checkpoint.load_arrays(os.path.join(out, f"{name}.npz"))
    summary[name] = float(r["test"].mean())
    timing[name] = float(r["wall_s"])
  return {"test_success": summary, "wall_s_by_method": timing}


def _choose_cell(cfg, task: tuple, method, call: tuple, val_keys: np.ndarray, cells, rep_alt: bool, out: str,
                 batch: int, cache: str) -> tuple[dict, object]:
  """(the method file's selection arrays, the test cell): the validation argmax of a guided method
  (or of a baseline with ``eval.baselines_on_val``), a ``cell_of`` method's source's chosen cell
  (that method ran before: ``run_order``), a held random control's scaled to its source's
  measured shift there; the only cell otherwise."""
  if method.cell_of:
    result = {"best": checkpoint.load_arrays(os.path.join(out, f"{method.cell_of}.npz"))["best"]}
  elif method.guided or bool(cfg.eval.baselines_on_val):
    val = _run_validation(cfg, call, val_keys, cells, rep_alt, f"{method.name} val", batch, cache)
    best = int(np.argmax(val.mean(axis=(0, 2))))  # first maximum: ties go to the earlier cell
    result = {"val": val, "cell_values": cells.values(), "best": np.int32(best)}
  else:
    result = {}
  cell = cells.cell(int(result.get("best", 0)))
  if method.direction == "random_call":
    cell, matched = _shift_matched_cell(cfg, *task, method, call[1:], val_keys, cell, rep_alt)
    result.update(matched)
  return result, cell


def _run_validation(cfg, call: tuple, val_keys: np.ndarray, cells, rep_alt: bool, desc: str, batch: int,
                    cache: str) -> np.ndarray:
  """(C, G, E_val) success of every grid cell on the validation seeds (item = cell * E_val + episode);
  ``call``: the evaluator and its (params, guide params, step mask)."""
  n_val, g = len(val_keys), len(cells)
  items = cells.repeat(n_val)
  out = run_items(*call, np.concatenate([val_keys] * g), items.z_index, items.w_sr, items.w_fr, cfg.eval.chunk, desc,
                  extra=(items.shift, np.full((g * n_val,), rep_alt, bool)), batch=batch, cache=cache)
  return (out["success"] if isinstance(out, dict) else out).reshape(-1, g, n_val)


def reports_route(env) -> bool:
  """Whether ``env``'s state metrics carry ``route`` (the decision an episode took: the fork's)."""
  metrics = jax.eval_shape(env.reset, jax.random.key(0)).metrics
  return isinstance(metrics, dict) and "route" in metrics


def _shift_matched_cell(cfg, env, policy, method, call: tuple, keys: np.ndarray, cell, rep_alt: bool):
  """The cell of a held random control (``random_call``) with its strength scaled so that its
  measured first-call shift on ``keys`` (the validation seeds) equals its source method's at
  ``cell`` (``evaluate.shift``); returns (the scaled cell, the matching's numbers for the file)."""
  params, guide_params, mask = call

  def shift_fn(m):
    ek = evaluator_key(cfg, m)
    return make_first_call_shift(env, policy, method_policy_args(
        cfg, policy, ek.stochastic_steps, family=ek.family, guide=ek.guide, direction=ek.direction))

  def measure(fn, scale):
    c = cell.scaled(scale)
    return pooled_shift(fn(params, guide_params, jnp.asarray(keys), jnp.int32(c.z_index), jnp.float32(c.w_sr),
                           jnp.float32(c.w_fr), jnp.float32(c.shift), jnp.bool_(rep_alt), mask))

  target = measure(shift_fn(get_method(method.cell_of)), 1.0)
  control = shift_fn(method)
  scale, got, rounds = match_scale(lambda s: measure(control, s), target)
  log(f"[evaluation] {method.name}: strength x{scale:.3g} gives shift {got:.4f} "
      f"(its source {method.cell_of}: {target:.4f}; {rounds} rescales)")
  return cell.scaled(scale), {"shift_scale": np.float32(scale), "shift_guide": np.float32(target),
                              "shift_control": np.float32(got)}


def run_order(methods, order=()) -> tuple[str, ...]:
  """The evaluation's order: ``order``'s methods first, then the rest of ``methods`` in theirs, a
  ``cell_of`` method moved right after the method whose chosen cell it takes."""
  names = tuple(order) + tuple(m for m in methods if m not in tuple(order))
  out = [m for m in names if not get_method(m).cell_of]
  for m in names:
    src = get_method(m).cell_of
    if src:
      out.insert(out.index(src) + 1 if src in out else len(out), m)
  return tuple(out)


def about(cfg: RunConfig, env) -> str:
  n = sum(method_episodes(cfg, get_method(m)) for m in cfg.eval.methods)
  return (f"{len(cfg.eval.methods)} methods on checkpoints {tuple(cfg.eval.epochs)}: {n} episodes x "
          f"{env.episode_length} steps (validation grid, then each method's chosen cell on "
          f"{cfg.eval.test_episodes} test seeds)")
