"""Dose-response of guidance against its random-direction control, with the decision beside success.

  python -m experiments.control --workdir=workdir/fork_smoke

Reads a finished sweep's work directory (stages up to ``branches``; the ``fork`` positive control
is the intended task, any task works), and runs on the sweep's test seeds, every cell on the same
seeds (a dose-response needs no selection, so no validation seeds are used):
  - DP;
  - PPGuide (the MIL-labelled classifier, alternating steps) at each --w_fr (w_sr = --sr_ratio x
    w_fr), and its random-direction control of the same per-sample size;
  - Value-shift (the action-value guide from branch outcomes: the mechanism without the MIL) at
    each --shift, and its control;
  - Rerank and Value-rerank with --candidates chunks per call.
Per cell: success, the share of route-A decisions (tasks whose env reports ``metrics['route']``),
the RMS change of the first call's chunk against DP's from the same state and noise (the measured
shift), with --call_shift the same at every call of the cell's own episodes (the executed chunk
against the unguided one from that state and key; mean over the executed calls), and the paired
difference to DP pooled over the checkpoints by seed (clustered by seed). --scale_by_sigma scales
the gradient correction by sqrt(1 - abar_k) (default: the sweep config's ``eval.scale_by_sigma``).
Writes <workdir>/control/control.json, control.md, outcomes.npz (every cell's (C, E) success and
route, for paired re-analysis) and success_vs_shift.png (atomically).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time

import numpy as np
from absl import flags, logging

from ppguide_jax import checkpoint, evaluate, runtime
from ppguide_jax.analysis import stats
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.evaluate import TEST_SPLIT, get_method
from ppguide_jax.mil.relabel import nearest_z_index
from ppguide_jax.pipeline import api
from ppguide_jax.pipeline.errors import run_app

_WORKDIR = flags.DEFINE_string("workdir", None, "A sweep's work directory (stages up to branches done).")
_W_FR = flags.DEFINE_list("w_fr", ["0.003", "0.01", "0.03", "0.1", "0.25", "1"], "PPGuide's repulsion strengths.")
_SR_RATIO = flags.DEFINE_float("sr_ratio", 0.1, "w_sr = sr_ratio x w_fr.")
_SHIFT = flags.DEFINE_list("shift", ["0.03", "0.1", "0.3", "1"], "Value-shift's strengths (RMS x0 shift per step).")
_EPISODES = flags.DEFINE_integer("episodes", 0, "Test seeds per checkpoint (0: config.eval.test_episodes).")
_CANDIDATES = flags.DEFINE_integer("candidates", 8, "N of Rerank and Value-rerank (0: no re-ranking rows).")
_Z = flags.DEFINE_float("z", None, "The MIL classifier's z (default: the largest of config.z_grid).")
_BATCH = flags.DEFINE_integer("chunk", 0, "Test seeds per compiled call, a batch of episodes (0: config.eval.chunk).")
_CALL_SHIFT = flags.DEFINE_bool("call_shift", True, "Measure the chunk shift at every call (one more unguided "
                                "sampler pass per call, never executed; outcomes unchanged).")
_SCALE_BY_SIGMA = flags.DEFINE_bool("scale_by_sigma", None, "Scale the gradient correction by sqrt(1 - abar_k) "
                                    "(default: the sweep config's eval.scale_by_sigma).")


@dataclasses.dataclass(frozen=True)
class Cell:
  """One dose-response cell: a method at one strength, and the label its row and file carry."""
  label: str
  method: str
  w_sr: float = 0.0
  w_fr: float = 0.0
  shift: float = 0.0
  z_idx: int = 0

  def grid_cell(self, z: float) -> evaluate.Cell:
    """The cell as the evaluation runs it (``z``: the value of ``z_idx``, recorded only)."""
    return evaluate.Cell(z_index=self.z_idx, z=z, w_sr=self.w_sr, w_fr=self.w_fr, shift=self.shift)


def dose_cells(w_fr, sr_ratio: float, shifts, candidates: int, z_idx: int, value: bool) -> list[Cell]:
  """DP, PPGuide and its control at each w_fr, Value-shift and its control at each shift, re-ranking."""
  cells = [Cell("DP", "DP")]
  for w in w_fr:
    for m in ("PPGuide", "PPGuide-random"):
      cells.append(Cell(f"{m} w_fr={w:g}", m, w_sr=sr_ratio * w, w_fr=w, z_idx=z_idx))
  if value:
    for s in shifts:
      for m in ("Value-shift", "Value-shift-random"):
        cells.append(Cell(f"{m} shift={s:g}", m, w_sr=sr_ratio, w_fr=1.0, shift=s))
  if candidates > 0:
    cells.append(Cell(f"Rerank N={candidates}", "Rerank", z_idx=z_idx))
    if value:
      cells.append(Cell(f"Value-rerank N={candidates}", "Value-rerank"))
  return cells


def run_cells(cfg, env, policy, params, guides: dict, cells: list[Cell], keys: np.ndarray, z: float = 0.0, *,
              batch: int = 0, measure_shift: bool = False, store: api.CellStore | None = None, on_cell=None,
              log=print) -> dict:
  """Runs every cell on the same episode keys through the sweep's outcome evaluators (one compile per
  ``evaluate.EvaluatorKey``: DP and PPGuide share one, their step masks and strengths are arguments).

  Args:
    params: PolicyParams stacked over C checkpoints.
    guides: {"mil": (N_z, ...) classifier params, "value": (1, ...) value-guide params (optional)}.
    cells: the cells; keys: (E, 2) raw episode keys; z: the MIL guide's z (recorded only).
    batch: episodes per compiled call (0: all E at once); part of the compiled program, so keep it
      fixed within a comparison (the cells of one run share it). On CPU keep C x batch below 100
      MJX episodes: one call of 2 x 250 square episodes on 2 cores hung inside jaxlib's batched
      Cholesky (both pool threads waiting on each other), as ``data.demos`` notes for kitchen.
    measure_shift: record the chunk shift of every call.
    store: cells finished earlier are read from it, not run again; each newly run cell is saved to
      it, and a cell cut mid-way resumes at its last finished batch.
    on_cell: called as ``on_cell(cell, result)`` after each newly run cell.

  Returns:
    {label: {"success": (C, E) bool, "route": (C, E) float or None, "first_chunk": (C, E, T_p, A)}},
    with ``measure_shift`` also "call_shift" (C, E, L) float32 and "call_valid" (C, E, L) bool.
  """
  evaluators, out = {}, {}
  batch = min(batch or keys.shape[0], keys.shape[0])
  for cell in cells:
    done = store.load(cell.label) if store else None
    if done is not None:
      out[cell.label] = dict(done, route=done.get("route"))
      log(f"[control] {cell.label}: success {np.mean(done['success']):.3f} (finished earlier)")
      continue
    method = get_method(cell.method)
    ek = evaluate.evaluator_key(cfg, method)
    if ek not in evaluators:
      evaluators[ek] = api.method_evaluator(cfg, env, policy, method, outcomes=True, measure_shift=measure_shift)
    start = time.time()
    cache = store.path(cell.label)[:-len(".npz")] + ".batch" if store else None
    r = api.run_method_cell(evaluators[ek], params, guides, policy, method, cell.grid_cell(z), keys, batch,
                            cell.label, batch=batch, cache=cache)
    out[cell.label] = dict(r, route=r.get("route"))
    log(f"[control] {cell.label}: success {np.mean(r['success']):.3f} ({time.time() - start:.1f} s)")
    if store:
      store.save(cell.label, out[cell.label])
      api.clear_batches(cache)
    if on_cell is not None:
      on_cell(cell, out[cell.label])
  return out


def run_identity(wd, cfg, keys: np.ndarray, z_idx: int, sr_ratio: float, batch: int) -> dict:
  """What a cell's outcome depends on besides its own label: the stages it reads, the seeds, z,
  w_sr / w_fr, the sigma scaling and the episodes per compiled call. A re-ranking cell's N is in its
  label, so a later run may add re-ranking cells to finished ones. The episodes per call are stored
  as "chunk", the name earlier run.json files have."""
  stages = {s: (wd.record(s) or {}).get("fingerprint") for s in ("policy", "classifiers", "branches")}
  return {"stages": stages, "eval": {"epochs": list(cfg.eval.epochs), "scale_by_sigma": bool(cfg.eval.scale_by_sigma)},
          "episodes": int(keys.shape[0]),
          "keys_sha": hashlib.sha256(np.ascontiguousarray(keys).tobytes()).hexdigest()[:16],
          "z_idx": int(z_idx), "sr_ratio": float(sr_ratio), "chunk": int(batch)}


def migrate_identity(old: dict, scale_by_sigma: bool) -> dict:
  """An earlier run.json's identity in today's keys: N moved into the re-ranking labels; before the
  sigma scaling was a flag a run ran the config's own."""
  old = dict(old)
  old.pop("candidates", None)
  old.setdefault("eval", {}).setdefault("scale_by_sigma", scale_by_sigma)
  return old


def summarise(cells: list[Cell], results: dict) -> list[dict]:
  """One row per cell: success, route-A share, measured first-call shift, clustered difference to DP."""
  base = results["DP"]
  rows = []
  for cell in cells:
    r = results[cell.label]
    d = stats.clustered_difference(base["success"], r["success"])
    shift = float(np.sqrt(np.mean((r["first_chunk"] - base["first_chunk"]) ** 2)))
    row = {"cell": cell.label, "method": cell.method, "w_sr": cell.w_sr, "w_fr": cell.w_fr, "shift": cell.shift,
           "success": float(r["success"].mean()), "measured_shift": shift, "call_shift": mean_call_shift(r),
           "vs_dp": d,
           "route_a": float(np.mean(r["route"] > 0)) if r["route"] is not None else float("nan")}
    if r["route"] is not None:
      row["route_a_vs_dp"] = stats.clustered_difference(base["route"] > 0, r["route"] > 0)
    rows.append(row)
  return rows


def mean_call_shift(result: dict) -> float:
  """The mean chunk shift over every executed call of a cell's episodes (NaN when not measured)."""
  if result.get("call_shift") is None:
    return float("nan")
  valid = np.asarray(result["call_valid"], bool)
  return float(np.mean(np.asarray(result["call_shift"])[valid])) if valid.any() else float("nan")


def outcome_arrays(results: dict) -> dict:
  """{"<cell>/success": (C, E) bool, "<cell>/route": (C, E)} of every cell, for paired re-analysis."""
  out = {}
  for label, r in results.items():
    out[f"{label}/success"] = r["success"]
    if r["route"] is not None:
      out[f"{label}/route"] = r["route"]
  return out


def markdown(rows: list[dict], n_ckpt: int, n_seeds: int, task: str) -> str:
  """The dose-response table; the route columns only for a task whose env reports a route."""
  routes = any(np.isfinite(r["route_a"]) for r in rows)
  calls = any(np.isfinite(r.get("call_shift", np.nan)) for r in rows)
  lines = [f"# Dose-response with a random-direction control on `{task}`", "",
           f"Every cell on the same {n_seeds} test seeds at each of {n_ckpt} checkpoints (no selection: "
           f"{len(rows)} cells, all reported). vs DP: paired difference of success, pooled over the checkpoints "
           "by seed (each seed's outcomes averaged over the checkpoints), with its 95% interval. "
           + ("route A: share of episodes that took route A (the decision). " if routes else "")
           + "shift: RMS change of the first call's chunk against DP's from the same state and noise "
           "(normalised action units)."
           + (" shift, every call: the same at every executed call of the cell's own episodes, the executed "
              "chunk against the unguided one from that state and key (mean over the calls)." if calls else ""), "",
           "| cell | success | vs DP [95% CI] |" + (" route A | route A vs DP [95% CI] |" if routes else "") + " shift |"
           + (" shift, every call |" if calls else ""),
           "| --- | --- | --- |" + (" --- | --- |" if routes else "") + " --- |" + (" --- |" if calls else "")]
  for r in rows:
    d, ra = r["vs_dp"], r.get("route_a_vs_dp")
    vs = "" if r["cell"] == "DP" else f"{100 * d['diff']:+.1f} [{100 * d['ci_low']:+.1f}, {100 * d['ci_high']:+.1f}]"
    rvs = "" if r["cell"] == "DP" or ra is None else (
        f"{100 * ra['diff']:+.1f} [{100 * ra['ci_low']:+.1f}, {100 * ra['ci_high']:+.1f}]")
    route = f" {100 * r['route_a']:.1f}% | {rvs} |" if routes else ""
    every = f" {r.get('call_shift', np.nan):.3f} |" if calls else ""
    lines.append(f"| {r['cell']} | {100 * r['success']:.1f}% | {vs} |{route} {r['measured_shift']:.3f} |{every}")
  return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  axes = [("measured_shift", "measured RMS shift of the first chunk")]
  if any(np.isfinite(r.get("call_shift", np.nan)) for r in rows):
    axes.append(("call_shift", "mean RMS shift of the chunk, every call"))
  fig, panels = plt.subplots(1, len(axes), figsize=(6 * len(axes), 4), squeeze=False)
  dp = next(r for r in rows if r["cell"] == "DP")["success"]
  for ax, (key, xlabel) in zip(panels[0], axes):
    for family, marker in (("PPGuide", "o"), ("Value-shift", "s")):
      for suffix, style in (("", "-"), ("-random", "--")):
        pts = sorted((r[key], r["success"]) for r in rows
                     if r["method"] == family + suffix and np.isfinite(r.get(key, np.nan)))
        if pts:
          ax.plot(*zip(*pts), style, marker=marker, label=family + (" (random direction)" if suffix else ""))
    ax.axhline(dp, color="k", lw=0.8, label="DP")
    ax.set_xscale("symlog", linthresh=0.01)
    right = max([r[key] for r in rows if np.isfinite(r.get(key, np.nan))], default=0.0)
    # Shifts are RMS values: the symlog axis's negative side is empty; room for the largest marker.
    ax.set_xlim(left=0, right=max(1.4 * right, 0.02))
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success")
    ax.legend(fontsize=8)
  fig.tight_layout()
  tmp = path + ".tmp.png"
  fig.savefig(tmp, dpi=120)
  plt.close(fig)
  os.replace(tmp, path)


def load_run(root: str, opened=None):
  """(cfg, wd, env, policy, params (eval checkpoints), guides) of a finished sweep's work directory;
  ``opened``: its ``api.open_workdir(root)`` when the caller has it."""
  cfg, wd = opened or api.open_workdir(root)
  api.require_stages(wd, root, ("policy", "classifiers"))
  env = api.make_task_env(cfg)
  policy = DiffusionPolicy(api.policy_config(cfg, env))
  params = api.load_policy_series(policy, wd.done_dir("policy"), tuple(cfg.eval.epochs))
  guides = {"mil": api.load_classifiers(cfg, policy, wd.done_dir("classifiers"))}
  if wd.record("branches") is not None:
    guides["value"] = api.load_value_guide(cfg, policy, wd.done_dir("branches"))
  return cfg, wd, env, policy, params, guides


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  root = os.path.abspath(_WORKDIR.value)
  opened = api.open_workdir(root)
  if opened[0].deterministic:  # before load_run starts the backends
    runtime.request_deterministic_gpu()
  cfg, wd, env, policy, params, guides = load_run(root, opened)
  cfg = cfg.copy_and_resolve_references()
  if _SCALE_BY_SIGMA.value is not None:
    cfg.eval.scale_by_sigma = bool(_SCALE_BY_SIGMA.value)
  if _CANDIDATES.value > 0:  # the re-ranking cells' N (the sweep's own is eval.rerank_candidates)
    cfg.eval.rerank_candidates = _CANDIDATES.value
  z_grid = [float(z) for z in cfg.z_grid]
  z_idx = nearest_z_index(z_grid, _Z.value if _Z.value is not None else max(z_grid))
  cells = dose_cells([float(w) for w in _W_FR.value], _SR_RATIO.value, [float(s) for s in _SHIFT.value],
                     _CANDIDATES.value, z_idx, "value" in guides)
  keys = api.episode_keys(cfg, TEST_SPLIT, _EPISODES.value or int(cfg.eval.test_episodes))
  out = os.path.join(root, "control")
  batch = min(_BATCH.value or int(cfg.eval.chunk), keys.shape[0])
  identity = run_identity(wd, cfg, keys, z_idx, _SR_RATIO.value, batch)
  store = api.CellStore(out, identity, migrate=lambda old: migrate_identity(old, identity["eval"]["scale_by_sigma"]))
  done = {}

  def on_cell(cell, result):
    done[cell.label] = result
    write_outputs(out, [c for c in cells if c.label in done], done, cfg, keys.shape[0], z_grid[z_idx])

  results = run_cells(cfg, env, policy, params, guides, cells, keys, z_grid[z_idx], batch=batch,
                      measure_shift=_CALL_SHIFT.value, store=store, on_cell=on_cell)
  print(write_outputs(out, cells, results, cfg, keys.shape[0], z_grid[z_idx]))


def write_outputs(out: str, cells: list[Cell], results: dict, cfg, n_seeds: int, z: float) -> str:
  """control.md / control.json / outcomes.npz / success_vs_shift.png of the cells in ``results``
  (rewritten after every cell, so a cut run leaves a table of what finished); returns the markdown."""
  if "DP" not in results:
    return ""
  rows = summarise(cells, results)
  text = markdown(rows, len(cfg.eval.epochs), n_seeds, cfg.task)
  checkpoint.save_text(os.path.join(out, "control.md"), text)
  checkpoint.save_text(os.path.join(out, "control.json"), json.dumps({"z": z, "rows": rows}, indent=1))
  checkpoint.save_arrays(os.path.join(out, "outcomes.npz"), outcome_arrays(results))
  plot(rows, os.path.join(out, "success_vs_shift.png"))
  return text


if __name__ == "__main__":
  flags.mark_flags_as_required(["workdir"])
  run_app(main)  # one line per error, flag parsing included
