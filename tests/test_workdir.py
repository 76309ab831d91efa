"""Stage fingerprints: existing work directories stay valid as config fields and stages are added."""
import dataclasses
import json
import os

import pytest

from ppguide_jax import config as config_lib
from ppguide_jax.config import config_from_dict
from ppguide_jax.pipeline import stages, workdir
from ppguide_jax.pipeline.workdir import Stage, fingerprints
from ppguide_jax.sections import RunConfig

# The config.json that the single-module pipeline.py (before ppguide_jax/pipeline/ and before any
# field of config.AS_BEFORE) wrote for configs/square.py's presets, and the fingerprints it computed:
# work directories written since then are valid only while these stay exactly the same.
with open(os.path.join(os.path.dirname(__file__), "data", "workdir_legacy_configs.json")) as f:
  LEGACY_CONFIGS = json.load(f)
LEGACY = {
    "ci": {"demos": "a13b70465c84ebeb", "policy": "e5cd17c4bee41db5", "rollouts": "4d23f2146e07855a",
           "mil": "55f1e47794546fa5", "relabel": "4ac13fc7e800b30b", "classifiers": "3d0de5a8ebfc2e9f",
           "evaluation": "5bc4aca090bf548c", "report": "0ab45c4701529dfa"},
    "smoke": {"demos": "5fbd77689ad3cf65", "policy": "97ef1ff544e612e6", "rollouts": "2f9782218033f056",
              "mil": "bc150a9581eeebb7", "relabel": "b5d071d1542cd232", "classifiers": "23b9b94c76e23cad",
              "evaluation": "858afd3f28590d06", "report": "5947526da69cbe5e"},
    "full": {"demos": "e36c318c55fde165", "policy": "61de4fe86d29b786", "rollouts": "395028dca8a57847",
             "mil": "609d00f21de86715", "relabel": "2a6c4f280a5dd935", "classifiers": "b4c80ae67bbdc113",
             "evaluation": "d079680e3a213a24", "report": "edac026755315d0c"},
}
LATER = ("classifiers", "evaluation", "report")


def legacy_part(fps):
  return {s: fps[s] for s in LEGACY["ci"]}


def legacy_config(preset):
  """The legacy square config.json of ``preset``, read back as ``workdir.open_workdir`` reads it."""
  return config_from_dict(LEGACY_CONFIGS[preset])


@pytest.mark.parametrize("preset", sorted(LEGACY))
def test_fingerprints_of_the_presets_are_unchanged(preset):
  assert legacy_part(fingerprints(legacy_config(preset))) == LEGACY[preset]


@pytest.mark.parametrize("preset", sorted(LEGACY))
def test_every_as_before_field_at_its_value_keeps_fingerprints(preset):
  raw = LEGACY_CONFIGS[preset]
  cfg = legacy_config(preset)  # migrated when read: every field of AS_BEFORE filled in
  for path, value in config_lib.AS_BEFORE.items():
    section, name = path.split(".")
    assert name not in raw.get(section, {}) and cfg[section][name] == value, path
  assert not cfg.branches.enabled and not cfg.videos.enabled  # sections added later: off
  assert legacy_part(fingerprints(cfg)) == LEGACY[preset]
  assert config_lib.migrate(cfg) is cfg and legacy_part(fingerprints(cfg)) == LEGACY[preset]  # idempotent


@pytest.mark.parametrize("field,neutral", [("classifier.fake_mode", "legacy"), ("eval.fake_repulsion", 0.0),
                                           ("eval.fake_grid", ())])
def test_new_field_at_its_neutral_value_or_absent_keeps_fingerprints(monkeypatch, field, neutral):
  monkeypatch.setitem(config_lib.AS_BEFORE, field, neutral)
  section, name = field.split(".")
  cfg = legacy_config("ci")  # absent from the old config.json: migrated to its value
  assert cfg[section][name] == neutral
  assert legacy_part(fingerprints(cfg)) == LEGACY["ci"]
  cfg[section][name] = neutral
  assert legacy_part(fingerprints(cfg)) == LEGACY["ci"]
  cfg[section][name] = "other" if isinstance(neutral, str) else (1.0,) if neutral == () else 1.0
  changed = fingerprints(cfg)
  first = "classifiers" if section == "classifier" else "evaluation"
  for stage, fp in LEGACY["ci"].items():
    assert (changed[stage] != fp) == (stage in LATER[LATER.index(first):]), stage


def test_new_inference_field_at_its_neutral_value_keeps_fingerprints(monkeypatch):
  """A new field that a stage reads by name, and that the policy's training section drops, as
  policy.inference_dtype: its neutral value hashes as before; another value re-runs from rollouts."""
  monkeypatch.setitem(config_lib.AS_BEFORE, "policy.fake_dtype", "float32")

  def add(s):
    if s.name == "policy":
      return dataclasses.replace(s, fields=(s.fields[0] + ",fake_dtype",) + s.fields[1:])
    if s.name == "rollouts":
      return dataclasses.replace(s, fields=s.fields + ("policy.fake_dtype",))
    return s
  monkeypatch.setattr(workdir, "STAGE_TABLE", tuple(map(add, stages.STAGE_TABLE)))
  cfg = legacy_config("ci")
  assert legacy_part(fingerprints(cfg)) == LEGACY["ci"]
  cfg.policy.fake_dtype = "float32"
  assert legacy_part(fingerprints(cfg)) == LEGACY["ci"]
  cfg.policy.fake_dtype = "bfloat16"
  changed = fingerprints(cfg)
  assert changed["demos"] == LEGACY["ci"]["demos"] and changed["policy"] == LEGACY["ci"]["policy"]
  assert all(changed[s] != LEGACY["ci"][s] for s in ("rollouts", "mil", "evaluation", "report"))


def test_policy_inference_dtype_does_not_retrain():
  cfg = legacy_config("ci")
  cfg.policy.inference_dtype = "bfloat16"
  changed = fingerprints(cfg)
  assert changed["policy"] == LEGACY["ci"]["policy"] and changed["rollouts"] != LEGACY["ci"]["rollouts"]


def with_optional_stage(monkeypatch, evaluation_reads):
  """The table with an optional `branches` stage after classifiers, which the evaluation and the
  report read when ``evaluation_reads(cfg)`` says so (the mechanism, whatever the real table's
  stages read)."""
  branches = Stage("branches", ("branches",), ("rollouts", "policy", "classifiers"), lambda c, out: {},
                   enabled=lambda cfg: "branches" in cfg and cfg.branches.enabled)
  table = []
  for s in stages.STAGE_TABLE:
    if s.name == "branches":  # the real one, once there: replaced by this one
      continue
    if s.name in ("evaluation", "report"):  # the report reads what the evaluation reads, here
      s = dataclasses.replace(s, reads=lambda cfg, s=s: tuple(r for r in s.reads_for(cfg) if r != "branches")
                              + tuple(evaluation_reads(cfg)))
    table.append(s)
    if s.name == "classifiers":
      table.append(branches)
  monkeypatch.setattr(workdir, "STAGE_TABLE", tuple(table))
  monkeypatch.setattr(workdir, "STAGE_BY_NAME", {s.name: s for s in table})


def test_optional_stage_changes_later_stages_only_when_they_read_it(monkeypatch):
  with_optional_stage(monkeypatch, lambda cfg: ("branches",) if "branches" in cfg.eval.methods else ())
  cfg = legacy_config("ci")
  off = fingerprints(cfg)
  assert "branches" not in off and off == LEGACY["ci"]  # no branches section: off
  cfg.branches = {"enabled": False, "num_states": 8}
  assert fingerprints(cfg) == LEGACY["ci"]  # disabled
  cfg.branches.enabled = True
  on = fingerprints(cfg)
  assert legacy_part(on) == LEGACY["ci"]  # on, but no evaluated method reads it
  cfg.branches.num_states = 16
  assert fingerprints(cfg)["branches"] != on["branches"] and legacy_part(fingerprints(cfg)) == LEGACY["ci"]
  # A method that reads the branches: evaluation and report now depend on them.
  cfg.eval.methods = tuple(cfg.eval.methods) + ("branches",)
  a = fingerprints(cfg)
  cfg.branches.num_states = 8
  b = fingerprints(cfg)
  assert a["branches"] != b["branches"] and a["evaluation"] != b["evaluation"] and a["report"] != b["report"]
  assert all(a[s] == b[s] for s in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers"))
  cfg.branches.enabled = False  # read but off: as if never there
  c = fingerprints(cfg)
  legacy_cfg = legacy_config("ci")
  legacy_cfg.eval.methods = cfg.eval.methods
  assert c == fingerprints(legacy_cfg)


def test_a_stage_cannot_read_a_later_one():
  table = (Stage("a", (), ("b",), lambda c, out: {}), Stage("b", (), (), lambda c, out: {}))
  with pytest.raises(AssertionError, match="reads"):
    stages._check_order(table)


def test_branches_section_switched_off_keeps_fingerprints():
  """The real table: an old config with the branches section added but disabled hashes as before."""
  from ppguide_jax.config import base_config
  cfg = legacy_config("ci")
  cfg.branches = base_config("square", "ci").branches
  cfg.branches.enabled = False
  assert fingerprints(cfg) == LEGACY["ci"]


def test_atomic_path_replaces_on_success_and_leaves_the_target_on_error(tmp_path):
  from ppguide_jax import checkpoint
  target = tmp_path / "sub" / "out.txt"
  with checkpoint.atomic_path(str(target), suffix=".txt") as tmp:
    assert tmp.endswith(".txt") and os.path.dirname(tmp) == str(target.parent)
    with open(tmp, "w") as f:
      f.write("first")
  assert target.read_text() == "first"
  with pytest.raises(KeyboardInterrupt):
    with checkpoint.atomic_path(str(target)) as tmp:
      with open(tmp, "w") as f:
        f.write("half")
      raise KeyboardInterrupt
  assert target.read_text() == "first" and os.listdir(target.parent) == ["out.txt"]


def test_atomic_files_get_an_ordinary_files_mode(tmp_path):
  """0666 less the umask, as open() would give, not mkstemp's 0600 (others could not read a report)."""
  import stat
  from ppguide_jax import checkpoint
  old = os.umask(0o022)
  try:
    checkpoint.save_text(str(tmp_path / "r.md"), "x")
    with open(tmp_path / "plain.md", "w") as f:
      f.write("x")
    os.umask(0o002)
    checkpoint.save_text(str(tmp_path / "g.md"), "x")
  finally:
    os.umask(old)
  mode = lambda n: stat.S_IMODE(os.stat(tmp_path / n).st_mode)
  assert mode("r.md") == mode("plain.md") == 0o644
  assert mode("g.md") == 0o664


# --- stale finished stages: re-run although their files check out ------------------------------

def _stage_runner(tmp_path, stale=None):
  """A one-stage table entry that counts its runs, its Workdir and a fresh-Context factory."""
  import importlib
  run_lib = importlib.import_module("ppguide_jax.pipeline.run")  # the package exports a function `run`
  calls = []

  def fn(ctx, out):
    calls.append(out)
    with open(os.path.join(out, "x.txt"), "w") as f:
      f.write(str(len(calls)))
    return {"n": len(calls)}

  stage = Stage("a", (), (), fn, stale=stale)
  wd = workdir.Workdir(str(tmp_path), {"a": "fa"})
  new_ctx = lambda: stages.Context(cfg=None, env=None, policy=None, root=str(tmp_path), dirs={}, timings={})
  go = lambda ctx: run_lib._run_stage(wd, stage, ctx, 1, 1)
  return calls, wd, new_ctx, go


def test_a_finished_stage_is_cached_unless_its_stale_rule_gives_a_reason(tmp_path, capsys):
  reasons = [None]
  calls, wd, new_ctx, go = _stage_runner(tmp_path, stale=lambda ctx, folder, rec: reasons[0])
  ctx = new_ctx()
  go(ctx)
  assert len(calls) == 1 and ctx.ran == {"a"}
  ctx = new_ctx()
  go(ctx)  # stale rule says None: cached
  assert len(calls) == 1 and ctx.ran == set() and "[a] cached" in capsys.readouterr().out
  reasons[0] = "the world changed"
  ctx = new_ctx()
  go(ctx)
  assert len(calls) == 2 and ctx.ran == {"a"} and wd.record("a")["summary"] == {"n": 2}
  assert "[a] the world changed: re-running it" in capsys.readouterr().out
  with open(tmp_path / "a" / "x.txt") as f:
    assert f.read() == "2"


def test_the_report_is_stale_once_a_stage_it_reads_ran_in_this_process():
  from ppguide_jax import config as config_lib
  cfg = config_lib.base_config("square", "ci")
  ctx = stages.Context(cfg=RunConfig.of(cfg), env=None, policy=None, root="", dirs={}, timings={})
  report = stages.STAGE_BY_NAME["report"]
  assert report.stale(ctx, "", {}) is None
  ctx.ran.add("policy")  # not read by the report: its inputs are the stages after it
  assert report.stale(ctx, "", {}) is None
  ctx.ran.add("evaluation")
  assert report.stale(ctx, "", {}) == "evaluation ran again since the report was written"


def _videos_dir(tmp_path, skipped, rerun):
  d = tmp_path / "videos"
  d.mkdir()
  rows = [{"method": "DP", "episode": 0, "eval_success": True, "rerun_success": rerun, "steps": None, "file": None}]
  (d / "videos.json").write_text(json.dumps({"epoch": 1, "skipped": skipped, "videos": rows}))
  return str(d), {"summary": {"videos": 0, "skipped": skipped}}


@pytest.mark.parametrize("usable", [True, False])
def test_videos_skipped_for_want_of_gl_rerun_once_a_backend_renders(tmp_path, monkeypatch, usable):
  from ppguide_jax import video as video_lib
  from ppguide_jax.pipeline import videos
  monkeypatch.setattr(video_lib, "usable_backends",
                      lambda: (("osmesa",), None) if usable else ((), video_lib.NO_GL + " (MUJOCO_GL=egl): x"))
  d, rec = _videos_dir(tmp_path, video_lib.NO_GL + " (MUJOCO_GL=egl): no EGL device", None)
  why = videos.stale(d, rec)
  assert (why is not None and "MUJOCO_GL=osmesa renders now" in why) if usable else why is None


@pytest.mark.parametrize("case", ["written", "no_positions", "render_failed_after_probe"])
def test_videos_not_skipped_for_want_of_gl_stay_finished(tmp_path, monkeypatch, case):
  from ppguide_jax import video as video_lib
  from ppguide_jax.pipeline import videos
  probes = []
  monkeypatch.setattr(video_lib, "usable_backends", lambda: probes.append(1) or (("egl",), None))
  skipped, rerun = {"written": (None, True),
                    "no_positions": ("videos skipped: the task's env has no MuJoCo positions to render", None),
                    "render_failed_after_probe": (video_lib.NO_GL + " (MUJOCO_GL=egl): crashed", False)}[case]
  d, rec = _videos_dir(tmp_path, skipped, rerun)
  assert videos.stale(d, rec) is None
  assert probes == []  # no backend probed (a second each) when the answer does not depend on it
