"""The paper-style report: Table I with 95% Wilson intervals and paired tests, plots, timings."""
from __future__ import annotations

import csv
import json
import math
import os

import jax
import numpy as np

from ppguide_jax import checkpoint


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
  """95% Wilson score interval of a binomial proportion."""
  if n == 0:
    return float("nan"), float("nan")
  p = successes / n
  denom = 1 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(a: np.ndarray, b: np.ndarray) -> float:
  """Two-sided exact McNemar p-value of paired binary outcomes (same seeds)."""
  a, b = np.asarray(a, bool), np.asarray(b, bool)
  n01, n10 = int(np.sum(~a & b)), int(np.sum(a & ~b))
  n = n01 + n10
  if n == 0:
    return 1.0
  k = min(n01, n10)
  p = 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
  return min(1.0, p)


def _load_methods(cfg, eval_dir):
  return {m: checkpoint.load_arrays(os.path.join(eval_dir, f"{m}.npz")) for m in cfg.eval.methods}


def table_rows(cfg, results) -> list[dict]:
  rows = []
  base = results.get("DP")
  for ci, epoch in enumerate(cfg.eval.epochs):
    for name, r in results.items():
      test = np.asarray(r["test"][ci], bool)
      lo, hi = wilson_interval(int(test.sum()), test.size)
      row = {"task": cfg.task, "epoch": int(epoch), "method": name, "success": float(test.mean()),
             "ci_low": lo, "ci_high": hi, "episodes": int(test.size),
             # float32 grid values, printed as the config wrote them (0.03, not 0.0299999993).
             "z": float(f"{float(r['z']):.6g}"), "w_sr": float(f"{float(r['w_sr']):.6g}"),
             "w_fr": float(f"{float(r['w_fr']):.6g}")}
      if base is not None:
        b = np.asarray(base["test"][ci], bool)
        row["diff_vs_dp"] = float(test.mean() - b.mean())
        row["p_vs_dp"] = mcnemar_exact(b, test) if name != "DP" else float("nan")
      rows.append(row)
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


def _plots(cfg, results, mil_outputs, out) -> list[str]:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  written = []
  guided = {m: r for m, r in results.items() if "val" in r}
  dp = results.get("DP")
  z_grid, w_sr_grid, w_fr_grid = np.asarray(cfg.z_grid), np.asarray(cfg.eval.w_sr_grid), np.asarray(cfg.eval.w_fr_grid)
  def sensitivity_plot(x, curves, xlabel, ylabel, title, name):
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for label, y in curves:
      ax.plot(x, y, "o-", label=label)
    if dp is not None:
      ax.axhline(np.asarray(dp["test"]).mean(), color="k", ls="--", label="DP (test seeds)")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{cfg.task}: {title}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(out, name), dpi=120)
    plt.close(fig)
    written.append(name)

  if guided:
    shape = (len(z_grid), len(w_sr_grid), len(w_fr_grid))
    val = {m: np.asarray(r["val"]).mean(axis=(0, 2)).reshape(shape) for m, r in guided.items()}
    # Figure 4: validation success vs w_fr (mean over checkpoints) at each method's best z and w_sr.
    best = {m: np.unravel_index(int(r["best"]), shape) for m, r in guided.items()}
    sensitivity_plot(w_fr_grid, [(f"{m} (z={z_grid[best[m][0]]}, w_sr={w_sr_grid[best[m][1]]})",
                                  val[m][best[m][0], best[m][1]]) for m in guided],
                     "w_fr (guidance strength)", "success rate (validation)", "success vs guidance strength",
                     "success_vs_strength.png")
    # Figure 5: validation success vs z threshold (mean over checkpoints and the weight grid).
    sensitivity_plot(z_grid, [(m, val[m].reshape(len(z_grid), -1).mean(1)) for m in guided],
                     "z-score threshold", "success rate (validation, mean over weights)", "success vs z threshold",
                     "success_vs_z.png")
  # MIL attention along a few successful and failed trajectories, SR / FR instances marked.
  att, bags, labels = mil_outputs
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
  fig.savefig(os.path.join(out, "mil_attention.png"), dpi=120)
  plt.close(fig)
  written.append("mil_attention.png")
  return written


def write_report(cfg, root: str, dirs: dict, timings: dict, out: str) -> dict:
  """Writes report.md, results.csv and PNG plots into ``out``."""
  results = _load_methods(cfg, dirs["evaluation"])
  rows = table_rows(cfg, results)
  fields = ["task", "epoch", "method", "success", "ci_low", "ci_high", "diff_vs_dp", "p_vs_dp", "episodes",
            "z", "w_sr", "w_fr"]
  with open(os.path.join(out, "results.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)
  mil_outputs = _load_mil_outputs(dirs)
  plots = _plots(cfg, results, mil_outputs, out)
  stage_summaries = {}
  for stage, d in dirs.items():
    path = os.path.join(d, "stage.json")
    if os.path.exists(path):
      with open(path) as f:
        stage_summaries[stage] = json.load(f)["summary"]
  lines = [f"# PPGuide on `{cfg.task}` (preset `{cfg.preset}`, seed {cfg.seed})", "",
           "Success rate on fresh test seeds; guided methods use the grid cell (z, w_sr, w_fr) with the best "
           "validation success (separate seeds) averaged over the evaluation checkpoints. 95% Wilson intervals; "
           "p: exact McNemar test against DP on the same seeds (paired episodes).", ""]
  lines.append("| epoch | method | success | 95% CI | vs DP | p vs DP | episodes | z | w_sr | w_fr |")
  lines.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
  for r in rows:
    diff = f"{100 * r['diff_vs_dp']:+.1f}" if "diff_vs_dp" in r else ""
    p = f"{r['p_vs_dp']:.3f}" if "p_vs_dp" in r and not math.isnan(r["p_vs_dp"]) else ""
    guided = not math.isnan(r["z"])
    cell = f"{r['z']:g} | {r['w_sr']:g} | {r['w_fr']:g}" if guided else " |  | "
    lines.append(f"| {r['epoch']} | {r['method']} | {100 * r['success']:.1f}% | [{100 * r['ci_low']:.1f}, "
                 f"{100 * r['ci_high']:.1f}] | {diff} | {p} | {r['episodes']} | {cell} |")
  lines += ["", "## Stages", "", "| stage | wall time (s) | summary |", "| --- | --- | --- |"]
  for stage in dirs:
    if stage == "report":
      continue
    summary = json.dumps(stage_summaries.get(stage, {}), default=str)
    lines.append(f"| {stage} | {timings.get(stage, float('nan')):.1f} | {summary} |")
  att, bags, labels = mil_outputs
  diag = mil_diagnostics(att, bags["mask"], bags["success"], labels, cfg.z_grid)
  mil_summary = stage_summaries.get("mil", {})
  if "val_bag_accuracy" in mil_summary:
    generalisation = (f"MIL bag accuracy: train {mil_summary['train_bag_accuracy']:.3f}, held-out "
                      f"{mil_summary['val_bag_accuracy']:.3f} over {mil_summary['num_val_bags']} bags "
                      f"(majority class {mil_summary['val_majority_accuracy']:.3f}, held-out BCE "
                      f"{mil_summary['val_loss']:.3f}); a held-out accuracy near the majority share means "
                      "the MIL memorised its training bags.")
    if "val_loss_min" in mil_summary:
      generalisation += (f" The held-out BCE was lowest ({mil_summary['val_loss_min']:.3f}) after "
                         f"{mil_summary['val_loss_min_step']} updates; the labels come from the parameters "
                         f"after {mil_summary['selected_step']} (`mil.select` = {mil_summary['select']}).")
  else:
    generalisation = "MIL bag accuracy: no bags held out (`mil.val_fraction` = 0)."
  lines += ["", "## Where the MIL looks", "", generalisation, "",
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
  ev = stage_summaries.get("evaluation", {}).get("wall_s_by_method", {})
  total_eps = sum(int(r["episodes"]) for r in results.values())
  total_s = sum(float(r["wall_s"]) for r in results.values())
  lines += ["", f"Evaluation: {total_eps} episodes in {total_s:.1f} s ({total_eps / max(total_s, 1e-9):.1f} "
            "episodes/s, compile included); per method: " + ", ".join(f"{k} {v:.1f} s" for k, v in ev.items()), ""]
  lines += [f"![{p}]({p})" for p in plots]
  lines += ["", f"JAX {jax.__version__}, backend {jax.default_backend()}, devices: "
            f"{', '.join(d.device_kind for d in jax.local_devices())}."]
  with open(os.path.join(out, "report.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
  return {"rows": len(rows), "plots": plots}
