"""The paper's Table I across tasks and Table II (heterogeneous), assembled from per-task sweeps.

A table run is a list of ``TaskRun`` (task, preset, work directory), checked up front
(``plan``: unknown tasks and task configs that fail validation are named before any work), run
or resumed one after the other (``run_tasks``: a task whose report is finished for its current
config is skipped; one that fails is recorded and the others go on), then assembled from what is
finished (``assemble``; a task whose evaluation is partial contributes the methods it finished):
success with its 95% interval, the paired difference to DP on the same test seeds with its
interval and the exact McNemar p (the rows of ``report.table_rows``), next to the paper's number
for that cell. ``write_table`` writes ``table.md``, ``table.csv`` and ``table.png`` (``plot_table``); missing
cells are listed. The table config's ``common_overrides`` (Table I) and ``hetero_overrides``
(Table II) apply to every task of their table, before the task's own ``overrides``.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import subprocess
import sys
import time
from typing import Any, Callable, Optional, Sequence

from ppguide_jax import checkpoint
from ppguide_jax import config as config_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# The paper's Table I (arXiv 2603.10980, "Benchmark Evaluation Results"; 50 episodes a cell):
# task -> method -> (epoch 500, epoch 550) success.
PAPER_TABLE_I = {
    "stack_d1": {"DP": (0.92, 0.92), "DP-SS": (0.88, 0.90), "PPGuide-SS": (0.92, 0.90), "PPGuide-CG": (0.94, 0.94),
                 "PPGuide": (0.94, 0.94)},
    "stack_three_d1": {"DP": (0.28, 0.30), "DP-SS": (0.24, 0.26), "PPGuide-SS": (0.32, 0.34),
                       "PPGuide-CG": (0.36, 0.32), "PPGuide": (0.34, 0.28)},
    "coffee_d2": {"DP": (0.54, 0.46), "DP-SS": (0.44, 0.60), "PPGuide-SS": (0.56, 0.60), "PPGuide-CG": (0.58, 0.58),
                  "PPGuide": (0.58, 0.58)},
    "coffee_prep_d1": {"DP": (0.16, 0.18), "DP-SS": (0.14, 0.14), "PPGuide-SS": (0.24, 0.20),
                       "PPGuide-CG": (0.20, 0.24), "PPGuide": (0.20, 0.22)},
    "kitchen_d1": {"DP": (0.52, 0.40), "DP-SS": (0.38, 0.36), "PPGuide-SS": (0.44, 0.38), "PPGuide-CG": (0.54, 0.44),
                   "PPGuide": (0.52, 0.44)},
    "mug_cleanup_d1": {"DP": (0.26, 0.26), "DP-SS": (0.24, 0.34), "PPGuide-SS": (0.34, 0.32),
                       "PPGuide-CG": (0.32, 0.32), "PPGuide": (0.30, 0.36)},
    "square": {"DP": (0.62, 0.58), "DP-SS": (0.58, 0.56), "PPGuide-SS": (0.68, 0.60), "PPGuide-CG": (0.72, 0.68),
               "PPGuide": (0.72, 0.66)},
    "transport": {"DP": (0.60, 0.68), "DP-SS": (0.54, 0.58), "PPGuide-SS": (0.62, 0.62), "PPGuide-CG": (0.68, 0.74),
                  "PPGuide": (0.68, 0.76)},
}
PAPER_EPOCHS_I = (500, 550)
# Table II ("Heterogeneous Evaluation Results"): the guide of epochs 250-450 on later checkpoints.
PAPER_TABLE_II = {"square": {"DP": (0.54, 0.60, 0.62, 0.62), "PPGuide": (0.70, 0.60, 0.68, 0.70)},
                  "transport": {"DP": (0.56, 0.68, 0.74, 0.58), "PPGuide": (0.74, 0.72, 0.70, 0.70)}}
PAPER_EPOCHS_II = (1300, 1400, 1500, 1600)

COLUMNS = ("table", "task", "epoch", "method", "success", "ci_low", "ci_high", "episodes", "diff_vs_dp", "diff_low",
           "diff_high", "p_vs_dp", "p_holm", "mde", "paper", "paper_diff_vs_dp")


@dataclasses.dataclass(frozen=True)
class TaskRun:
  """One sweep of the table: ``table`` "I" or "II", its task, preset, config and work directory."""
  table: str
  task: str
  preset: str
  config_path: str
  workdir: str
  overrides: tuple[str, ...] = ()
  # The task's loaded config (``plan`` loads and validates it once; None: load it when needed).
  cfg: Any = dataclasses.field(default=None, compare=False, repr=False)

  def config(self):
    """The task's config: the one ``plan`` loaded, else ``configs/<task>.py`` loaded now."""
    return self.cfg if self.cfg is not None else load_task_config(self.config_path, self.preset, self.overrides)

  @property
  def name(self) -> str:
    return f"{self.task}:{self.preset}"


@dataclasses.dataclass
class TaskStatus:
  """What ``run_tasks`` did with a TaskRun: "skipped" (finished before), "done", "failed"."""
  run: TaskRun
  state: str
  wall_s: float = 0.0
  error: str = ""


def task_config_path(task: str) -> str:
  return os.path.join(ROOT, "configs", f"{task}.py")


def load_task_config(path: str, preset: str, overrides: Sequence[str] = ()):
  """``configs/<task>.py``'s get_config(preset) with ``--config.a.b=value`` overrides applied.

  Parsed by ml_collections' config flags on a private flag registry, exactly as the sweep's own
  command line parses them, so the table's fingerprint checks see the config the sweep runs.
  Raises ValueError naming the override that does not parse or names no field.
  """
  from absl import flags
  from ml_collections import config_flags
  argv = ["table", f"--config={path}:{preset}", *overrides]
  fv = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "task config", flag_values=fv, lock_config=True, sys_argv=argv)
  try:
    fv(argv)
  except (flags.Error, AttributeError, KeyError) as e:
    raise ValueError(f"overrides {list(overrides)}: {e}") from None
  return fv.config


def plan(table_cfg, workdir: str) -> list[TaskRun]:
  """The sweeps of a table config, each task's config loaded and validated (before any work).

  Raises:
    ValueError naming the task (unknown, no config file, or its config's first problem).
  """
  from ppguide_jax.envs import list_envs
  known = set(list_envs())
  workdir = os.path.abspath(workdir)  # the sweeps run with the repository as their folder
  runs = []
  common = {"I": tuple(table_cfg.get("common_overrides", ())), "II": tuple(table_cfg.get("hetero_overrides", ()))}
  for table, tasks, preset in (("I", tuple(table_cfg.tasks), table_cfg.preset),
                               ("II", tuple(table_cfg.hetero_tasks), table_cfg.hetero_preset)):
    for task in tasks:
      if task not in known:
        raise ValueError(f"table config: unknown task {task!r} (Table {table}); expected some of {sorted(known)}")
      path = task_config_path(task)
      if not os.path.isfile(path):
        raise ValueError(f"table config: task {task!r} has no config file {path}")
      # The table's settings for every task of its table, then the task's own (which win).
      overrides = common[table] + tuple(table_cfg.get("overrides", {}).get(task, ()))
      try:
        cfg = load_task_config(path, preset, overrides)
        config_lib.validate_config(cfg)
      except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise ValueError(f"table config: task {task!r} (preset {preset!r}): {e}") from None
      runs.append(TaskRun(table=table, task=task, preset=preset, config_path=path,
                          workdir=os.path.join(workdir, f"{task}_{preset}"), overrides=overrides, cfg=cfg))
  return runs


def is_finished(run: TaskRun) -> bool:
  """Whether the task's report is finished for its current config (a rerun would do nothing)."""
  from ppguide_jax.pipeline.workdir import STAGE_FILE, fingerprints
  path = os.path.join(run.workdir, "report", STAGE_FILE)
  if not os.path.isfile(path):
    return False
  import json
  try:
    with open(path) as f:
      rec = json.load(f)
  except (OSError, ValueError):
    return False
  cfg = run.config()
  return rec.get("fingerprint") == fingerprints(cfg)["report"]


def sweep_command(run: TaskRun, until: str | None = None) -> list[str]:
  """The task's sweep command line (``until``: stop after that stage)."""
  return ([sys.executable, "-m", "experiments.sweep", f"--config={run.config_path}:{run.preset}",
           f"--workdir={run.workdir}", *run.overrides] + ([f"--until={until}"] if until else []))


def select(runs: Sequence[TaskRun], only: Sequence[str]) -> list[TaskRun]:
  """The runs named in ``only`` ("task" for its every table, "task:I" / "task:II" for one), in
  the table's order; all when ``only`` is empty. Raises ValueError naming an entry that matches none."""
  if not only:
    return list(runs)
  picked = []
  for entry in only:
    task, _, which = str(entry).partition(":")
    hits = [r for r in runs if r.task == task and (not which or r.table == which)]
    if not hits:
      raise ValueError(f"--only: {entry!r} names no sweep of this table config (its sweeps: "
                       f"{', '.join(f'{r.task}:{r.table}' for r in runs)})")
    picked += [r for r in hits if r not in picked]
  return [r for r in runs if r in picked]


def subprocess_runner(run: TaskRun, log: Callable[[str], None], until: str | None = None) -> tuple[int, str]:
  """Runs one task's sweep in its own process (a crash or OOM cannot take the table down);
  streams its output to ``<workdir>.log``; returns (exit status, its last line)."""
  os.makedirs(os.path.dirname(os.path.abspath(run.workdir)), exist_ok=True)
  last = ""
  with open(run.workdir.rstrip("/") + ".log", "a") as logf:
    proc = subprocess.Popen(sweep_command(run, until), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
      for line in proc.stdout:
        logf.write(line)
        stripped = line.strip()
        if stripped and not stripped.startswith("Failed to import"):
          last = stripped
        if stripped.startswith(("stage ", "error")) or "] done in " in stripped:
          log(f"  [{run.name}] {stripped}")
      proc.wait()
    finally:
      if proc.poll() is None:  # the table itself was interrupted: stop the sweep (it resumes later)
        proc.terminate()
        proc.wait()
  return proc.returncode, last


def run_tasks(runs: Sequence[TaskRun], runner=subprocess_runner, log: Callable[[str], None] = print,
              until: str | None = None) -> list[TaskStatus]:
  """Runs or resumes every task in order; finished ones are skipped, a failure does not stop the rest.
  ``until``: each sweep stops after that stage (e.g. rebuilding the stages before a restore)."""
  statuses = []
  for i, run in enumerate(runs):
    if is_finished(run):
      log(f"[table] {i + 1}/{len(runs)} {run.name}: finished, skipped")
      statuses.append(TaskStatus(run, "skipped"))
      continue
    log(f"[table] {i + 1}/{len(runs)} {run.name}: {' '.join(sweep_command(run, until)[1:])}")
    start = time.time()
    try:
      code, last = runner(run, log, until) if until else runner(run, log)
    except Exception as e:  # a runner that cannot even start the sweep: report, go on
      code, last = 1, f"{type(e).__name__}: {e}"
    wall = time.time() - start
    if code == 0:
      statuses.append(TaskStatus(run, "done", wall))
      log(f"[table] {run.name}: done in {wall:.0f} s")
    else:
      statuses.append(TaskStatus(run, "failed", wall, error=last or f"exit status {code}"))
      log(f"[table] {run.name}: FAILED after {wall:.0f} s: {last or f'exit status {code}'} "
          f"(log: {run.workdir}.log); going on with the others")
  return statuses


def _evaluation_dir(workdir: str, cfg) -> Optional[str]:
  """The task's evaluation folder for its current config: the finished one, else the partial
  one (an interrupted evaluation: the methods it finished), each only when its fingerprint is the
  config's; None when neither is current (results of another config are never shown)."""
  from ppguide_jax.pipeline.workdir import Workdir, fingerprints
  if not os.path.isdir(workdir):
    return None
  return Workdir(workdir, fingerprints(cfg)).current_dir("evaluation")


def task_rows(run: TaskRun) -> tuple[list[dict], list[str]]:
  """The finished rows of one task (Table I rows of report.table_rows, with the paper's numbers)
  and the cells (epoch, method) it lacks."""
  from ppguide_jax import report
  cfg = run.config()
  epochs = [int(e) for e in cfg.eval.epochs]
  wanted = [m for m in cfg.eval.methods]
  eval_dir = _evaluation_dir(run.workdir, cfg)
  results = report._load_methods(cfg, eval_dir) if eval_dir else {}
  results = {m: r for m, r in results.items() if "test" in r and r["test"].shape[0] == len(epochs)}
  rows = [r for r in report.table_rows(cfg, results) if r["epoch"] != "all" or len(epochs) == 1] if results else []
  paper, paper_epochs = (PAPER_TABLE_I, PAPER_EPOCHS_I) if run.table == "I" else (PAPER_TABLE_II, PAPER_EPOCHS_II)
  for r in rows:
    r["table"] = run.table
    r["paper"] = r["paper_diff_vs_dp"] = float("nan")
    ref = paper.get(run.task, {})
    if r["epoch"].isdigit() and int(r["epoch"]) in paper_epochs:
      j = paper_epochs.index(int(r["epoch"]))
      if r["method"] in ref:
        r["paper"] = ref[r["method"]][j]
        if "DP" in ref:
          r["paper_diff_vs_dp"] = ref[r["method"]][j] - ref["DP"][j]
  missing = [f"{run.task} {e} {m}" for m in wanted if m not in results for e in epochs]
  return rows, missing


def assemble(runs: Sequence[TaskRun]) -> tuple[list[dict], list[str]]:
  rows, missing = [], []
  for run in runs:
    r, m = task_rows(run)
    rows += r
    missing += m
  return rows, missing


def _pct(x) -> str:
  return "" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _md_table(rows: list[dict], title: str) -> list[str]:
  lines = [f"## {title}", "", "| task | epoch | method | success % (95% CI) | episodes | vs DP, points (95% CI) | "
           "MDE, points | p (McNemar) | p (Holm) | paper % | paper vs DP |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    diff = "" if "diff_low" not in r else f"{_pct(r['diff_vs_dp'])} ({_pct(r['diff_low'])}, {_pct(r['diff_high'])})"
    p = "" if "p_vs_dp" not in r else f"{r['p_vs_dp']:.3g}"
    ph = "" if "p_holm" not in r else f"{r['p_holm']:.3g}"
    mde = _pct(r.get("mde"))
    lines.append(f"| {r['task']} | {r['epoch']} | {r['method']} | {_pct(r['success'])} ({_pct(r['ci_low'])}, "
                 f"{_pct(r['ci_high'])}) | {r['episodes']} | {diff} | {mde} | {p} | {ph} | {_pct(r['paper'])} | "
                 f"{_pct(r['paper_diff_vs_dp'])} |")
  return lines


def write_table(workdir: str, runs: Sequence[TaskRun], statuses: Sequence[TaskStatus]) -> dict:
  """Writes ``<workdir>/table.md`` and ``table.csv`` (atomically) from what is finished."""
  rows, missing = assemble(runs)
  lines = ["# PPGuide across tasks", "",
           "Success on fresh test seeds; the difference to DP is paired (same seeds), with its 95% interval and "
           "the exact McNemar p (Holm-adjusted over the methods at that checkpoint). The paper's cells are 50 "
           "episodes each (one standard error about 7 points).", ""]
  for table, title in (("I", "Table I"), ("II", "Table II (heterogeneous: guide of epochs 250-450, later checkpoints)")):
    part = [r for r in rows if r["table"] == table]
    if part:
      lines += _md_table(part, title) + [""]
    elif any(run.table == table for run in runs):
      lines += [f"## {title}", "", "No finished cell yet.", ""]
  lines += ["## Sweeps", "", "| table | task | preset | state | wall time this run (s) | note |", "| --- | --- | --- | --- | --- | --- |"]
  for s in statuses:
    lines.append(f"| {s.run.table} | {s.run.task} | {s.run.preset} | {s.state} | {s.wall_s:.0f} | {s.error} |")
  lines += ["", "The MDE is the paired difference this many episodes detects with 80% power at the observed "
            "discordance (two-sided 5%); a cell whose interval covers 0 and whose MDE is large says little.",
            "", "Missing cells: " + ("none." if not missing else ", ".join(missing) + ".")]
  checkpoint.save_text(os.path.join(workdir, "table.md"), "\n".join(lines) + "\n")
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore")
  w.writeheader()
  for r in rows:
    w.writerow({k: r.get(k, "") for k in COLUMNS})
  checkpoint.save_text(os.path.join(workdir, "table.csv"), buf.getvalue())
  if rows:
    plot_table(rows, os.path.join(workdir, "table.png"))
  return {"rows": len(rows), "missing": missing, "failed": [s.run.name for s in statuses if s.state == "failed"]}


def plot_table(rows: list[dict], path: str) -> None:
  """One figure: success per task (a panel each, Table I then II) and method, with the 95% interval,
  one marker per evaluation checkpoint; the paper's number as a cross where it has one."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  panels = list(dict.fromkeys((r["table"], r["task"]) for r in rows))
  cols = min(4, len(panels))
  nrows = -(-len(panels) // cols)
  fig, axes = plt.subplots(nrows, cols, figsize=(3.6 * cols, 3.0 * nrows), squeeze=False)
  for ax, (table, task) in zip(axes.flat, panels):
    part = [r for r in rows if r["table"] == table and r["task"] == task and r["epoch"] != "all"]
    methods = list(dict.fromkeys(r["method"] for r in part))
    epochs = list(dict.fromkeys(r["epoch"] for r in part))
    for j, epoch in enumerate(epochs):
      off = (j - (len(epochs) - 1) / 2) * 0.18
      sel = [r for r in part if r["epoch"] == epoch]
      x = [methods.index(r["method"]) + off for r in sel]
      y = [100 * r["success"] for r in sel]
      err = [[100 * (r["success"] - r["ci_low"]) for r in sel], [100 * (r["ci_high"] - r["success"]) for r in sel]]
      ax.errorbar(x, y, yerr=err, fmt="o", ms=4, capsize=2, label=f"epoch {epoch}")
      paper = [(xi, 100 * r["paper"]) for xi, r in zip(x, sel) if not math.isnan(r.get("paper", float("nan")))]
      if paper:
        ax.plot(*zip(*paper), "x", color="k", ms=5, label="paper" if j == 0 else None)
    ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=7)
    ax.set_ylim(0, 100)
    ax.set_title(f"{task} (Table {table})", fontsize=9)
    ax.set_ylabel("success %", fontsize=8)
    ax.legend(fontsize=6)
  for ax in list(axes.flat)[len(panels):]:
    ax.set_visible(False)
  fig.tight_layout()
  tmp = path + ".tmp.png"
  fig.savefig(tmp, dpi=110)
  plt.close(fig)
  os.replace(tmp, path)
