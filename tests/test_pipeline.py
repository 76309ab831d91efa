"""End to end: the whole pipeline on `square` (ci preset), killed mid-run and resumed.

The uninterrupted run goes first and fills a shared XLA compilation cache, so the killed run and
its resumption mostly reuse compiled code (and they start from its demos and policy). The final numbers of the resumed run must equal those
of the uninterrupted one (same config, same seed).
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sweep(workdir, cache, *extra, wait=True):
  cmd = [sys.executable, "-m", "experiments.sweep", "--config=configs/square.py:ci", f"--workdir={workdir}", *extra]
  env = dict(os.environ, PPGUIDE_JAX_CACHE=str(cache), PYTHONUNBUFFERED="1")
  proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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


def test_pipeline_writes_report(uninterrupted):
  root, out = uninterrupted
  report = root / "a" / "report"
  for name in ("report.md", "results.csv", "success_vs_strength.png", "success_vs_z.png", "mil_attention.png"):
    assert (report / name).exists(), name
  text = (report / "report.md").read_text()
  for method in ("DP", "DP-SS", "PPGuide-SS", "PPGuide-CG", "PPGuide"):
    assert f"| {method} |" in text
  rows = read_csv(report / "results.csv").strip().splitlines()
  assert len(rows) == 1 + 3 * 5  # header + (2 eval checkpoints and their pool) x 5 methods
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches", "evaluation", "report"):
    assert f"[{stage}] done" in out
  assert "## Does the guide rank actions?" in text and "random (control)" in text
  assert (report / "branches.png").exists()
  assert "MIL bag accuracy: train" in text and "held-out" in text
  assert "The held-out BCE was lowest" in text and "`mil.select` = last" in text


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
  out = sweep(work, root / "cache", "--partial_report")
  assert "done in" not in out  # nothing ran
  text = (work / "report_partial" / "report.md").read_text()
  assert "Not evaluated yet" in text and "PPGuide-SS" in text.split("Not evaluated yet")[1].splitlines()[0]
  assert "| DP |" in text and "| PPGuide |" in text and "| PPGuide-SS |" not in text
  assert not (work / "report").exists() and not (work / "evaluation").exists()
  # No method evaluated yet: the branch diagnostics alone; without them, a named error and no folder.
  for f in (work / "evaluation.partial").glob("*.npz"):
    f.unlink()
  sweep(work, root / "cache", "--partial_report")
  text = (work / "report_partial" / "report.md").read_text()
  assert "## Does the guide rank actions?" in text and "| DP |" not in text
  # A time limit during the branches' successors, before the evaluation wrote anything: the same.
  shutil.rmtree(work / "evaluation.partial")
  sweep(work, root / "cache", "--partial_report")
  text = (work / "report_partial" / "report.md").read_text()
  assert "## Does the guide rank actions?" in text and "Replay: median difference" in text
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
  proc = sweep(work, root / "cache", only, wait=False)
  deadline = time.time() + 900
  first = work / "evaluation.partial" / "DP.npz"
  while not first.exists():
    assert proc.poll() is None, proc.stdout.read()[-4000:]
    assert time.time() < deadline
    time.sleep(0.1)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert not (work / "evaluation").exists() and not (work / "report").exists()
  out = sweep(work, root / "cache", only, "--eval_order=PPGuide")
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


def test_changed_eval_field_reruns_only_evaluation(uninterrupted):
  root, _ = uninterrupted
  # One method (one compiled evaluator) keeps the rerun short; the methods are an eval field.
  out = sweep(root / "a", root / "cache", "--config.eval.methods=('DP',)", "--config.videos.methods=('DP',)")
  for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "branches"):
    assert f"[{stage}] cached" in out
  assert "[evaluation] done" in out and "[report] done" in out


@pytest.mark.slow  # a re-run, a replay and the rendering: ~100 s alone, ~140 s in the suite (2 cores)
def test_videos_stage_renders_or_says_why(uninterrupted):
  """videos.enabled on the finished workdir (the overrides of the test above, so only the videos
  and report stages run): a rendered episode per method and outcome in the report, or the reason."""
  root, _ = uninterrupted
  out = sweep(root / "a", root / "cache", "--config.eval.methods=('DP',)", "--config.videos.methods=('DP',)",
              "--config.videos.enabled=True")
  assert "[evaluation] cached" in out and "[videos] done" in out and "[report] done" in out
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


def test_probe_guidance_on_the_finished_workdir(uninterrupted, tmp_path):
  root, _ = uninterrupted
  cmd = [sys.executable, "-m", "experiments.probe_guidance", "--config=configs/square.py:ci",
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
def test_bf16_gate_on_the_finished_workdir(uninterrupted, tmp_path):
  root, _ = uninterrupted
  out = subprocess.run([sys.executable, "-m", "benchmarks.bf16_gate", f"--workdir={root / 'a'}",
                        f"--out={tmp_path / 'gate.json'}"], cwd=ROOT, capture_output=True, text=True, timeout=900)
  assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
  res = json.loads((tmp_path / "gate.json").read_text())
  assert res["runs"]["float32"]["source"].endswith("DP.npz")  # the sweep's own outcomes, not re-run
  assert res["gate"]["n"] == 2 * res["seeds"] and not res["gate"]["enough_seeds"] and "no verdict" in out.stdout
