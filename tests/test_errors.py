"""The sweep's errors, lock, checksums and stage times.

Every error path prints one line naming the problem and the fix (no traceback unless asked) and
loses nothing finished. One work directory (the fork task's ci preset, stopped after the policy with --until) is
shared by the module: its policy stage is interrupted once with Ctrl-C and resumed, so its time is
summed over two runs; the later tests corrupt, lock and reuse it.
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ppguide_jax.pipeline import errors, workdir as workdir_lib

from helpers.sweep import ROOT, sweep_argv, sweep_env

CONFIG = "--config=configs/fork.py:ci"  # physics-free: its demos take seconds, not an MJX compile
# The shared work directory stops after the policy, whose numbers no test reads: a shorter training
# than the ci preset's (60 epochs), long enough to be interrupted while it runs.
SHORT = ("--config.demos.num_episodes=64", "--config.train.num_epochs=16", "--config.train.checkpoint_epochs=(8, 12, 16)",
         "--config.rollouts.epochs=(8, 12)", "--config.eval.epochs=(12, 16)", "--config.branches.epoch=12")


def sweep_cmd(work, *extra):
  return sweep_argv(CONFIG, *SHORT, f"--workdir={work}", *extra)


def sweep(work, cache, *extra, ok=True):
  proc = subprocess.run(sweep_cmd(work, *extra), cwd=ROOT, env=sweep_env(cache), capture_output=True, text=True,
                        timeout=1200)
  if ok:
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  return proc


def error_lines(proc):
  """The lines the error handler printed; the test asserts there is exactly one and no traceback."""
  assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr[-3000:]
  return [l for l in proc.stderr.splitlines() if l.startswith(("error:", "interrupted:"))]


def one_error(proc):
  assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
  lines = error_lines(proc)
  assert len(lines) == 1, proc.stderr[-2000:]
  return lines[0]


def stage_json(work, stage):
  with open(os.path.join(work, stage, "stage.json")) as f:
    return json.load(f)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
  """A ci work directory with demos and policy finished; the policy stage was interrupted once."""
  root = tmp_path_factory.mktemp("errors")
  work, cache = root / "w", root / "cache"
  env = sweep_env(cache)
  # The sweep installs Python's Ctrl-C handler itself: a process that inherits SIGINT ignored (a
  # test run started in the background of a non-interactive shell) gets none from Python, and the
  # Ctrl-C below would do nothing (a CI run launched with `... &` ran on to the end).
  shim = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
          "sys.argv = ['experiments.sweep'] + sys.argv[1:]; runpy.run_module('experiments.sweep', run_name='__main__')")
  cmd = [sys.executable, "-c", shim] + sweep_cmd(work, "--until=policy")[3:]
  proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  out, deadline = [], time.time() + 900
  for line in proc.stdout:  # Ctrl-C once the policy's training has begun
    out.append(line)
    if "train policy" in line or "stage 2/" in line:
      break
    assert time.time() < deadline, "".join(out)[-3000:]
  time.sleep(3)
  proc.send_signal(signal.SIGINT)
  try:  # a second Ctrl-C, as a person would press it, if the first was not acted on in 10 s
    proc.wait(timeout=10)
  except subprocess.TimeoutExpired:
    proc.send_signal(signal.SIGINT)
  rest, _ = proc.communicate(timeout=600)
  interrupted = "".join(out) + rest
  resumed = sweep(work, cache, "--until=policy")
  return {"work": work, "cache": cache, "interrupted": interrupted, "interrupted_rc": proc.returncode,
          "resumed": resumed}


def test_ctrl_c_says_how_to_resume_and_keeps_finished_stages(work):
  assert work["interrupted_rc"] == 130, work["interrupted"][-3000:]
  lines = [l for l in work["interrupted"].splitlines() if l.strip()]
  assert lines[-1] == errors.INTERRUPTED and "Traceback" not in work["interrupted"]
  assert "[demos] done" in work["interrupted"]
  out = work["resumed"].stdout
  assert "[demos] cached" in out and "[policy] resuming after 1 interrupted run(s)" in out


def test_resumed_policy_keeps_the_whole_loss_curve(work):
  """The interrupted and resumed training writes every epoch's loss (the resumed process restarts at
  its last resume save and knows the earlier epochs from the stage's partial curve)."""
  rec = stage_json(work["work"], "policy")
  curve = np.load(os.path.join(work["work"], "policy", "losses.npz"))["loss"]
  assert curve.shape == (16,) and np.all(np.isfinite(curve))
  assert rec["summary"]["final_loss"] == pytest.approx(float(curve[-1]))
  assert "losses.partial.npz" not in rec["files"] and not os.path.exists(
      os.path.join(work["work"], "policy", "losses.partial.npz"))


def test_stage_time_is_summed_over_the_runs_that_worked_on_it(work):
  rec = stage_json(work["work"], "policy")
  assert len(rec["runs"]) == 2 and all(r["wall_s"] > 0 for r in rec["runs"])
  assert rec["wall_s"] == pytest.approx(sum(r["wall_s"] for r in rec["runs"]))
  assert {r["backend"] for r in rec["runs"]} == {"cpu"}
  # Each run records what it compiled: the training step at least, in less than the run's time.
  c = [r["compile"] for r in rec["runs"]]
  assert all(x["compiles"] >= 1 and 0 < x["compile_s"] + x["trace_s"] < r["wall_s"] for x, r in zip(c, rec["runs"]))
  assert not os.path.exists(os.path.join(work["work"], "policy", workdir_lib.RUNS_FILE))
  from benchmarks import sweep as sweep_figure
  data = sweep_figure.collect(str(work["work"]))
  assert data["stages"]["policy"]["runs"] == 2 and data["stages"]["policy"]["wall_s"] == pytest.approx(rec["wall_s"])
  text = sweep_figure.report(data, target_min=None)
  assert "2 runs" in text and "not compared" in text and "ran on cpu" in text


def test_every_finished_file_has_a_checksum(work):
  rec = stage_json(work["work"], "demos")
  assert set(rec["files"]) >= {"all.npz", "train.npz"}
  size, digest = rec["files"]["train.npz"]
  assert size == os.path.getsize(os.path.join(work["work"], "demos", "train.npz")) and len(digest) == 64


def test_a_second_process_is_refused_while_one_holds_the_lock(work):
  wd = workdir_lib.Workdir(str(work["work"]), {})
  before = stage_json(work["work"], "policy")
  with wd.lock():
    proc = sweep(work["work"], work["cache"], "--until=policy", ok=False)
  line = one_error(proc)
  assert f"is in use by process {os.getpid()} on " in line and "(started " in line and "--workdir" in line
  assert stage_json(work["work"], "policy") == before


def test_config_rejected_by_its_section_leaves_config_json_alone(work):
  """A setting its section's dataclass rejects (PolicyConfig.sampler) is named, with its override."""
  path = os.path.join(work["work"], "config.json")
  with open(path) as f:
    before = f.read()
  line = one_error(sweep(work["work"], work["cache"], "--until=policy", "--config.policy.sampler=ddimx", ok=False))
  assert line.startswith("error: config.policy.sampler: ") and "ddimx" in line
  assert line.endswith("(fix the config file or its --config.policy.sampler=... override)")
  with open(path) as f:
    assert f.read() == before


def test_unknown_field_names_its_path_and_the_closest_name(work, tmp_path):
  line = one_error(sweep(tmp_path / "w", work["cache"], "--config.eval.test_episode=3", ok=False))
  assert line == ("error: unknown config field config.eval.test_episode (from --config.eval.test_episode=...): "
                  "did you mean config.eval.test_episodes?")
  assert not (tmp_path / "w").exists()


def test_workdir_that_is_a_file(work, tmp_path):
  path = tmp_path / "a_file"
  path.write_text("x")
  line = one_error(sweep(path, work["cache"], ok=False))
  assert line.startswith(f"error: --workdir {path} is a file, not a directory")
  assert path.read_text() == "x"


def test_traceback_only_when_asked(work, tmp_path):
  proc = sweep(tmp_path / "w", work["cache"], "--config.eval.test_episode=3", "--traceback", ok=False)
  assert proc.returncode == 1 and "Traceback" in proc.stderr and "error: unknown config field" in proc.stderr


def test_changed_file_of_a_finished_stage_reruns_it(work):
  path = os.path.join(work["work"], "demos", "train.npz")
  with open(path, "r+b") as f:  # truncate: as a full disk or a bad copy leaves it
    f.truncate(os.path.getsize(path) // 2)
  proc = sweep(work["work"], work["cache"], "--until=policy")
  assert "[demos] 1 file(s) changed since the stage finished (train.npz): re-running it" in proc.stdout
  assert "[demos] done" in proc.stdout and "[policy] cached" in proc.stdout
  assert workdir_lib.Workdir(str(work["work"]), {}).changed_files("demos", stage_json(work["work"], "demos")) == []


def test_changed_policy_checkpoint_names_what_to_delete(work, tmp_path):
  copy = tmp_path / "w"
  shutil.copytree(work["work"], copy, ignore=shutil.ignore_patterns(".lock"))
  rec = stage_json(copy, "policy")
  victim = next(rel for rel in sorted(rec["files"]) if rel.startswith("series" + os.sep) and rec["files"][rel][0] > 0)
  with open(copy / "policy" / victim, "r+b") as f:
    f.seek(0)
    byte = f.read(1)
    f.seek(0)
    f.write(bytes([byte[0] ^ 0xFF]))  # one flipped byte, same size
  line = one_error(sweep(copy, work["cache"], "--until=policy", ok=False))
  assert line.startswith("error: stage 'policy': 1 file(s) changed since it finished (") and victim in line
  assert f"delete {copy / 'policy'} and rerun the same command" in line
  assert (copy / "policy" / "stage.json").exists() and (copy / "demos" / "stage.json").exists()


def test_unreadable_file_of_an_unverified_stage_names_the_folder_to_delete(work, tmp_path):
  """A work directory written before checksums: a corrupt demos file trips the policy stage."""
  copy = tmp_path / "w"
  shutil.copytree(work["work"], copy, ignore=shutil.ignore_patterns(".lock", "policy"))
  rec = stage_json(copy, "demos")
  del rec["files"], rec["runs"]
  with open(copy / "demos" / "stage.json", "w") as f:
    json.dump(rec, f)
  (copy / "demos" / "train.npz").write_bytes(b"not an npz")
  line = one_error(sweep(copy, work["cache"], "--until=policy", ok=False))
  assert line.startswith("error: stage 'policy' cannot read a file of the finished stage 'demos' (")
  assert line.endswith(f"delete {copy / 'demos'} and rerun the same command to redo that stage")
  assert (copy / "demos" / "stage.json").exists()


def test_describe_and_traceback_flags():
  assert errors.wants_traceback(["x", "--traceback"]) and errors.wants_traceback(["x", "--verbosity=1"])
  assert errors.wants_traceback(["x", "-v", "2"]) and not errors.wants_traceback(["x", "--verbosity=-1"])
  assert not errors.wants_traceback(["x", "--notraceback"])
  assert errors.describe(errors.PipelineError("a: b")) == "a: b"
  assert errors.describe(ValueError("config.z_grid: bad")).startswith("config.z_grid: bad (fix the config file")
  argv = ["x", f"--config={os.path.join(ROOT, 'configs', 'square.py')}:ci", "--config.evall.x=1"]
  assert errors.describe(KeyError("evall"), argv) == ("unknown config field config.evall.x (from --config.evall.x=...): "
                                                      "did you mean config.eval?")
  assert "rerun with --traceback" in errors.describe(RuntimeError("boom\nmore"))
  typo = os.path.join(ROOT, "configs", "squar.py")
  assert errors.describe(OSError("cannot load"), ["x", f"--config={typo}:ci"]) == (
      f"--config {typo}:ci: no such file {typo}: did you mean {os.path.join(ROOT, 'configs', 'square.py')}?")


def test_gpu_preset_on_a_cpu_warns_with_the_time():
  import sys as _sys
  from ppguide_jax.pipeline import adapters
  from test_config import preset_config  # tests/ is on sys.path under pytest
  run_module = _sys.modules["ppguide_jax.pipeline.run"]  # `pipeline.run` is the function
  full = preset_config("square", "full")
  line = run_module.gpu_preset_on_cpu_warning(full, adapters.make_task_env(full))
  assert line.startswith("warning: the 'full' preset is sized for one GPU, but JAX runs on the CPU here")
  assert " h on 2 CPU cores" in line and "--config=configs/square.py:smoke" in line
  smoke = preset_config("square", "smoke")
  assert run_module.gpu_preset_on_cpu_warning(smoke, adapters.make_task_env(smoke)) is None


def test_eval_order_naming_no_method_of_the_config_is_refused_before_anything_is_written(tmp_path):
  work = tmp_path / "w"
  line = one_error(sweep(work, tmp_path / "cache", "--eval_order=PPGuide,PPGuid", ok=False))
  assert line == "error: --eval_order: 'PPGuid' is not one of eval.methods ('DP', 'PPGuide', 'Value-shift')"
  assert not (work / "config.json").exists()


def test_flag_errors_are_one_line_with_the_fix(tmp_path):
  """A preset typo, a wrong type, a missing flag and a task typo: one line, exit 1, no traceback."""
  def run(*args):
    return subprocess.run([sys.executable, "-m", "experiments.sweep", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, PPGUIDE_JAX_CACHE=str(tmp_path / "c")))
  work = f"--workdir={tmp_path / 'w'}"
  line = one_error(run("--config=configs/square.py:smok", work))
  assert line.startswith("error: flag --config=configs/square.py:smok: unknown preset 'smok' (did you mean 'smoke'?)")
  line = one_error(run(CONFIG, work, "--config.eval.test_episodes=abc"))
  assert line.startswith("error: flag --config.eval.test_episodes=abc: ") and "'abc'" in line
  line = one_error(run(CONFIG))
  assert line.startswith("error: flag --workdir=None: ") and "--helpshort" in line
  line = one_error(run(CONFIG, work, "--config.task=sqare"))
  assert line.startswith("error: config.task: unknown task 'sqare' (did you mean 'square'?)")
  assert not (tmp_path / "w").exists()


def test_flag_error_line_keeps_the_config_files_own_message():
  message = ("flag --config=c.py:x: Error whilst parsing config file:\n\n  Traceback (most recent call last):\n"
             "    File \"c.py\", line 3\n  ValueError: unknown preset 'x'\n")
  assert errors.flag_error_line(message) == "flag --config=c.py:x: unknown preset 'x' (--helpshort lists the flags)"
