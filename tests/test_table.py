"""The all-tasks table: checks before work, skip of finished tasks, a failing task reported while
the others go on, assembly with paired differences next to the paper's numbers."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ppguide_jax import checkpoint
from ppguide_jax import table
from ppguide_jax.pipeline.workdir import STAGE_FILE, fingerprints

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def table_methods():
  from ppguide_jax.evaluate import TABLE_METHODS
  return TABLE_METHODS


def table_config(arg="ci"):
  return table.load_task_config(os.path.join(ROOT, "configs", "table.py"), arg)


def test_plan_names_bad_tasks_before_any_work(tmp_path):
  cfg = table_config()
  runs = table.plan(cfg, str(tmp_path))
  assert [(r.table, r.task, r.preset) for r in runs] == [("I", "square", "ci"), ("I", "stack_d1", "ci")]
  assert runs[0].workdir == str(tmp_path / "square_ci")
  assert not os.listdir(tmp_path)  # planning writes nothing
  cfg.tasks = ("square", "sqaure")
  with pytest.raises(ValueError, match="unknown task 'sqaure'"):
    table.plan(cfg, str(tmp_path))
  cfg.tasks = ("square", "stack_d1")
  cfg.overrides = {"stack_d1": ("--config.eval.test_episodes=0",)}
  with pytest.raises(ValueError, match=r"task 'stack_d1' \(preset 'ci'\).*eval.test_episodes"):
    table.plan(cfg, str(tmp_path))
  full = table_config("full")
  assert len(full.tasks) == 8 and full.tasks[0] == "square" and tuple(full.hetero_tasks) == ("square", "transport")


def fake_sweep(run, log, fail=("stack_d1",), calls=None):
  """Stands in for a finished sweep: per-method test outcomes and a report stage record with the
  config's fingerprint (so a second table run finds the task finished); fails for ``fail``."""
  if calls is not None:
    calls.append(run.task)
  if run.task in fail:
    return 1, "error: something went wrong in this task"
  cfg = table.load_task_config(run.config_path, run.preset, run.overrides)
  rng = np.random.default_rng(0)
  n, c = 200, len(cfg.eval.epochs)
  ev = os.path.join(run.workdir, "evaluation")
  os.makedirs(ev, exist_ok=True)
  base = rng.random((c, n)) < 0.5
  for i, m in enumerate(cfg.eval.methods):
    flip = rng.random((c, n)) < 0.1 * i  # later methods differ more from DP
    test = np.where(flip, ~base, base) if m != "DP" else base
    checkpoint.save_arrays(os.path.join(ev, f"{m}.npz"), {"test": test, "z": np.float32(2.0), "w_sr": np.float32(0.03),
                                                          "w_fr": np.float32(0.3), "shift": np.float32(np.nan),
                                                          "wall_s": np.float32(1.0), "episodes": np.int64(test.size)})
  for stage in ("evaluation", "report"):
    os.makedirs(os.path.join(run.workdir, stage), exist_ok=True)
    with open(os.path.join(run.workdir, stage, STAGE_FILE), "w") as f:
      json.dump({"fingerprint": fingerprints(cfg)[stage]}, f)
  return 0, "done"


def test_run_skip_fail_and_assemble(tmp_path):
  runs = table.plan(table_config(), str(tmp_path))
  calls, logs = [], []
  statuses = table.run_tasks(runs, runner=lambda r, log: fake_sweep(r, log, calls=calls), log=logs.append)
  assert calls == ["square", "stack_d1"]  # the failure of the second did not stop anything
  assert [s.state for s in statuses] == ["done", "failed"]
  assert statuses[1].error == "error: something went wrong in this task"
  assert any("stack_d1:ci: FAILED" in line and "going on" in line for line in logs)
  out = table.write_table(str(tmp_path), runs, statuses)
  assert out["failed"] == ["stack_d1:ci"]
  methods = runs[0].config().eval.methods
  assert tuple(methods) == table_methods() and runs[0].config().branches.enabled is False
  assert out["rows"] == 2 * len(methods)  # square: 2 checkpoints x methods (no pooled row)
  assert len(out["missing"]) == 2 * len(methods) and "stack_d1 4 DP" in out["missing"]
  md = (tmp_path / "table.md").read_text()
  assert "| square | 4 | DP |" in md and "| I | stack_d1 | ci | failed |" in md
  assert "MDE, points" in md and (tmp_path / "table.png").stat().st_size > 10_000  # the figure
  rows = list(__import__("csv").DictReader(open(tmp_path / "table.csv")))
  dp = next(r for r in rows if r["method"] == "DP" and r["epoch"] == "4")
  other = next(r for r in rows if r["method"] == methods[-1] and r["epoch"] == "4")
  assert float(dp["diff_vs_dp"]) == 0.0 and float(other["diff_low"]) < float(other["diff_vs_dp"]) < float(other["diff_high"])
  assert 0.0 <= float(other["p_vs_dp"]) <= 1.0
  # The ci checkpoints (4, 6) are not the paper's (500, 550): no paper number on these rows.
  assert dp["paper"] == "nan"
  # A second run skips the finished task and retries the failed one.
  calls.clear()
  statuses = table.run_tasks(runs, runner=lambda r, log: fake_sweep(r, log, calls=calls), log=logs.append)
  assert calls == ["stack_d1"] and [s.state for s in statuses] == ["skipped", "failed"]


def test_paper_numbers_land_on_their_cells(tmp_path):
  cfg = table_config()
  cfg.tasks = ("square",)
  run = table.plan(cfg, str(tmp_path))[0]
  # Pretend the sweep evaluated the paper's checkpoints.
  run = table.TaskRun(run.table, run.task, run.preset, run.config_path, run.workdir,
                      overrides=("--config.train.num_epochs=550", "--config.train.checkpoint_epochs=(2,4,500,550)",
                                 "--config.eval.epochs=(500,550)"))
  fake_sweep(run, None)
  rows, missing = table.task_rows(run)
  assert not missing
  dp = next(r for r in rows if r["method"] == "DP" and r["epoch"] == "550")
  pp = next(r for r in rows if r["method"] == "PPGuide" and r["epoch"] == "500")
  assert dp["paper"] == 0.58 and pp["paper"] == 0.72 and pp["paper_diff_vs_dp"] == pytest.approx(0.10)


@pytest.mark.slow
def test_table_command_on_the_ci_preset(tmp_path):
  """The real command: square's ci sweep runs, stack_d1 fails (its work directory is a regular
  file) without stopping it; a second run skips square; the table has square's cells."""
  (tmp_path / "stack_d1_ci").write_text("not a directory")
  cmd = [sys.executable, "-m", "experiments.table", "--config=configs/table.py:ci", f"--workdir={tmp_path}"]
  proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
  assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
  assert "stack_d1:ci: FAILED" in proc.stdout and (tmp_path / "square_ci" / "report" / "report.md").exists()
  md = (tmp_path / "table.md").read_text()
  assert "| square | 4 | DP |" in md and "| square | 6 | PPGuide |" in md and "stack_d1 4 DP" in md
  proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
  assert "square:ci: finished, skipped" in proc.stdout


def test_a_changed_config_is_not_finished_and_its_old_results_are_not_shown(tmp_path, monkeypatch):
  cfg = table_config()
  cfg.tasks = ("square",)
  runs = table.plan(cfg, str(tmp_path))
  table.run_tasks(runs, runner=lambda r, log: fake_sweep(r, log), log=lambda _: None)
  assert table.is_finished(runs[0]) and table.task_rows(runs[0])[0]
  cfg.overrides = {"square": ("--config.eval.test_episodes=8",)}
  changed = table.plan(cfg, str(tmp_path))
  assert changed[0].workdir == runs[0].workdir and not table.is_finished(changed[0])
  calls = []
  statuses = table.run_tasks(changed, runner=lambda r, log: fake_sweep(r, log, fail=("square",), calls=calls),
                             log=lambda _: None)
  assert calls == ["square"] and statuses[0].state == "failed"
  rows, missing = table.task_rows(changed[0])
  assert rows == [] and len(missing) == 2 * len(table_methods())  # the old config's evaluation is not this config's
  # A relative --workdir is made absolute (the sweeps run in the repository folder).
  monkeypatch.chdir(tmp_path)
  assert table.plan(cfg, "rel")[0].workdir == str(tmp_path / "rel" / "square_ci")


def test_task_overrides_parse_as_the_sweep_parses_them():
  path = table.task_config_path("square")
  cfg = table.load_task_config(path, "ci", ("--config.eval.methods=('DP','PPGuide')", "--config.eval.lanes=8",
                                            "--config.videos.enabled=True"))
  assert tuple(cfg.eval.methods) == ("DP", "PPGuide") and cfg.eval.lanes == 8 and cfg.videos.enabled is True
  for bad, named in (("--config.eval.nope=1", "nope"), ("--config.eval.lanes=abc", "lanes")):
    with pytest.raises(ValueError, match=named):
      table.load_task_config(path, "ci", (bad,))
