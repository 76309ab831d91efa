"""Figure 4: wall time of a sweep per stage, the time after base-policy training against the
15-minute target, and the evaluation's episodes per second.

Runs (or resumes) the sweep in a child process when asked, then reads what the work directory
holds: every finished stage's stage.json (its wall time incl. compiles, checked against the
fingerprint of the workdir's config.json, so a stale stage is not counted) and the evaluation's
per-method ``<method>.npz`` (wall time and episode count of each method).

  python -m benchmarks.sweep --workdir=workdir/square_full --run -- --config=configs/square.py
  python -m benchmarks.sweep --workdir=workdir/square_full          # only read a finished sweep

Everything after ``--`` goes to ``python -m experiments.sweep`` (``--workdir`` is added).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from typing import Any

# The stages that train the base policy; the target counts everything after them.
BASE_STAGES = ("demos", "policy")
GPU_TARGET_MIN = 15.0  # one GPU, the full preset


def parse_args(argv=None) -> argparse.Namespace:
  argv = list(sys.argv[1:] if argv is None else argv)
  sweep_argv = []
  if "--" in argv:
    i = argv.index("--")
    argv, sweep_argv = argv[:i], argv[i + 1:]
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--workdir", required=True, help="the sweep's work directory")
  p.add_argument("--run", action="store_true",
                 help="run or resume `python -m experiments.sweep --workdir=<workdir> <args after -->` first")
  p.add_argument("--target_min", type=float, default=None,
                 help=f"target for the stages after base-policy training (default: {GPU_TARGET_MIN:g} min where "
                      f"the stages ran on a GPU; none on a CPU)")
  p.add_argument("--out", default=os.path.join("benchmarks", "results", "sweep.json"), help="JSON output path")
  args = p.parse_args(argv)
  if args.target_min is not None and args.target_min <= 0:
    p.error(f"--target_min must be > 0, got {args.target_min}")
  if args.run and not any(a.startswith("--config") for a in sweep_argv):
    p.error("--run needs the sweep's flags after --, at least --config=configs/<task>.py")
  if any(a.startswith("--workdir") for a in sweep_argv):
    p.error("give --workdir once, before --; it is passed on to the sweep")
  args.sweep_argv = sweep_argv
  return args


def run_sweep(workdir: str, sweep_argv: list[str]) -> dict[str, Any]:
  """Runs the sweep as a child process (its own JAX start-up, as a user runs it); rc and wall time."""
  cmd = [sys.executable, "-m", "experiments.sweep", f"--workdir={workdir}", *sweep_argv]
  print("running: " + " ".join(cmd), flush=True)
  start = time.perf_counter()
  rc = subprocess.call(cmd)
  wall = time.perf_counter() - start
  print(f"sweep exit status {rc} after {wall:.1f} s", flush=True)
  return {"cmd": cmd, "rc": rc, "process_wall_s": wall}


def collect(workdir: str) -> dict[str, Any]:
  """Per-stage wall times of the finished stages whose fingerprint matches the workdir's config.

  A stage's wall time is the sum over the processes that worked on it (a resumed stage counts
  every run); ``runs`` and ``backends`` say how many and on what (unknown in a stage.json written
  before the runs were recorded). Returns {"task", "stages": {stage: {"wall_s", "summary", "runs",
  "backends"}}, "methods": {name: {"wall_s", "episodes"}}, "missing": [stages not finished],
  "backends": [every backend a stage ran on]}. Raises SystemExit naming what is wrong with the
  work directory.
  """
  from ppguide_jax import checkpoint
  from ppguide_jax import pipeline
  from ppguide_jax.pipeline import api

  try:
    cfg, wd = api.open_workdir(workdir)
  except checkpoint.CheckpointError as e:
    raise SystemExit(f"--workdir: {e}") from e
  stages, missing = {}, []
  for stage in pipeline.STAGES:
    if stage not in wd.fps:  # an optional stage this config leaves off
      continue
    rec = wd.record(stage)
    if rec is None:
      missing.append(stage)
    else:
      runs = rec.get("runs", [])
      stages[stage] = {"wall_s": float(rec["wall_s"]), "summary": rec.get("summary", {}), "runs": len(runs) or 1,
                       "backends": sorted({r.get("backend", "?") for r in runs})}
  methods = {}
  eval_dir = wd.done_dir("evaluation") if "evaluation" in stages else wd.partial_dir("evaluation")
  # an unfinished stage counts only if begun with the same config
  current = "evaluation" in stages or wd.partial_is_current("evaluation")
  for name in cfg.eval.methods:
    npz = os.path.join(eval_dir, f"{name}.npz")
    if current and os.path.exists(npz):
      r = checkpoint.load_arrays(npz)
      methods[name] = {"wall_s": float(r["wall_s"]), "episodes": int(r["episodes"]),
                       "test_success": float(r["test"].mean())}
  backends = sorted({b for rec in stages.values() for b in rec["backends"]})
  return {"task": cfg.task, "methods_configured": list(cfg.eval.methods), "stages": stages, "methods": methods,
          "missing": missing, "backends": backends}


def evaluation_wall(data: dict[str, Any]) -> float | None:
  """The evaluation's wall time: the stage's own, or the sum of its methods' if larger.

  The stage's own sums every process that worked on it; a stage.json written before stage times
  were summed over resumes records only the last process's, and then the methods' sum (each
  method's .npz keeps the time it took when it ran) is the honest figure.
  """
  if "evaluation" not in data["stages"]:
    return None
  return max(data["stages"]["evaluation"]["wall_s"], sum(m["wall_s"] for m in data["methods"].values()))


def report(data: dict[str, Any], target_min: float | None, run_wall: float | None = None) -> str:
  from benchmarks.common import markdown_table

  lines = [f"## Sweep of {data['task']}: wall time per stage (incl. compiles, summed over resumed runs)", ""]
  rows, walls = [], {}
  for stage, rec in data["stages"].items():
    wall = evaluation_wall(data) if stage == "evaluation" else rec["wall_s"]
    walls[stage] = wall
    note = "base-policy training" if stage in BASE_STAGES else "after training"
    if rec.get("runs", 1) > 1:
      note += f"; {rec['runs']} runs"
    if rec.get("backends"):
      note += f"; on {'/'.join(rec['backends'])}"
    rows.append([stage, f"{wall:.1f} s", note])
  for name, m in data["methods"].items():
    rows.append([f"evaluation: {name}", f"{m['wall_s']:.1f} s",
                 f"{m['episodes']} episodes, {m['episodes'] / m['wall_s']:.1f} episodes/s, test success "
                 f"{m['test_success']:.3f}"])
  lines.append(markdown_table(["stage", "wall time", "note"], rows))
  lines.append("")
  after = [s for s in walls if s not in BASE_STAGES]
  if data["missing"]:
    lines.append(f"Not finished (not counted): {', '.join(data['missing'])}.")
  total_after = sum(walls[s] for s in after)
  backends = data.get("backends", [])
  on_gpu_only = not backends or all(b in ("gpu", "cuda", "rocm") for b in backends)  # unknown: as before
  partial = " (partial: not every stage is finished)" if data["missing"] else ""
  head = f"After base-policy training ({', '.join(after)}): {total_after:.1f} s = {total_after / 60:.1f} min{partial}"
  if target_min is None and not on_gpu_only:
    # The default target is a one-GPU figure: a run on another backend is reported, not judged.
    lines.append(f"{head}; the {GPU_TARGET_MIN:g}-minute target is for one GPU and the stages ran on "
                 f"{'/'.join(backends)}: not compared (give --target_min to compare).")
  else:
    target_min = GPU_TARGET_MIN if target_min is None else target_min
    status = "ok" if total_after <= 60 * target_min else "MISS"
    lines.append(f"{head}; target {target_min:g} min: {status}.")
  lines.append(f"Every finished stage: {sum(walls.values()):.1f} s = {sum(walls.values()) / 60:.1f} min.")
  if run_wall is not None:
    lines.append(f"The sweep process of this run (JAX start-up and cached stages included): {run_wall:.1f} s.")
  if data["methods"]:
    n = sum(m["episodes"] for m in data["methods"].values())
    t = sum(m["wall_s"] for m in data["methods"].values())
    lines.append(f"Evaluation: {n} episodes in {t:.1f} s = {n / t:.1f} episodes/s, one compile per "
                 f"evaluator included.")
  return "\n".join(lines)


def run(args: argparse.Namespace) -> dict[str, Any]:
  from benchmarks import common

  result: dict[str, Any] = {"figure": "sweep", "workdir": args.workdir, "target_min": args.target_min}
  if args.run:  # before this process touches a device: the child needs the whole GPU
    result["run"] = run_sweep(args.workdir, args.sweep_argv)
  env = result["env"] = common.environment()
  print(f"# Figure 4: sweep wall time (benchmarks/sweep.py)\n\njax {env['jax']}, backend {env['backend']}, "
        f"device {env['device_kind']} x{env['device_count']} (this process; the sweep ran "
        f"{'in its child process, on this machine' if args.run else 'wherever it ran: see its report.md'})\n",
        flush=True)
  data = collect(args.workdir)
  result.update(data)
  result["evaluation_wall_s"] = evaluation_wall(data)
  run_wall = result["run"]["process_wall_s"] if args.run else None
  return common.finish(args.out, result, report(data, args.target_min, run_wall))


def main(argv=None):
  result = run(parse_args(argv))
  rc = result.get("run", {}).get("rc", 0)
  if rc:  # the figures of what finished are printed; the failure still shows in the exit status
    raise SystemExit(f"the sweep exited with status {rc}; the table above counts only its finished stages")


if __name__ == "__main__":
  main()
