"""End to end: the whole pipeline on the physics-free `fork` task (ci preset), its reruns, a partial
report, a kill and resume, the guidance probe and the positive control, all on one shared sweep.

The fork's episodes need no physics, so the sweep takes about 3 minutes on 2 CPU cores with real
(neither 0 nor 1) success rates; the same pipeline on `square` (MJX physics, the GPU task) is the
slow variant below (`python -m pytest -m slow tests/test_pipeline.py`). The uninterrupted run goes
first and fills a shared XLA compilation cache, so the killed run and its resumption mostly reuse
compiled code (and they start from its stages). The final numbers of the resumed run must equal
those of the uninterrupted one (same config, same seed).
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ppguide_jax.evaluate import get_method

from helpers.sweep import ROOT, sweep_argv, sweep_env


# The paper's five methods and the value guide (the control's mechanism) on the fork's ci preset;
# the stochastic-sampling pair with 2 inner steps per denoising step instead of 4 (their 4x sampling was
# more than half of the evaluation's time; no test reads their numbers).
# PPGuide-truth (the paper's classifier on the fork's ground-truth labels) and its random control at
# its chosen cell and the guide's measured shift: the mechanism link of the chain without the MIL.
METHODS = ("DP", "DP-SS", "PPGuide-SS", "PPGuide-CG", "PPGuide", "Value-shift", "PPGuide-truth",
           "PPGuide-truth-random-call")
FORK = ("--config=configs/fork.py:ci", f"--config.eval.methods={METHODS}", "--config.eval.ss_steps=2")
SQUARE = ("--config=configs/square.py:ci",)


def sweep(workdir, cache, *extra, wait=True, config=FORK):
  proc = subprocess.Popen(sweep_argv(*config, f"--workdir={workdir}", *extra), cwd=ROOT, env=sweep_env(cache),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  if not wait:
    return proc
  out, _ = proc.communicate(timeout=1200)
  assert proc.returncode == 0, out[-4000:]
  return out


def read_csv(path):
  with open(path) as f:
    return f.read()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
  root = tmp_path_factory.mktemp("pipeline")
  out = sweep(root / "a", root / "cache")
  return root, out


@pytest.fixture(scope="module")
def square_run(tmp_path_factory):
  """The same pipeline on square (MJX physics): about 10 minutes on 2 CPU cores."""
  root = tmp_path_factory.mktemp("square")
  out = sweep(root / "a", root / "cache", config=SQUARE)
  return root, out


def test_pipeline_writes_report(uninterrupted):
  root, out = uninterrupted
  report = root / "a" / "report"
  for name in ("report.md", "results.csv", "success_vs_strength.png", "success_vs_z.png", "mil_attention.png"):
    assert (report / name).exists(), name
  text = (report / "report.md").read_text()
  for method in METHODS:
    assert f"| {method} |" in text
  rows = read_csv(report / "results.csv").strip().splitlines()
  assert len(rows) == 1 + 3 * len(METHODS)  # header + (2 eval checkpoints and their pool) x the methods
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches", "evaluation", "report"):
    assert f"[{stage}] done" in out
  assert "## Does the guide rank actions?" in text and "random (control)" in text
  assert (report / "branches.png").exists()
  # The branches start from the rollouts' recorded states: each branched condition is its bag's exactly.
  diag = json.loads((root / "a" / "branches" / "diagnostics.json").read_text())
  assert diag["state_source"] == "recorded" and diag["replay_max_abs_diff"] == 0.0
  assert "exact simulator state" in text and "Replay: median difference" not in text
  assert "MIL bag accuracy: train" in text and "held-out" in text
  assert "The held-out BCE was lowest" in text and "`mil.select` = last" in text
  # The relabel summary counts the bags no attention could label at each z, and they agree with
  # the bags' lengths: a bag of n valid calls is too short at z when n <= 1 + z**2.
  rel = json.loads((root / "a" / "relabel" / "stage.json").read_text())["summary"]
  bags = np.load(root / "a" / "rollouts" / "bags.npz")
  n, succ = bags["mask"].sum(1), bags["success"].astype(bool)
  for z, (s_short, f_short) in rel["too_short_bags_successful_failed"].items():
    short = n <= 1 + float(z) ** 2
    assert [s_short, f_short] == [int((short & succ).sum()), int((short & ~succ).sum())], z


def test_report_numbers_are_the_evaluation_arrays(uninterrupted):
  """results.csv recomputed here from the evaluation's arrays and the definitions: per checkpoint
  each method's success and 95% Wilson interval, against DP on the same test seeds the paired
  difference and the exact McNemar p; each guided method's cell is the argmax of its validation
  success (the first on ties) and its reported validation success that maximum."""
  import csv
  import scipy.stats
  from ppguide_jax.pipeline import workdir as workdir_lib
  root, _ = uninterrupted
  epochs = [int(e) for e in workdir_lib.open_workdir(str(root / "a"))[0].eval.epochs]
  arrays = {m: dict(np.load(root / "a" / "evaluation" / f"{m}.npz")) for m in METHODS}
  with open(root / "a" / "report" / "results.csv") as f:
    rows = list(csv.DictReader(f))
  z = 1.959964
  approx = lambda v: pytest.approx(v, rel=1e-6, abs=1e-9)
  for row in rows:
    r = arrays[row["method"]]
    if row["epoch"] == "all":
      assert float(row["success"]) == approx(r["test"].mean()) and int(row["episodes"]) == r["test"].size
      continue
    ci = epochs.index(int(row["epoch"]))
    test, base = r["test"][ci].astype(bool), arrays["DP"]["test"][ci].astype(bool)
    n, k = test.size, int(test.sum())
    center, half = (k + z * z / 2) / (n + z * z), z * np.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
    assert int(row["episodes"]) == n
    assert (float(row["success"]), float(row["ci_low"]), float(row["ci_high"])) == (
        approx(k / n), approx(center - half), approx(center + half)), row
    if row["method"] == "DP":
      assert float(row["diff_vs_dp"]) == 0.0
    else:
      n01, n10 = int(np.sum(~base & test)), int(np.sum(base & ~test))
      p = scipy.stats.binomtest(n01, n01 + n10, 0.5).pvalue if n01 + n10 else 1.0
      assert float(row["diff_vs_dp"]) == approx((n01 - n10) / n) == approx(test.mean() - base.mean()), row
      assert float(row["p_vs_dp"]) == approx(p), row
    if "val" in r and r["val"].ndim == 3:
      per_cell = r["val"].mean(axis=(0, 2))
      best = int(np.flatnonzero(per_cell == per_cell.max())[0])
      assert int(r["best"]) == best, (row["method"], per_cell)
      assert float(row["val_success"]) == approx(per_cell.max())
      method = get_method(row["method"])
      if method.guided:  # DP and DP-SS on validation: one cell of zeros, no z or weights reported
        zc, w_sr, w_fr, shift = (float(v) for v in r["cell_values"][best])
        if method.guide not in ("value", "truth"):  # one z-free guide: z NaN
          assert float(row["z"]) == pytest.approx(zc, rel=1e-5), row
        if method.strength == "shift":
          assert float(row["shift"]) == pytest.approx(shift, rel=1e-5), row
        elif method.family != "rerank":
          assert (float(row["w_sr"]), float(row["w_fr"])) == (pytest.approx(w_sr, rel=1e-5), pytest.approx(w_fr, rel=1e-5))
  assert {r["method"] for r in rows} == set(METHODS)
  # Every method ran the same number of test episodes at every checkpoint (the pairing with DP).
  assert {r["test"].shape for r in arrays.values()} == {(len(epochs), arrays["DP"]["test"].shape[1])}


def test_rerun_skips_everything(uninterrupted):
  root, _ = uninterrupted
  out = sweep(root / "a", root / "cache")
  assert "done in" not in out and out.count("cached") >= 9


def test_partial_report_from_an_evaluation_cut_short(uninterrupted):
  import shutil
  root, _ = uninterrupted
  work = root / "partial"
  shutil.copytree(root / "a", work, ignore=shutil.ignore_patterns(".jax_cache"))
  # The evaluation as a time limit leaves it: its partial folder, PPGuide-SS not finished.
  fp = json.loads((work / "evaluation" / "stage.json").read_text())["fingerprint"]
  shutil.rmtree(work / "report")
  (work / "evaluation").rename(work / "evaluation.partial")
  (work / "evaluation.partial" / "stage.json").unlink()
  (work / "evaluation.partial" / "PPGuide-SS.npz").unlink()
  (work / "evaluation.partial" / "fingerprint").write_text(fp)
  # In this process (the command's own path, --partial_report, is the last case's): it runs nothing.
  from ppguide_jax import pipeline
  from ppguide_jax.pipeline import workdir as workdir_lib
  cfg = workdir_lib.open_workdir(str(root / "a"))[0]
  pipeline.partial_report(cfg, str(work))
  text = (work / "report_partial" / "report.md").read_text()
  assert "Not evaluated yet" in text and "PPGuide-SS" in text.split("Not evaluated yet")[1].splitlines()[0]
  assert "| DP |" in text and "| PPGuide |" in text and "| PPGuide-SS |" not in text
  assert not (work / "report").exists() and not (work / "evaluation").exists()
  # No method evaluated yet: the branch diagnostics alone; without them, a named error and no folder.
  for f in (work / "evaluation.partial").glob("*.npz"):
    f.unlink()
  pipeline.partial_report(cfg, str(work))
  text = (work / "report_partial" / "report.md").read_text()
  assert "## Does the guide rank actions?" in text and "| DP |" not in text
  # A time limit during the branches' successors, before the evaluation wrote anything: the same.
  shutil.rmtree(work / "evaluation.partial")
  pipeline.partial_report(cfg, str(work))
  text = (work / "report_partial" / "report.md").read_text()
  assert "## Does the guide rank actions?" in text and "exact simulator state" in text
  shutil.rmtree(work / "report_partial")
  shutil.rmtree(work / "branches")
  proc = sweep(work, root / "cache", "--partial_report", wait=False)
  msg, _ = proc.communicate(timeout=300)
  assert proc.returncode != 0 and "nothing to report" in msg, msg[-2000:]
  assert not (work / "report_partial").exists()


def test_kill_and_resume_gives_identical_numbers(uninterrupted):
  """A run killed (SIGKILL) in the middle of the evaluation, once its first method's file is
  written, and resumed with another method order (--eval_order): the finished method is not run
  again and every number equals the uninterrupted run's. The stages before the evaluation are copied from that run (a finished
  stage's folder is self-contained: its files, checksums and fingerprint), so only the evaluation
  and the report run here; resuming inside the stages before it is tested in test_errors.py and
  test_train.py, their determinism across processes by the GPU resume's digests
  (benchmarks/restore_eval.py) and test_branch.py. Three of the five methods (one compiled
  evaluator; a method's numbers do not depend on which others run), so the rows equal the
  uninterrupted run's except the Holm-adjusted p, which depends on the number of methods."""
  import csv
  import shutil
  root, _ = uninterrupted
  work = root / "b"
  work.mkdir()
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches"):
    shutil.copytree(root / "a" / stage, work / stage)
  methods = ("DP", "PPGuide-CG", "PPGuide")
  only = f"--config.eval.methods={methods}"
  proc = sweep(work, root / "cache", only, wait=False, config=FORK[:1])
  deadline = time.time() + 900
  first = work / "evaluation.partial" / "DP.npz"
  while not first.exists():
    assert proc.poll() is None, proc.stdout.read()[-4000:]
    assert time.time() < deadline
    time.sleep(0.1)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert not (work / "evaluation").exists() and not (work / "report").exists()
  out = sweep(work, root / "cache", only, "--eval_order=PPGuide", config=FORK[:1])
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches"):
    assert f"[{stage}] cached" in out
  assert "[evaluation] DP: cached" in out and "[evaluation] done" in out
  assert out.index("method 1/3 PPGuide:") < out.index("[evaluation] DP: cached") < out.index("method 3/3 PPGuide-CG:")

  def rows(path):
    with open(path) as f:
      return [{k: v for k, v in r.items() if k != "p_holm"} for r in csv.DictReader(f) if r["method"] in methods]

  a_rows = rows(root / "a" / "report" / "results.csv")
  assert len(a_rows) == 3 * 3 and rows(work / "report" / "results.csv") == a_rows
  assert sorted(f.name for f in (work / "evaluation").glob("*.npz")) == sorted(f"{m}.npz" for m in methods)
  for m in methods:
    a, b = np.load(root / "a" / "evaluation" / f"{m}.npz"), np.load(work / "evaluation" / f"{m}.npz")
    assert a.files == b.files
    for name in a.files:
      if name != "wall_s":
        np.testing.assert_array_equal(a[name], b[name], err_msg=f"{m}:{name}")
  # The tables read the same: the resumed task's rows in experiments.table equal the uninterrupted one's.
  from ppguide_jax import table
  runs = [table.TaskRun("I", "fork", "ci", table.task_config_path("fork"), str(d), overrides=o)
          for d, o in ((root / "a", FORK[1:]), (work, (only,)))]
  (a_tab, _), (b_tab, b_missing) = (table.task_rows(r) for r in runs)
  nan_free = lambda v: None if isinstance(v, float) and np.isnan(v) else v  # NaN != NaN
  strip = lambda rows: [{k: nan_free(v) for k, v in r.items() if k != "p_holm"} for r in rows if r["method"] in methods]
  assert not b_missing and len(strip(b_tab)) == 3 * 2 and strip(b_tab) == strip(a_tab)


@pytest.mark.slow  # a re-run, a replay and the rendering: ~100 s alone, ~140 s in the suite (2 cores)
def test_videos_stage_renders_or_says_why(square_run):
  """videos.enabled on the finished square workdir (DP only: the evaluation, the videos and the
  report run): a rendered episode per method and outcome in the report, or the reason."""
  root, _ = square_run
  out = sweep(root / "a", root / "cache", "--config.eval.methods=('DP',)", "--config.videos.methods=('DP',)",
              "--config.videos.enabled=True", config=SQUARE)
  assert "[videos] done" in out and "[report] done" in out
  d = json.loads((root / "a" / "videos" / "videos.json").read_text())
  text = (root / "a" / "report" / "report.md").read_text()
  assert "## Episodes" in text
  assert sorted({r["method"] for r in d["videos"]}) == ["DP"]
  if d["skipped"]:
    assert d["skipped"].startswith("videos skipped: ") and f"No video: {d['skipped']}" in text
    # No backend renders: found by the probe, before any episode is re-run.
    assert all(r["rerun_success"] is None and r["file"] is None for r in d["videos"])
    assert "[videos] rendering" not in out
    return
  for r in d["videos"]:
    assert r["file"] and (root / "a" / "report" / "videos" / r["file"]).stat().st_size > 0
    assert f"(videos/{r['file']})" in text
    assert ("success" if r["rerun_success"] else "failure") in r["file"]


@pytest.mark.slow  # ~28 s; the probe's functions are tests/test_probe.py's
def test_probe_guidance_on_the_finished_workdir(uninterrupted, tmp_path):
  root, _ = uninterrupted
  cmd = [sys.executable, "-m", "experiments.probe_guidance", FORK[0],
         f"--workdir={root / 'a'}", "--num_obs=8", "--w_fr=0.3,30"]
  proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  r = json.loads((root / "a" / "probe" / "probe.json").read_text())
  assert r["num_obs"] == 8 and [row["w_fr"] for row in r["rows"]] == [0.3, 30.0]
  assert 0 < r["rows"][0]["shift_rms"] < r["rows"][1]["shift_rms"]
  assert "| w_sr | w_fr |" in (root / "a" / "probe" / "probe.md").read_text()
  # A work directory without the classifiers stage is refused by name.
  cmd[4] = f"--workdir={tmp_path}"
  proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
  assert proc.returncode != 0 and "stage 'policy' is not done" in proc.stderr


@pytest.mark.slow
def test_bf16_gate_on_the_finished_workdir(square_run, tmp_path):
  root, _ = square_run
  out = subprocess.run([sys.executable, "-m", "benchmarks.bf16_gate", f"--workdir={root / 'a'}",
                        f"--out={tmp_path / 'gate.json'}"], cwd=ROOT, capture_output=True, text=True, timeout=900)
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  res = json.loads((tmp_path / "gate.json").read_text())
  assert res["runs"]["float32"]["source"].endswith("DP.npz")  # the sweep's own outcomes, not re-run
  assert res["gate"]["n"] == 2 * res["seeds"] and not res["gate"]["enough_seeds"] and "no verdict" in out.stdout


@pytest.mark.slow  # about 10 minutes on 2 CPU cores (MJX physics and its compiles)
def test_square_pipeline_writes_report(square_run):
  """The whole pipeline on square, the MJX task: every stage runs and the report has every method."""
  root, out = square_run
  text = (root / "a" / "report" / "report.md").read_text()
  for method in ("DP", "DP-SS", "PPGuide-SS", "PPGuide-CG", "PPGuide"):
    assert f"| {method} |" in text
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches", "evaluation", "report"):
    assert f"[{stage}] done" in out
  # On MJX physics too, the branches start from the bags' exact states (a replay diverged on square).
  diag = json.loads((root / "a" / "branches" / "diagnostics.json").read_text())
  assert diag["state_source"] == "recorded" and diag["replay_max_abs_diff"] == 0.0


@pytest.mark.slow  # ~24 s: one method evaluated again
def test_a_changed_method_file_redoes_only_that_method(uninterrupted):
  """A truncated per-method file of a finished evaluation: only that method runs again, to the same
  numbers; the other methods' files are kept."""
  import shutil
  root, _ = uninterrupted
  work = root / "redo"
  shutil.copytree(root / "a", work, ignore=shutil.ignore_patterns(".jax_cache", "probe", "control"))
  path = work / "evaluation" / "PPGuide.npz"
  path.write_bytes(path.read_bytes()[:100])
  out = sweep(work, root / "cache")
  assert "[evaluation] 1 file(s) changed since the stage finished (PPGuide.npz): redoing only those" in out
  assert "[evaluation] DP: cached" in out and "[evaluation] Value-shift: cached" in out
  assert f"method 5/{len(METHODS)} PPGuide:" in out and out.count("[evaluation] method ") == 1
  a, b = np.load(root / "a" / "evaluation" / "PPGuide.npz"), np.load(path)
  for name in a.files:
    if name != "wall_s":
      np.testing.assert_array_equal(a[name], b[name], err_msg=name)
  assert read_csv(work / "report" / "results.csv") == read_csv(root / "a" / "report" / "results.csv")


def test_rollouts_and_branches_without_recorded_states_run_again(uninterrupted, tmp_path):
  """A work directory from before the rollouts recorded states: its finished rollouts are stale
  (the branches need states they did not record) and so are branches made from a replayed prefix;
  the finished ones of the shared sweep are not. The hooks are called directly: that a rerun of the
  rollouts with recording gives the same bags is tests/test_branch.py's."""
  import shutil
  from ppguide_jax.diffusion.policy import DiffusionPolicy
  from ppguide_jax.envs import make_env
  from ppguide_jax.pipeline import rollouts, stages, workdir as workdir_lib
  from ppguide_jax.pipeline.adapters import policy_config
  from ppguide_jax.sections import RunConfig
  root, _ = uninterrupted
  cfg = RunConfig.of(workdir_lib.open_workdir(str(root / "a"))[0])
  env = make_env(cfg.task)
  policy = DiffusionPolicy(policy_config(cfg, env))
  assert rollouts.stale(cfg, env, policy, str(root / "a" / "rollouts")) is None
  old = tmp_path / "rollouts"
  shutil.copytree(root / "a" / "rollouts", old)
  (old / "states.npz").unlink()
  assert "which were not recorded" in rollouts.stale(cfg, env, policy, str(old))
  ctx = stages.Context(cfg=cfg, env=env, policy=policy, root=str(root / "a"), dirs={}, timings={})
  assert stages._branches_stale(ctx, str(root / "a" / "branches"), {}) is None
  diag = json.loads((root / "a" / "branches" / "diagnostics.json").read_text())
  del diag["state_source"]
  (tmp_path / "branches").mkdir()
  (tmp_path / "branches" / "diagnostics.json").write_text(json.dumps(diag))
  assert "replayed" in stages._branches_stale(ctx, str(tmp_path / "branches"), {})
  # The Value-* methods' evaluation is stale once the branches ran again in the process.
  assert stages._evaluation_stale(ctx, "", {}) is None
  ctx.ran.add("branches")
  assert "branches" in stages._evaluation_stale(ctx, "", {})


@pytest.mark.slow  # ~50 s: a branches stage of its own
def test_branches_of_a_checkpoint_the_rollouts_did_not_run(uninterrupted):
  """branches.epoch an evaluation checkpoint outside rollouts.epochs: the branches stage rolls its
  episodes out itself (the rollouts' seeds, recording the states) and branches from them exactly."""
  import shutil
  root, _ = uninterrupted
  work = root / "eval_epoch"
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers"):
    shutil.copytree(root / "a" / stage, work / stage)
  out = sweep(work, root / "cache", "--config.branches.epoch=60", "--config.branches.value_select=last",
              "--until=branches")
  assert "[rollouts] cached" in out and "epoch 60 is not a rollouts checkpoint: rolling out 32 episodes of it on fresh seeds" in out
  diag = json.loads((work / "branches" / "diagnostics.json").read_text())
  assert diag["epoch"] == 60 and diag["state_source"] == "recorded" and diag["replay_max_abs_diff"] == 0.0
  # The chunks kept for a resume are gone once branches.npz holds them (and not among its files).
  assert not (work / "branches" / "chunks").exists()
  assert not any(f.startswith("chunks") for f in json.loads((work / "branches" / "stage.json").read_text())["files"])


def test_read_only_finished_workdir(uninterrupted, monkeypatch, capsys):
  """A finished work directory whose lock cannot be created (read-only): nothing to run, the report
  named; one with an unfinished stage: a one-line error with the fix, and nothing written."""
  import errno
  import shutil
  from ppguide_jax import pipeline
  from ppguide_jax.pipeline import workdir as workdir_lib
  from ppguide_jax.pipeline.errors import PipelineError

  root, _ = uninterrupted
  cfg, _ = workdir_lib.open_workdir(str(root / "a"))

  def refuse(self):
    raise PermissionError(errno.EACCES, "Permission denied", self.path)

  monkeypatch.setattr(workdir_lib.WorkdirLock, "__enter__", refuse)
  res = pipeline.run(cfg, str(root / "a"))
  printed = capsys.readouterr()
  assert "is read-only; every stage is finished with this config" in printed.out + printed.err
  assert res["dirs"]["report"] == str(root / "a" / "report")
  work = root / "readonly"
  shutil.copytree(root / "a", work, ignore=shutil.ignore_patterns(".jax_cache", "probe", "control", "report"))
  before = sorted(os.listdir(work))
  with pytest.raises(PipelineError, match=r"not writable .* stage 'report' is not finished with this config: copy it"):
    pipeline.run(cfg, str(work))
  assert sorted(os.listdir(work)) == before


@pytest.mark.slow  # ~100 s (experiments.control's dose cells); the shared sweep's own check is below
def test_ground_truth_guide_steers_the_decision_and_beats_its_random_control(uninterrupted):
  """The positive control on the shared sweep: the value guide learnt from branch outcomes at the
  fork knows that route A succeeds; guiding with it must move the decision toward A and raise
  success over DP (paired 95% intervals above zero), and a random direction of the same size must
  not do as well. Deterministic in its seeds."""
  from ppguide_jax.analysis import stats
  root, _ = uninterrupted
  # The every-call shift (one more sampler pass per call) is tested in test_rollout and test_fork.
  cmd = [sys.executable, "-m", "experiments.control", f"--workdir={root / 'a'}", "--w_fr=0.25", "--shift=0.3",
         "--candidates=0", "--call_shift=false"]
  env = sweep_env(root / "cache")
  proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
  with open(root / "a" / "control" / "control.json") as f:
    rows = {r["cell"]: r for r in json.load(f)["rows"]}
  outcomes = np.load(root / "a" / "control" / "outcomes.npz")
  guided, random_, dp = rows["Value-shift shift=0.3"], rows["Value-shift-random shift=0.3"], rows["DP"]
  assert guided["route_a_vs_dp"]["ci_low"] > 0, guided["route_a_vs_dp"]
  assert guided["vs_dp"]["ci_low"] > 0, guided["vs_dp"]
  assert guided["measured_shift"] > 0 and random_["measured_shift"] > 0
  vs_random = stats.clustered_difference(outcomes["Value-shift-random shift=0.3/success"],
                                         outcomes["Value-shift shift=0.3/success"])
  assert vs_random["ci_low"] > 0, vs_random
  assert 0 < dp["success"] < 1
  # The MIL chain's PPGuide is measured whatever it gives (the report's finding), not asserted; but
  # it must be guided at all: its correction moves the first chunk (a runner shared with DP once
  # kept DP's empty step mask, and PPGuide's rows equalled DP's).
  assert "PPGuide w_fr=0.25" in rows and "PPGuide-random w_fr=0.25" in rows
  assert rows["PPGuide w_fr=0.25"]["measured_shift"] > 0
  # Every finished cell is saved: the same command again runs none and writes the same table; other
  # flags are refused in one line and the cells are kept.
  text = (root / "a" / "control" / "control.md").read_text()
  again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  assert again.returncode == 0 and again.stdout.count("(finished earlier)") == len(rows), again.stdout[-2000:]
  assert (root / "a" / "control" / "control.md").read_text() == text
  other = subprocess.run(cmd + ["--sr_ratio=0.2"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  errs = [l for l in other.stderr.splitlines() if l.startswith("error:")]
  assert other.returncode == 1 and len(errs) == 1 and "holds cells of another run (differs in sr_ratio)" in errs[0]
  sigma = subprocess.run(cmd + ["--scale_by_sigma"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  assert sigma.returncode == 1 and "holds cells of another run (differs in eval)" in sigma.stderr, sigma.stderr[-2000:]
  assert len(os.listdir(root / "a" / "control" / "cells")) == len(rows)


def test_paper_guidance_with_ground_truth_labels_steers_and_beats_its_random_control(uninterrupted):
  """The paper's classifier and guidance rule, trained on the fork's ground-truth labels (SR: route
  A's fork calls, FR: failed route B's) instead of the MIL's: success above DP and above its random
  control at the guide's measured shift (one random direction held over each call, its strength
  scaled at the guide's chosen cell until its measured first-call chunk shift is the guide's),
  both paired 95% intervals above zero over the sweep's test seeds (each seed one cluster over the
  2 checkpoints), the control's shift within 10% of the guide's. Deterministic in its seeds."""
  from ppguide_jax.analysis import stats
  root, out = uninterrupted
  ev = root / "a" / "evaluation"
  r = dict(np.load(ev / "PPGuide-truth-random-call.npz"))
  g = dict(np.load(ev / "PPGuide-truth.npz"))
  dp = dict(np.load(ev / "DP.npz"))
  vs_dp = stats.clustered_difference(dp["test"], g["test"])
  vs_random = stats.clustered_difference(r["test"], g["test"])
  assert vs_dp["ci_low"] > 0 and vs_random["ci_low"] > 0, (vs_dp, vs_random)
  # Through the decision: the evaluation stores each test episode's route (the fork reports it), and
  # the guide raises the share of route A over DP's on the same seeds.
  assert g["test_route"].shape == g["test"].shape and set(np.unique(g["test_route"])) <= {-1.0, 0.0, 1.0}
  route = stats.clustered_difference(dp["test_route"] > 0, g["test_route"] > 0)
  assert route["ci_low"] > 0, route
  guide, control = float(r["shift_guide"]), float(r["shift_control"])
  assert guide > 0 and abs(control / guide - 1) <= 0.10, (guide, control)
  # The control ran at the cell the guide chose, with both weights times the stored scale, on the
  # test seeds only.
  assert "val" not in r and int(r["best"]) == int(g["best"])
  assert float(r["w_fr"]) == pytest.approx(float(g["w_fr"]) * float(r["shift_scale"]), rel=1e-5)
  assert float(r["w_sr"]) == pytest.approx(float(g["w_sr"]) * float(r["shift_scale"]), rel=1e-5)
  assert "PPGuide-truth-random-call: strength x" in out
  report = (root / "a" / "report" / "report.md").read_text()
  assert "PPGuide-truth-random-call: one random direction per policy call" in report
  truth = json.loads((root / "a" / "truth" / "stage.json").read_text())["summary"]
  sr, fr, _ = truth["counts_SR_FR_IR"]
  assert sr > 0 and fr > 0  # the labels the MIL could not give (no SR at z 1.5 or 2 on 3-call bags)

def test_guides_are_scored_at_fresh_fork_states_beside_a_random_scorer(uninterrupted):
  """experiments.guide_auc on the shared sweep: fresh episodes of the first evaluation checkpoint that
  is no rollouts checkpoint, branched at the fork (call 0); every guide the sweep trained is scored
  (the z classifiers, the ground-truth guide, the action-value guide) beside a random scorer. The
  action-value guide, learnt from branch outcomes at the fork of other episodes, ranks these
  candidates: its 95% interval above 0.5. A rollouts checkpoint is refused in one line."""
  root, _ = uninterrupted
  cmd = [sys.executable, "-m", "experiments.guide_auc", f"--workdir={root / 'a'}", "--calls=0", "--states=8"]
  env = sweep_env(root / "cache")
  proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
  r = json.loads((root / "a" / "guide_auc" / "guide_auc.json").read_text())
  assert r["epoch"] == 60 and r["calls"] == [0] and r["states"] == 8
  assert set(r["auc"]) == {"classifier z=1.5", "classifier z=2", "ground-truth guide", "value guide",
                           "random (control)"}
  assert r["auc"]["value guide"]["lo"] > 0.5, r["auc"]
  text = (root / "a" / "guide_auc" / "guide_auc.md").read_text()
  assert "| value guide |" in text and "{" not in text and f"{100 * r['base_success']:.1f}%" in text
  bad = subprocess.run(cmd + ["--epoch=40"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  errs = [l for l in bad.stderr.splitlines() if l.startswith("error:")]
  assert bad.returncode == 1 and len(errs) == 1 and "is a rollouts checkpoint" in errs[0], bad.stderr[-2000:]


def test_learning_curve_of_the_shared_sweeps_branches(uninterrupted):
  """experiments.learning_curve on the shared sweep's branches: rows per size with the split's
  counts (the curve's numbers: tests/test_learning_curve.py); an unknown guide is refused in one line."""
  root, _ = uninterrupted
  cmd = [sys.executable, "-m", "experiments.learning_curve", f"--workdir={root / 'a'}", "--sizes=4,100",
         "--guides=value"]
  env = sweep_env(root / "cache")
  proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
  curve = json.loads((root / "a" / "learning_curve" / "curve.json").read_text())
  assert sum(v["states"] for v in curve["split"].values()) == 16  # the ci preset's branched states
  assert [r["size"] for r in curve["rows"]] == [4, 100] and curve["rows"][1]["states"] == curve["split"]["train"]["states"]
  bad = subprocess.run(cmd[:-1] + ["--guides=mil"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
  assert bad.returncode == 1 and "--guides: 'mil' unknown" in bad.stderr


def test_changed_eval_field_reruns_only_evaluation(uninterrupted):
  root, _ = uninterrupted
  # One method (one compiled evaluator) keeps the rerun short; the methods are an eval field.
  out = sweep(root / "a", root / "cache", "--config.eval.methods=('DP',)", "--config.videos.methods=('DP',)",
              config=FORK[:1])
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches"):
    assert f"[{stage}] cached" in out
  assert "[evaluation] done" in out and "[report] done" in out
