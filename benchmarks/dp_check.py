"""Prints the DP-in-range check of each task from its work directory (device_dp_check.sh).

  python3 -m benchmarks.dp_check <parent folder of <task>/ work directories> [--out=check.json]

For each task: the base policy's success by checkpoint from its `rollouts` stage (the check runs
that stage on the rollout epochs and the evaluation epochs), whether the evaluation checkpoints'
success lies in [low, high] (default 20-80%), and every finished stage's wall time with the card
it ran on. A task whose stages are not all finished is listed with what is.
"""
from __future__ import annotations

import argparse
import glob
import json
import os


def task_row(workdir: str, eval_epochs=(500, 550), low: float = 0.2, high: float = 0.8) -> dict:
  """One task's check from its work directory's stage.json files."""
  stages = {os.path.basename(os.path.dirname(p)): json.load(open(p))
            for p in sorted(glob.glob(os.path.join(workdir, "*", "stage.json")))}
  row = {"task": os.path.basename(os.path.normpath(workdir)),
         "wall_s": {k: round(float(v.get("wall_s", 0.0)), 1) for k, v in stages.items()},
         "fingerprints": {k: v.get("fingerprint") for k, v in stages.items()},
         "device": sorted({r.get("device", "?") for v in stages.values() for r in v.get("runs", [])})}
  demos = stages.get("demos", {}).get("summary", {})
  row["demos"] = {k: demos.get(k) for k in ("expert_success", "num_train_demos", "mean_length")}
  policy = stages.get("policy", {}).get("summary", {})
  row["policy"] = {k: policy.get(k) for k in ("num_windows", "final_loss")}
  by_epoch = stages.get("rollouts", {}).get("summary", {}).get("success_by_epoch")
  row["success_by_epoch"] = by_epoch
  if by_epoch:
    ev = [by_epoch.get(str(e)) for e in eval_epochs]
    row["eval_success"] = ev
    row["in_range"] = all(v is not None and low <= v <= high for v in ev)
  return row


def render(rows: list[dict]) -> str:
  lines = ["| task | expert | train demos (mean length) | windows | success by epoch | eval in range | "
           "wall s: demos / policy / rollouts | card |", "|" + " --- |" * 8]
  for r in rows:
    d, p = r["demos"], r["policy"]
    by = r["success_by_epoch"]
    succ = " / ".join(f"{k}: {100 * v:.0f}%" for k, v in by.items()) if by else "not finished"
    w = r["wall_s"]
    walls = " / ".join(f"{w[s]:.0f}" if s in w else "-" for s in ("demos", "policy", "rollouts"))
    lines.append(f"| {r['task']} | {d.get('expert_success')} | {d.get('num_train_demos')} ({d.get('mean_length')}) | "
                 f"{p.get('num_windows')} | {succ} | {r.get('in_range', '-')} | {walls} | "
                 f"{', '.join(r['device'])} |")
  return "\n".join(lines)


def main() -> None:
  ap = argparse.ArgumentParser()
  ap.add_argument("parent")
  ap.add_argument("--out", default="")
  ap.add_argument("--eval_epochs", default="500,550")
  a = ap.parse_args()
  epochs = tuple(int(e) for e in a.eval_epochs.split(","))
  rows = [task_row(d, epochs) for d in sorted(glob.glob(os.path.join(a.parent, "*", ""))) if os.path.isdir(d)]
  print(render(rows))
  if a.out:
    with open(a.out, "w") as f:
      json.dump(rows, f, indent=1)


if __name__ == "__main__":
  main()
