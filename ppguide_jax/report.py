"""The paper-style report: Table I with 95% Wilson intervals and paired tests, plots, timings."""
from __future__ import annotations

import csv
import json
import math
import os

import jax
import numpy as np
import scipy.stats

from ppguide_jax import checkpoint
from ppguide_jax.analysis import stats


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
  """95% Wilson score interval of a binomial proportion."""
  if n == 0:
    return float("nan"), float("nan")
  return stats.wilson(successes / n, n, z)


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> float:
  """Two-sided exact McNemar p-value of paired binary outcomes (same seeds): the exact binomial
  test of the n01 discordant pairs one way among the n01 + n10 discordant pairs, at p = 1/2
  (``scipy.stats.binomtest``, exact at any n)."""
  a, b = np.asarray(a, bool), np.asarray(b, bool)
  n01, n10 = int(np.sum(~a & b)), int(np.sum(a & ~b))
  if n01 + n10 == 0:
    return 1.0
  return float(scipy.stats.binomtest(n01, n01 + n10, 0.5).pvalue)


def _load_methods(cfg, eval_dir):
  if eval_dir is None:  # a partial report before the evaluation began: the branch section alone
    return {}
  return {m: checkpoint.load_arrays(os.path.join(eval_dir, f"{m}.npz")) for m in cfg.eval.methods
          if os.path.exists(os.path.join(eval_dir, f"{m}.npz"))}


def _num(r, key) -> float:
  # float32 grid values, printed as the config wrote them (0.03, not 0.0299999993).
  return float(f"{float(r[key]):.6g}") if key in r else float("nan")


def _val_success(val) -> float:
  """The chosen cell's validation success: val (C, G, E) over G cells -> the best cell's mean; DP's (C, E) mean."""
  v = np.asarray(val)
  return float(v.mean(axis=(0, 2)).max() if v.ndim == 3 else v.mean())


def _pooled_row(cfg, name: str, r: dict, test: np.ndarray, base: np.ndarray | None) -> dict:
  """The "all" row of a method: (C, E) outcomes on the same E seeds at C checkpoints, each seed one
  cluster (its outcomes correlate across checkpoints): the success interval and the difference to
  DP from the per-seed means (``stats.clustered_difference``), its p from the same z statistic."""
  m = test.astype(np.float64).mean(0)
  lo, hi = stats.clustered_wilson(m) if m.size > 1 else (float("nan"), float("nan"))
  row = {"task": cfg.task, "epoch": "all", "method": name, "success": float(test.mean()),
         "ci_low": lo, "ci_high": hi,
         "episodes": int(test.size), "z": _num(r, "z"), "w_sr": _num(r, "w_sr"), "w_fr": _num(r, "w_fr"),
         "shift": _num(r, "shift")}
  if "val" in r:
    row["val_success"] = _val_success(r["val"])
  if name == "DP":
    row["diff_vs_dp"] = 0.0
  elif base is not None and base.shape == test.shape and test.shape[1] >= 2:
    cd = stats.clustered_difference(base, test)
    d = test.astype(np.float64).mean(0) - base.astype(np.float64).mean(0)
    sd = max(float(d.std(ddof=1)), math.sqrt(0.05) / math.sqrt(test.shape[0]))
    p = 1.0 if cd["se"] == 0 else float(2 * scipy.stats.norm.sf(abs(cd["diff"]) / cd["se"]))
    row.update(diff_vs_dp=cd["diff"], diff_low=cd["ci_low"], diff_high=cd["ci_high"],
               mde=(stats.Z95 + stats.Z80) * sd / math.sqrt(d.size), p_vs_dp=p)
  return row


def table_rows(cfg, results) -> list[dict]:
  """Table I rows: per evaluation checkpoint and pooled over them ("all"), per method.

  Each row: success with its 95% Wilson interval; against DP on the same test seeds the paired
  difference with its 95% interval (``stats.paired_difference``), the exact McNemar p and its Holm
  adjustment over the methods compared at that checkpoint, and the minimum detectable difference
  (80% power) at this number of episodes; the chosen cell. The pooled rows ("all") cluster by seed
  (``_pooled_row``): the checkpoints' outcomes on one seed are not independent.
  """
  rows = []
  base = results.get("DP")
  epochs = [int(e) for e in cfg.eval.epochs]
  groups = [(str(e), lambda a, ci=ci: np.asarray(a[ci], bool)) for ci, e in enumerate(epochs)]
  if len(epochs) > 1:
    groups.append(("all", lambda a: np.asarray(a, bool)))
  for label, pick in groups:
    group = []
    for name, r in results.items():
      test = pick(r["test"])
      if label == "all":
        rows_all = _pooled_row(cfg, name, r, test, pick(base["test"]) if base is not None else None)
        group.append(rows_all)
        continue
      lo, hi = wilson_interval(int(test.sum()), test.size)
      row = {"task": cfg.task, "epoch": label, "method": name, "success": float(test.mean()),
             "ci_low": lo, "ci_high": hi, "episodes": int(test.size),
             "z": _num(r, "z"), "w_sr": _num(r, "w_sr"), "w_fr": _num(r, "w_fr"), "shift": _num(r, "shift")}
      if "val" in r:
        row["val_success"] = _val_success(r["val"])
      if base is not None and name != "DP":
        b = pick(base["test"])
        if b.shape == test.shape and test.size >= 2:
          pd = stats.paired_difference(b, test)
          row.update(diff_vs_dp=pd["diff"], diff_low=pd["ci_low"], diff_high=pd["ci_high"], mde=pd["mde"],
                     p_vs_dp=mcnemar_exact(b, test))
      elif name == "DP":
        row["diff_vs_dp"] = 0.0
      group.append(row)
    compared = [r for r in group if "p_vs_dp" in r]
    for r, adj in zip(compared, stats.holm([r["p_vs_dp"] for r in compared])):
      r["p_holm"] = adj
    rows += group
  return rows


def mil_diagnostics(attention: np.ndarray, mask: np.ndarray, success: np.ndarray, labels: np.ndarray,
                    z_grid) -> dict:
  """Where the MIL's attention and the SR / FR labels sit along the trajectories.

  attention, mask: (B, L); success: (B,); labels: (Z, B, L) with 0 = SR, 1 = FR, 2 = IR.
  Returns the mean attention on the first policy call (whose observation history is the initial
  observation repeated: a signature the MIL can latch onto) for successful and failed bags, the
  uniform share 1 / length for comparison, and per z the share of SR / FR labels at call 0 and
  their mean relative position along the trajectory (0 = first call, 1 = last).
  """
  mask, success = np.asarray(mask, bool), np.asarray(success, bool)
  length = mask.sum(1)
  pos = np.arange(mask.shape[1])[None, :] / np.maximum(length - 1, 1)[:, None]
  out = {}
  for name, sel in (("successful", success), ("failed", ~success)):
    if sel.any():
      out[f"attention_call0_{name}"] = float(np.asarray(attention)[sel, 0].mean())
      out[f"uniform_share_{name}"] = float(np.mean(1.0 / length[sel]))
  for zi, z in enumerate(z_grid):
    for c, cname in ((0, "SR"), (1, "FR")):
      hit = (np.asarray(labels[zi]) == c) & mask
      n = int(hit.sum())
      out[f"z{float(z):g}_{cname}"] = {"count": n, "share_at_call0": float(hit[:, 0].sum() / n) if n else float("nan"),
                                       "mean_position": float(pos[hit].mean()) if n else float("nan")}
  return out


def _load_mil_outputs(dirs) -> tuple[np.ndarray, dict, np.ndarray]:
  """(attention (B, L), the rollouts' bag arrays, labels (Z, B, L)) of a pipeline run."""
  att = checkpoint.load_arrays(os.path.join(dirs["mil"], "attention.npz"))["attention"]
  bags = checkpoint.load_arrays(os.path.join(dirs["rollouts"], "bags.npz"))
  labels = checkpoint.load_arrays(os.path.join(dirs["relabel"], "labels.npz"))["labels"]
  return att, bags, labels


def _strength(values: np.ndarray) -> np.ndarray:
  """A method's strength per cell: values (G, 4) rows (z, w_sr, w_fr, shift) -> (G,) its shift or,
  for raw weights, w_fr."""
  return np.where(values[:, 3] > 0, values[:, 3], values[:, 2])


def _sensitivity_curves(guided: dict) -> tuple[list, list]:
  """The guided methods' validation success (mean over checkpoints and episodes) per cell.

  Returns (curves, zcurves): curves [(label, strengths, success)] over the cells at the chosen
  cell's z and w_sr (and the same kind of strength), sorted by strength; zcurves [(method, zs,
  success)], the mean over strengths at each finite z of the grid (none for guides without a z).
  """
  curves, zcurves = [], []
  for m, r in guided.items():
    values, val = np.asarray(r["cell_values"], np.float64), np.asarray(r["val"]).mean(axis=(0, 2))
    best = int(r["best"])
    # The chosen cell's z and w_sr (NaN for guides without them, e.g. the value guide's z).
    same = (np.isclose(values[:, 0], values[best, 0], equal_nan=True)
            & np.isclose(values[:, 1], values[best, 1], equal_nan=True)
            & ((values[:, 3] > 0) == (values[best, 3] > 0)))
    x = _strength(values)[same]
    order = np.argsort(x)
    unit = "shift" if values[best, 3] > 0 else "w_fr"
    z_note = f"; z={values[best, 0]:g}" if np.isfinite(values[best, 0]) else ""
    curves.append((f"{m} ({unit}{z_note})", x[order], val[same][order]))
    zs = np.unique(values[:, 0])
    zs = zs[np.isfinite(zs)]
    if zs.size:  # guides without a z threshold (the value guide) have no z curve
      zcurves.append((m, zs, np.array([val[values[:, 0] == z].mean() for z in zs])))
  return curves, zcurves


def _sensitivity_plot(cfg, curves: list, dp_val, xlabel: str, title: str, out: str, name: str) -> None:
  """Writes ``out/name``: success (validation) against the x of each (label, x, y) curve, with DP's
  validation success ``dp_val`` (None: no line) for reference."""
  import matplotlib.pyplot as plt
  import matplotlib.ticker
  fig, ax = plt.subplots(figsize=(5.5, 3.6))
  for label, x, y in curves:
    ax.plot(x, y, "o-", label=label)
  if dp_val is not None:
    ax.axhline(dp_val, color="k", ls="--", label="DP (same validation seeds)")
  ax.set_xscale("symlog", linthresh=0.01)
  # Ticks at the grid's own values (symlog alone labels none between 0.25 and 0.35, or 1.5 and 2).
  ticks = np.unique(np.concatenate([np.asarray(x, np.float64) for _, x, _ in curves]))
  ax.xaxis.set_major_locator(matplotlib.ticker.FixedLocator(ticks))
  ax.xaxis.set_major_formatter(matplotlib.ticker.FixedFormatter([f"{t:g}" for t in ticks]))
  ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
  ax.tick_params(axis="x", labelsize=7, labelrotation=60)
  ax.set_xlabel(xlabel)
  ax.set_ylabel("success rate (validation)")
  ax.set_title(f"{cfg.task}: {title}")
  ax.legend(fontsize=6)
  fig.tight_layout()
  fig.savefig(os.path.join(out, name), dpi=120)
  plt.close(fig)


def _mil_attention_plot(cfg, mil_outputs, out: str, name: str) -> None:
  """Writes ``out/name``: the MIL attention (B, L) along a few successful and failed trajectories,
  their SR / FR instances (labels (Z, B, L) at the z nearest 2) marked."""
  import matplotlib.pyplot as plt
  att, bags, labels = mil_outputs
  z_grid = np.asarray(cfg.z_grid)
  zi = int(np.argmin(np.abs(z_grid - 2.0)))
  fig, axes = plt.subplots(1, 2, figsize=(9, 3.2), sharey=True)
  for ax, want, title in ((axes[0], True, "successful"), (axes[1], False, "failed")):
    idx = np.flatnonzero(bags["success"].astype(bool) == want)[:4]
    for i in idx:
      valid = bags["mask"][i].astype(bool)
      t = np.arange(valid.sum())
      line, = ax.plot(t, att[i][valid], "-", lw=1)
      lab = labels[zi, i][valid]
      ax.plot(t[lab == 0], att[i][valid][lab == 0], "^", color="g", ms=6)
      ax.plot(t[lab == 1], att[i][valid][lab == 1], "v", color="r", ms=6)
    ax.set_title(f"{title} rollouts (SR ^, FR v; z={z_grid[zi]})")
    ax.set_xlabel("policy call")
  axes[0].set_ylabel("MIL attention")
  fig.tight_layout()
  fig.savefig(os.path.join(out, name), dpi=120)
  plt.close(fig)


def _plots(cfg, results, mil_outputs, out) -> list[str]:
  """Writes the report's PNG plots into ``out``; their file names."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # noqa: F401  (the helpers draw with it)
  written = []
  guided = {m: r for m, r in results.items() if "val" in r and "cell_values" in r and m not in ("DP", "DP-SS")}
  dp = results.get("DP")
  dp_val = float(np.asarray(dp["val"]).mean()) if dp is not None and "val" in dp else None
  # Per cell: (z, w_sr, w_fr, shift); a method's strength is its shift or, for raw weights, w_fr.
  curves, zcurves = _sensitivity_curves(guided)
  if curves:
    _sensitivity_plot(cfg, curves, dp_val, "guidance strength (w_fr, or the x0 shift for shift methods)",
                      "success vs guidance strength", out, "success_vs_strength.png")
    written.append("success_vs_strength.png")
  if zcurves:
    _sensitivity_plot(cfg, zcurves, dp_val, "z-score threshold", "success vs z threshold (mean over strengths)",
                      out, "success_vs_z.png")
    written.append("success_vs_z.png")
  # MIL attention along a few successful and failed trajectories, SR / FR instances marked.
  _mil_attention_plot(cfg, mil_outputs, out, "mil_attention.png")
  written.append("mil_attention.png")
  return written


# A run whose per-checkpoint MDE is above this is a smoke check of the pipeline, not a finding.
FINDING_MDE = 0.10


def _size_lines(cfg) -> list[str]:
  """The run's size, and a warning when its test episodes are too few for a finding."""
  n, c = int(cfg.eval.test_episodes), len(tuple(cfg.eval.epochs))
  need = stats.episodes_for_mde(FINDING_MDE)
  mde = stats.expected_mde(n)
  line = (f"Size: {n} test episodes per cell and checkpoint at {c} checkpoint(s), {int(cfg.eval.val_episodes)} "
          f"validation episodes per cell; a paired difference of about {100 * mde:.0f} points per checkpoint is "
          "detectable (80% power, a third of the pairs discordant).")
  if n < need:
    line += (f" **Below {need} test episodes per checkpoint (an MDE of {100 * FINDING_MDE:.0f} points) these numbers "
             f"are a smoke check of the pipeline (preset `{cfg.preset}`: a small policy on few episodes), not a "
             "finding about the method.**")
  return [line, ""]


def _write_csv(rows: list[dict], out: str) -> None:
  """``out/results.csv``: the Table I rows."""
  fields = ["task", "epoch", "method", "success", "ci_low", "ci_high", "diff_vs_dp", "diff_low", "diff_high",
            "p_vs_dp", "p_holm", "mde", "episodes", "val_success", "z", "w_sr", "w_fr", "shift"]
  with open(os.path.join(out, "results.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)


def _stage_summaries(dirs: dict) -> dict:
  """{stage: the summary of its stage.json} for the stages of ``dirs`` that wrote one."""
  stage_summaries = {}
  for stage, d in dirs.items():
    path = os.path.join(d, "stage.json")
    if os.path.exists(path):
      with open(path) as f:
        stage_summaries[stage] = json.load(f)["summary"]
  return stage_summaries


def _intro_lines(cfg, results: dict) -> list[str]:
  """The report's title and the paragraph on how Table I reads (with each guided method's grid size)."""
  cells = {m: int(np.asarray(r["val"]).shape[1]) for m, r in results.items() if "val" in r and m not in ("DP", "DP-SS")}
  return [f"# PPGuide on `{cfg.task}` (preset `{cfg.preset}`, seed {cfg.seed})", "",
          "Success rate on fresh test seeds; each guided method uses its grid cell with the best validation "
          "success (separate seeds, averaged over the evaluation checkpoints): "
          + (", ".join(f"{m} {g} cells" for m, g in cells.items()) or "no guided method") + ", "
          f"{int(cfg.eval.val_episodes)} validation episodes per cell and checkpoint. 95% Wilson intervals; "
          "vs DP: the paired difference on the same test seeds with its 95% interval; p: exact McNemar test "
          "against DP, Holm-adjusted over the methods of the checkpoint; MDE: the paired difference this "
          "number of episodes detects with 80% power (two-sided 5%); val: the chosen cell's validation "
          "success (DP: its own validation success, same seeds). Rows \"all\" pool the checkpoints by seed: each test "
          "seed's outcomes averaged over the checkpoints (they share the seed's initial state, so they are not "
          "independent), the intervals (a Wilson interval at the seeds' effective sample size; the difference's Wald) and a z-test p from those per-seed means (not McNemar).", ""]


def _missing_lines(cfg, results: dict) -> list[str]:
  """A line naming the configured methods without results (an evaluation cut short or not begun)."""
  missing = [m for m in cfg.eval.methods if m not in results]
  if not missing:
    return []
  why = "the evaluation stage was cut short" if results else "the evaluation has not begun"
  return [f"Not evaluated yet ({why}; rerun to resume): {', '.join(missing)}.", ""]


def _table_lines(rows: list[dict]) -> list[str]:
  """Table I in Markdown, one line per row of ``table_rows``."""
  lines = ["| epoch | method | success | 95% CI | vs DP [95% CI] | p (Holm) | MDE | episodes | val | cell |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    diff = ""
    if "diff_low" in r:
      diff = f"{100 * r['diff_vs_dp']:+.1f} [{100 * r['diff_low']:+.1f}, {100 * r['diff_high']:+.1f}]"
    p = f"{r['p_vs_dp']:.3f} ({r['p_holm']:.3f})" if "p_holm" in r else ""
    mde = f"{100 * r['mde']:.1f}" if "mde" in r else ""
    val = f"{100 * r['val_success']:.1f}%" if "val_success" in r else ""
    cell = ", ".join(f"{k}={r[k]:g}" for k in ("z", "w_sr", "w_fr", "shift") if not math.isnan(r[k]))
    lines.append(f"| {r['epoch']} | {r['method']} | {100 * r['success']:.1f}% | [{100 * r['ci_low']:.1f}, "
                 f"{100 * r['ci_high']:.1f}] | {diff} | {p} | {mde} | {r['episodes']} | {val} | {cell} |")
  return lines


def _identical_lines(results: dict) -> list[str]:
  """A sentence for each group of methods whose test outcomes are equal episode for episode (on
  the same paired seeds): their rows are then identical, and that is why."""
  groups: list[list[str]] = []
  for name, r in results.items():
    for g in groups:
      if np.array_equal(np.asarray(results[g[0]]["test"]), np.asarray(r["test"])):
        g.append(name)
        break
    else:
      groups.append([name])
  lines = []
  for g in (g for g in groups if len(g) > 1):
    dp = " (DP included: guidance changed no episode's outcome)" if "DP" in g else ""
    lines.append(f"{', '.join(g)}: the same outcome on every test episode{dp}. On the same seeds, methods whose "
                 f"corrections are too small to move any chunk across a decision give identical rows; the guidance "
                 f"probe (experiments/probe_guidance.py) measures how far they move the chunks.")
  return [""] + lines if lines else []


def _matched_shift_lines(results: dict) -> list[str]:
  """A sentence per control at the guide's measured shift (a ``random_call`` method): its strength
  factor and the two measured first-call shifts."""
  lines = [f"{m}: one random direction per policy call at {float(r['shift_scale']):.3g} x its source's strength, "
           f"measured first-call shift {float(r['shift_control']):.4f} against the guide's "
           f"{float(r['shift_guide']):.4f} (RMS, normalised actions, validation seeds)."
           for m, r in results.items() if "shift_scale" in r]
  return [""] + lines if lines else []


def _evaluation_time_lines(results: dict) -> list[str]:
  """The evaluation's episodes and time, each method's own (none for a partial evaluation, which
  has no stage summary yet)."""
  if not results:
    return []
  total_eps = sum(int(r["episodes"]) for r in results.values())
  total_s = sum(float(r["wall_s"]) for r in results.values())
  return ["", f"Evaluation: {total_eps} episodes in {total_s:.1f} s ({total_eps / max(total_s, 1e-9):.1f} "
          "episodes/s, compile included); per method: "
          + ", ".join(f"{m} {float(r['wall_s']):.1f} s" for m, r in results.items())]


def _stage_lines(dirs: dict, timings: dict, stage_summaries: dict) -> list[str]:
  """The "Stages" table: each stage's wall time and summary (the report stage left out)."""
  lines = ["", "## Stages", "", "| stage | wall time (s) | summary |", "| --- | --- | --- |"]
  for stage in dirs:
    if stage == "report":
      continue
    summary = json.dumps(stage_summaries.get(stage, {}), default=str)
    lines.append(f"| {stage} | {timings.get(stage, float('nan')):.1f} | {summary} |")
  return lines


def _generalisation_line(mil_summary: dict) -> str:
  """The MIL's bag accuracy on its training and held-out bags, from the mil stage's summary."""
  if "val_bag_accuracy" not in mil_summary:
    return "MIL bag accuracy: no bags held out (`mil.val_fraction` = 0)."
  generalisation = (f"MIL bag accuracy: train {mil_summary['train_bag_accuracy']:.3f}, held-out "
                    f"{mil_summary['val_bag_accuracy']:.3f} over {mil_summary['num_val_bags']} bags "
                    f"(majority class {mil_summary['val_majority_accuracy']:.3f}, held-out BCE "
                    f"{mil_summary['val_loss']:.3f}); a held-out accuracy near the majority share means "
                    "the MIL memorised its training bags.")
  if "val_loss_min" in mil_summary:
    generalisation += (f" The held-out BCE was lowest ({mil_summary['val_loss_min']:.3f}) after "
                       f"{mil_summary['val_loss_min_step']} updates; the labels come from the parameters "
                       f"after {mil_summary['selected_step']} (`mil.select` = {mil_summary['select']}).")
  return generalisation


def _mil_lines(cfg, mil_outputs, mil_summary: dict) -> list[str]:
  """The "Where the MIL looks" section: generalisation, attention on the first call and, per z,
  where the SR / FR labels sit (``mil_diagnostics`` of the (attention, bags, labels) outputs)."""
  att, bags, labels = mil_outputs
  diag = mil_diagnostics(att, bags["mask"], bags["success"], labels, cfg.z_grid)
  lines = ["", "## Where the MIL looks", "", _generalisation_line(mil_summary), "",
           "Mean attention on the first policy call (initial observation repeated T_o times) against the "
           "uniform share 1/length: "
           + "; ".join(f"{k} bags {diag[f'attention_call0_{k}']:.3f} (uniform {diag[f'uniform_share_{k}']:.3f})"
                       for k in ("successful", "failed") if f"attention_call0_{k}" in diag) + ".", "",
           "| z | class | instances | share at call 0 | mean position (0 first call, 1 last) |",
           "| --- | --- | --- | --- | --- |"]
  for z in cfg.z_grid:
    for cname in ("SR", "FR"):
      d = diag[f"z{float(z):g}_{cname}"]
      lines.append(f"| {float(z):g} | {cname} | {d['count']} | {d['share_at_call0']:.2f} | {d['mean_position']:.2f} |")
  return lines


def write_report(cfg, root: str, dirs: dict, timings: dict, out: str) -> dict:
  """Writes report.md, results.csv and PNG plots into ``out``."""
  results = _load_methods(cfg, dirs.get("evaluation"))
  rows = table_rows(cfg, results)
  _write_csv(rows, out)
  mil_outputs = _load_mil_outputs(dirs)
  plots = _plots(cfg, results, mil_outputs, out)
  stage_summaries = _stage_summaries(dirs)
  lines = _intro_lines(cfg, results)
  lines += _size_lines(cfg)
  lines += _missing_lines(cfg, results)
  lines += _table_lines(rows)
  lines += _identical_lines(results)
  lines += _matched_shift_lines(results)
  lines += _evaluation_time_lines(results)
  lines += _stage_lines(dirs, timings, stage_summaries)
  lines += _mil_lines(cfg, mil_outputs, stage_summaries.get("mil", {}))
  if "branches" in dirs:
    lines += branches_section(dirs["branches"], out, plots)
  if "videos" in dirs:
    lines += videos_section(dirs["videos"], out)
  lines += [""]
  lines += [f"![{p}]({p})" for p in plots]
  lines += ["", f"JAX {jax.__version__}, backend {jax.default_backend()}, devices: "
            f"{', '.join(d.device_kind for d in jax.local_devices())}."]
  with open(os.path.join(out, "report.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
  return {"rows": len(rows), "plots": plots}


def videos_section(videos_dir: str, out: str) -> list[str]:
  """The report's "Episodes" section: the rendered test episodes (copied into ``out/videos/``), or
  why none was rendered."""
  import shutil
  with open(os.path.join(videos_dir, "videos.json")) as f:
    d = json.load(f)
  lines = ["", "## Episodes", ""]
  if d["skipped"]:
    return lines + [f"No video: {d['skipped']}."]
  rows = [r for r in d["videos"] if r.get("file")]
  if not rows:
    return lines + ["No video: no method had a test episode to show."]
  os.makedirs(os.path.join(out, "videos"), exist_ok=True)
  lines += [f"Test episodes at epoch {d['epoch']}, re-run with each method's chosen cell and rendered with "
            "MuJoCo (the re-run is a batch of its own; where its outcome differs from the evaluation's, "
            "the row says so).", "", "| method | test episode | outcome shown | in the evaluation | video |",
            "| --- | --- | --- | --- | --- |"]
  for r in rows:
    shutil.copyfile(os.path.join(videos_dir, r["file"]), os.path.join(out, "videos", r["file"]))
    shown = f"{'success' if r['rerun_success'] else 'failure'} ({r['steps']} steps)"
    lines.append(f"| {r['method']} | {r['episode']} | {shown} | {'success' if r['eval_success'] else 'failure'} | "
                 f"[{r['file']}](videos/{r['file']}) |")
  return lines


def _replay_lines(r) -> list[str]:
  """What the replay error means (work directories from before 2026-12-17 lack the summary)."""
  if not r:
    return []
  pos = ", ".join(f"{q}: {v['beyond_tol']}/{v['states']}" for q, v in r["by_position"].items())
  lines = ["", f"Replay: median difference {r['median']:.2g}; {r['states_beyond_tol']} states beyond {r['tol']:g} "
           f"(by position: {pos}). Where the replay diverged (the rollout and the replay are different compiled "
           "programs, and contact can amplify their last-bit differences), a branch starts from the state the same "
           "recorded actions reach in the replay, not the recorded one: the candidates of a state still share its replayed state, so relevance and the "
           "within-state AUC are unaffected, but the state's bag outcome (the \"by bag\" rows) is the recorded "
           "episode's. Branch success of the states:", "", "| states | count | branch success |", "| --- | --- | --- |"]
  for name, v in r["branch_success"].items():
    rate = "-" if v["states"] == 0 else f"{100 * v['success']:.1f}%"
    lines.append(f"| {name} | {v['states']} | {rate} |")
  return lines


def _state_source_line(d) -> str:
  """Where the branched states come from: the rollouts' recorded carries, or a replay of the prefix."""
  if d.get("state_source") == "recorded":
    return ("Each branch starts from its bag's exact simulator state, recorded by the rollouts before the call "
            f"(largest difference of the branched observation from the bag's: {d['replay_max_abs_diff']:.2g}).")
  return ("States are rebuilt by replaying each episode's prefix from its reset key and recorded chunks "
          f"(largest difference of the replayed observation from the stored one: {d['replay_max_abs_diff']:.2g}).")


def _headroom_lines(h) -> list[str]:
  """The headroom paragraph of the branches section; nothing for a work directory from before it."""
  if not h:
    return []
  by_pos = ", ".join(f"{q}: {100 * v['gain']:+.1f}" for q, v in h["by_position"].items())
  return ["", f"**Headroom of choosing among the policy's chunks**: a split-half oracle (each state's best "
          f"candidate on half the continuation seeds, scored on the other half) adds {100 * h['gain']:+.1f} points "
          f"[95% CI {100 * h['lo']:+.1f}, {100 * h['hi']:+.1f}] over the mean candidate (by position: {by_pos}): "
          "a lower bound of what a perfect re-ranker of these samples adds per decision (its picks rest on half the "
          "seeds)"
          + (f"; picking and scoring on the same seeds, an upper bound, gives {100 * h['gain_same_seeds']:+.1f}"
             if "gain_same_seeds" in h else "")
          + (f"; on the {h['undecided']['states']} undecided states (outcome not the same for every candidate and "
             f"seed) {100 * h['undecided']['gain']:+.1f} and {100 * h['undecided']['gain_same_seeds']:+.1f}"
             if h.get("undecided", {}).get("states") else "")
          + ". Both are per decision: a re-ranker that chooses at every call can add up such gains. Variance of the outcome "
          f"{h['var_total']:.4f}: between states {h['var_states']:.4f} ({100 * h['var_states'] / max(h['var_total'], 1e-12):.0f}%), "
          f"between candidates {h['var_candidates']:.4f} (continuation noise alone gives {h['var_candidates_null']:.4f}), "
          f"continuation noise {h['var_noise']:.4f}."]


def _value_guide_lines(v) -> list[str]:
  """How the action-value guide's training length was chosen (nothing for older work directories)."""
  if not v or v.get("select") != "held_out" or "held_out_loss" not in v:
    return []
  return ["", f"Action-value guide: {v['steps']} of at most {v['max_steps']} Adam steps, chosen on the out-of-fold "
          f"loss (held-out soft cross-entropy {v['held_out_loss']:.4f} there, {v['held_out_loss_last']:.4f} after "
          f"all steps; the entropy of the states' own success rates, the loss of a guide that knew them, is "
          f"{v['entropy_floor']:.4f})."]


def branches_section(branches_dir: str, out: str, plots: list) -> list[str]:
  """The report's "Does the guide rank actions?" section (and its plot) from the branches stage."""
  with open(os.path.join(branches_dir, "diagnostics.json")) as f:
    d = json.load(f)
  arrays = checkpoint.load_arrays(os.path.join(branches_dir, "branches.npz"))
  rel = d["relevance"]
  lines = ["", "## Does the guide rank actions?", "",
           f"Counterfactual branch rollouts (`branches` stage): {d['num_states']} states along the "
           + ("episodes the stage rolled out itself (fresh seeds, none of the guides' training bags) of "
              if d.get("episodes_from") == "branches" else "rollouts of ")
           + f"epoch {d['epoch']}, {d['num_candidates']} policy chunks each, every chunk executed and the episode "
           f"continued with the unguided policy under {d['num_continuations']} seeds (common to the candidates); "
           f"{d['num_states'] * d['num_candidates'] * d['num_continuations']} branch episodes, success "
           f"{100 * d['base_success']:.1f}%"
           + (" (states at fixed call indices: the decision states before the expert's task is done)"
              if d.get("state_index") == "call" else "") + ". " + _state_source_line(d),
           *(_replay_lines(d.get("replay")) if d.get("state_source") != "recorded" else []), "",
           f"**Action relevance**: in {100 * rel['share']:.1f}% of the states the candidates' success differs "
           "beyond the continuation noise (within-state permutation test at 5%); "
           + (f"the same outcomes shuffled within each state (no action effect) give {100 * rel['null_share']:.1f}% "
              f"(largest of the shuffles {100 * rel['null_share_max']:.1f}%: states whose outcomes are all equal can never "
              f"reject, so the null share is below 5%); one test over all states, p = {rel['global_p']:.3g}; "
              if "null_share" in rel else "at most 5% under no effect of the action; ")
           + f"mean spread (best - worst candidate) {rel['spread_mean']:.2f}.", "",
           "| states | share relevant | mean spread |", "| --- | --- | --- |"]
  where = "call" if d.get("state_index") == "call" else "position"
  for group in ("by_outcome", "by_bag", "by_position"):
    for g, v in rel.get(group, {}).items():
      label = {"by_bag": f"{g} bags", "by_position": f"{where} {g}", "by_outcome": f"{g} states"}[group]
      lines.append(f"| {label} ({v['states']}) | {100 * v['share']:.1f}% | {v['spread']:.2f} |")
  lines += _headroom_lines(d.get("headroom"))
  lines += ["", "**Within-state AUC** of each scorer against the candidates' branch success (pooled over the "
            "pairs of candidates of one state whose success differs; 0.5 = no ranking; bootstrap 95% interval "
            "over states; the classifiers score log P(SR) - log P(FR) of the clean chunk):", "",
            "| scorer | AUC | 95% CI | states | pairs |", "| --- | --- | --- | --- | --- |"]
  for name, v in d["auc"].items():
    lines.append(f"| {name} | {v['auc']:.3f} | [{v['lo']:.3f}, {v['hi']:.3f}] | {v['states']} | {v['pairs']} |")
  lines += ["", "Only undecided states have pairs whose success differs: the AUC is a statistic of those states alone."]
  lines += _value_guide_lines(d.get("value_guide"))
  lines += ["", "**Gradient anatomy** (RMS per element of the gradient of log P(SR) / log P(FR) w.r.t. the action "
            "chunk and the observation chunk, on the classifiers' training instances, at k = 0):", "",
            "| z | class | instances | mean P(FR) | grad log P(SR) act / obs | grad log P(FR) act / obs |",
            "| --- | --- | --- | --- | --- | --- |"]
  for z, per in d["gradient_anatomy"].items():
    for cname in ("SR", "FR", "IR"):
      v = per[cname]
      lines.append(f"| {z} | {cname} | {v['count']} | {v['p_fr']:.3f} | {v['grad_log_p_sr']['act']:.3g} / "
                   f"{v['grad_log_p_sr']['obs']:.3g} | {v['grad_log_p_fr']['act']:.3g} / {v['grad_log_p_fr']['obs']:.3g} |")
  lines += ["", "Training recall SR / FR / IR of the classifier against one trained on the same labels with the "
            "actions zeroed (observation only):", "", "| z | full | observation only |", "| --- | --- | --- |"]
  for z in d["recall_SR_FR_IR"]["full"]:
    fmt = lambda v: " / ".join(f"{x:.2f}" for x in v)
    lines.append(f"| {z} | {fmt(d['recall_SR_FR_IR']['full'][z])} | {fmt(d['recall_SR_FR_IR']['observation only'][z])} |")
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  rate = np.asarray(arrays["success"], np.float64).mean(-1)  # (S, N)
  order = np.argsort(rate.mean(1))
  fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
  srt = np.sort(rate, axis=1)[order]
  axes[0].imshow(srt.T, aspect="auto", cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
  axes[0].set_xlabel("state (sorted by mean success)")
  axes[0].set_ylabel("candidate (sorted)")
  axes[0].set_title("branch success by candidate")
  names = list(d["auc"])
  vals = np.array([d["auc"][k]["auc"] for k in names])
  err = np.array([[d["auc"][k]["auc"] - d["auc"][k]["lo"] for k in names], [d["auc"][k]["hi"] - d["auc"][k]["auc"] for k in names]])
  axes[1].errorbar(vals, np.arange(len(names)), xerr=np.nan_to_num(err), fmt="o", capsize=3)
  axes[1].axvline(0.5, color="k", ls="--")
  axes[1].set_yticks(np.arange(len(names)), names, fontsize=7)
  axes[1].set_xlabel("within-state AUC (95% CI)")
  axes[1].set_title("does the scorer rank actions?")
  fig.tight_layout()
  fig.savefig(os.path.join(out, "branches.png"), dpi=120)
  plt.close(fig)
  plots.append("branches.png")
  return lines
