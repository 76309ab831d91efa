import importlib.util
import os

import jax
import pytest

from ppguide_jax.config import PRESET_TABLE, PRESETS, base_config, default_config, validate_config
from ppguide_jax.pipeline.workdir import fingerprints

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def preset_config(task, arg):
  """configs/<task>.py's get_config(arg), unlocked (ppguide_jax.table.load_task_config parses a path the
  sweep's way, overrides included, and locks it)."""
  spec = importlib.util.spec_from_file_location(f"cfg_{task}", os.path.join(ROOT, "configs", f"{task}.py"))
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod.get_config(arg)


@pytest.mark.parametrize("preset", ["full", "hetero", "smoke", "ci"])
def test_square_presets_validate(preset):
  c = preset_config("square", preset)
  validate_config(c)
  if preset == "full":
    assert c.eval.test_episodes >= 50 and c.policy.down_dims == (256, 512, 1024)
    assert c.policy.num_train_steps == 100 and tuple(c.eval.epochs) == (500, 550)


def test_square_bimodal_ceiling_variant():
  """`<preset>,ceiling` is the preset with mode-A demos only; the env field exists only there, so
  the main run's fingerprints do not move; a wrong variant is one clear error."""
  main, ceiling = preset_config("square_bimodal", "full"), preset_config("square_bimodal", "full,ceiling")
  validate_config(ceiling)
  assert ceiling.env.expert_mode_b_prob == 0.0 and "expert_mode_b_prob" not in main.env
  assert preset_config("square_bimodal", "ci,ceiling").preset == "ci"
  fa, fb = fingerprints(main), fingerprints(ceiling)
  assert fa["demos"] != fb["demos"]
  with pytest.raises(ValueError, match="unknown variant 'celing' of square_bimodal"):
    preset_config("square_bimodal", "full,celing")


def test_decision_data_variant_changes_only_the_branches_stage_and_its_readers():
  """`<preset>,decisions` (square and square_bimodal, with or without ,ceiling): the branches stage on
  2,000 states of 500 fresh episodes of the first evaluation checkpoint, 8 x 2 each; every stage
  before it keeps its fingerprint, so the decision data reuses a finished run's policy and guides."""
  for task, arg in (("square", "full,decisions"), ("square_bimodal", "full,decisions"),
                    ("square_bimodal", "full,ceiling,decisions")):
    main = preset_config(task, arg.replace(",decisions", ""))
    big = preset_config(task, arg)
    validate_config(big)
    b = big.branches
    assert (b.num_states, b.num_episodes, b.num_candidates, b.num_continuations) == (2000, 500, 8, 2)
    assert tuple(b.calls) == tuple(range(9)) and b.epoch == big.eval.epochs[0]
    # On refilled lanes, each compiled call holding several lanes' worth of branches.
    assert b.lanes == 1024 and b.chunk * b.num_candidates * b.num_continuations >= 4 * b.lanes
    assert main.branches.lanes == 0
    assert b.epoch not in tuple(big.rollouts.epochs)  # fresh episodes: no guide trained on them
    fa, fb = fingerprints(main), fingerprints(big)
    for stage in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers"):
      assert fa[stage] == fb[stage], (task, arg, stage)
    assert fa["branches"] != fb["branches"]
  with pytest.raises(ValueError, match="unknown variant 'decision' of square"):
    preset_config("square", "full,decision")


def test_the_branches_stage_rolls_out_its_num_episodes_of_a_fresh_checkpoint(monkeypatch):
  """branches.num_episodes: the episodes the stage rolls out itself of a checkpoint that is not a
  rollouts checkpoint (0: rollouts.episodes_per_checkpoint, as before the field)."""
  from ppguide_jax.diffusion.policy import DiffusionPolicy
  from ppguide_jax.pipeline import api, branches

  class Rolled(Exception):
    pass

  def fake_rollout(env, policy, params, key, n, record_calls=()):
    raise Rolled(n)
  monkeypatch.setattr(branches, "rollout", fake_rollout)
  cfg = preset_config("fork", "ci")
  env = api.make_task_env(cfg)
  policy = DiffusionPolicy(api.policy_config(cfg, env))
  cfg.branches.epoch = 60  # an evaluation checkpoint, not one of rollouts.epochs (20, 40)
  for n, want in ((0, cfg.rollouts.episodes_per_checkpoint), (5, 5)):
    cfg.branches.num_episodes = n
    with pytest.raises(Rolled) as e:
      branches._episodes(cfg, env, policy, "", None, jax.random.key(0))
    assert e.value.args[0] == want


@pytest.mark.parametrize("field,value,match", [
    ("mil.skip_calls", -1, "mil.skip_calls"),
    ("mil.val_fraction", 1.0, "mil.val_fraction"),
    ("mil.val_fraction", -0.1, "mil.val_fraction"),
    ("mil.weight_decay", -1e-4, "mil.weight_decay"),
    ("mil.select", "best", "mil.select"),
    ("demos.batch_size", -5, "demos.batch_size"),
    ("eval.methods", ("DP", "PPGuide-XL"), "eval.methods"),
    ("eval.methods", (), "eval.methods"),
    ("eval.w_fr_grid", (), "eval.w_fr_grid"),
    ("eval.w_sr_grid", (-0.1,), "eval.w_sr_grid"),
    ("z_grid", (2.0, 5.5), "z_grid"),
    ("z_grid", (0.0,), "z_grid"),
    ("policy.action_horizon", 20, "policy.action_horizon"),
    ("eval.epochs", (500, 600), "eval.epochs"),
    ("task", "sqaure", "task"),
    ("demos.fraction", 0.0, "demos.fraction"),
    ("train.learning_rate", -1e-4, "train.learning_rate"),
    ("classifier.mode", "clean", "classifier.mode"),
    ("eval.z_choices", (3.0,), "eval.z_choices"),
    ("eval.lanes", -1, "eval.lanes"),
    ("eval.rerank_candidates", 0, "eval.rerank_candidates"),
    ("videos.fps", 0.0, "videos.fps"),
    ("videos.methods", ("DP-XL",), "videos.methods"),
    ("branches.epoch", 123, "branches.epoch"),
    ("branches.positions", (1.0,), "branches.positions"),
    ("branches.enabled", False, "branches.enabled"),
    ("demos.hdf5_filter_key", "train", "demos.hdf5_filter_key"),
    ("train.num_epochs", 500, "train.checkpoint_epochs"),
])
def test_bad_config_fields_are_named(field, value, match):
  c = base_config("square", "full")
  section, _, name = field.rpartition(".")
  (c[section] if section else c)[name] = value
  with pytest.raises(ValueError, match=match.replace(".", r"\.")):
    validate_config(c)


def test_best_val_needs_held_out_bags():
  c = base_config("square", "full")
  c.mil.select = "best_val"
  validate_config(c)
  c.mil.val_fraction = 0.0
  with pytest.raises(ValueError, match=r"mil\.select.*val_fraction"):
    validate_config(c)


def test_fingerprints_change_only_downstream():
  a = fingerprints(base_config("square", "smoke"))
  c = base_config("square", "smoke")
  c.eval.w_fr_grid = (0.1, 0.2)
  b = fingerprints(c)
  assert all(a[s] == b[s] for s in ("demos", "policy", "rollouts", "mil", "relabel", "classifiers"))
  assert a["evaluation"] != b["evaluation"] and a["report"] != b["report"]
  c.mil.num_steps = 7
  b = fingerprints(c)
  assert a["rollouts"] == b["rollouts"] and a["mil"] != b["mil"] and a["classifiers"] != b["classifiers"]


def test_fingerprints_sampler_is_not_training():
  """DDIM instead of DDPM reuses demos and the trained series; everything that samples re-runs."""
  a = fingerprints(base_config("square", "smoke"))
  c = base_config("square", "smoke")
  c.policy.sampler, c.policy.num_inference_steps = "ddim", 10
  b = fingerprints(c)
  assert a["demos"] == b["demos"] and a["policy"] == b["policy"]
  assert all(a[s] != b[s] for s in ("rollouts", "mil", "evaluation", "report"))
  c.policy.kernel_size = 3
  assert fingerprints(c)["policy"] != a["policy"]


@pytest.mark.parametrize("task", ["transport", "stack_d1", "stack_three_d1", "coffee_d2", "coffee_prep_d1",
                                  "mug_cleanup_d1", "kitchen_d1"])
def test_other_task_configs_validate(task):
  c = preset_config(task, "full")
  assert c.task == task
  validate_config(c)


@pytest.mark.parametrize("preset", ["smoke", "ci"])
def test_cpu_presets_cut_only_square_horizon(preset):
  """square's (and square_bimodal's) CPU presets cut the horizon; the other tasks' longer experts
  keep theirs (a cut below the expert's ~270 steps, as transport's, would leave no successful
  demonstration)."""
  from ppguide_jax.envs import get_default_config, list_envs
  for task in ("square", "square_bimodal"):
    assert base_config(task, preset).env.episode_length < get_default_config(task).episode_length
  for task in list_envs():
    if task not in ("square", "square_bimodal"):
      assert "episode_length" not in base_config(task, preset).env, task
  assert preset_config("transport", preset).env.get("episode_length") is None


def test_unknown_preset():
  with pytest.raises(ValueError, match="preset"):
    base_config("square", "huge")
  with pytest.raises(ValueError, match=r"unknown preset 'smok' \(did you mean 'smoke'\?\); expected one of"):
    base_config("square", "smok")
  with pytest.raises(ValueError, match=r"unknown preset 'smok' \(did you mean 'smoke'\?\) for configs/fork\.py"):
    preset_config("fork", "smok")


def test_preset_table():
  """The default is "full"; the presets only override fields of the default (the CPU ones also
  set env.episode_length), and every preset of every config file validates."""
  assert PRESETS == tuple(PRESET_TABLE) == ("full", "hetero", "smoke", "ci")
  default = default_config("square").to_dict()
  assert default == base_config("square").to_dict() == preset_config("square", "").to_dict()

  def paths(c, prefix=""):
    return {p for k, v in c.items()
            for p in (paths(v, f"{prefix}{k}.") if hasattr(v, "items") else {f"{prefix}{k}"})}
  for preset in PRESETS:
    extra = paths(base_config("square", preset)) - paths(default_config("square"))
    assert extra <= {"env.episode_length"}, (preset, extra)
  for task, presets in (("square", PRESETS), ("kitchen_d1", PRESETS), ("fork", ("smoke", "ci", "full"))):
    for preset in presets:
      c = preset_config(task, preset)
      assert c.preset == preset
      validate_config(c)


def _config_files():
  return sorted(f[:-3] for f in os.listdir(os.path.join(ROOT, "configs")) if f.endswith(".py") and f != "table.py")


def test_typed_config_holds_every_field_of_every_config_file_and_preset():
  """sections.RunConfig lists the same fields as the ConfigDict, for every task's config file and
  preset, with the same values (sequences as tuples); the ConfigDict derived from it is the config
  itself; it is frozen, and building it twice is the identity."""
  import dataclasses
  from ppguide_jax.settings import settings_of
  from ppguide_jax.sections import RunConfig, SECTIONS, config_dict
  for task in _config_files():
    for preset in ("full", "hetero", "smoke", "ci") if task != "fork" else ("full", "smoke", "ci"):
      c = preset_config(task, preset)
      run = RunConfig.of(c)
      typed = {f.name: getattr(run, f.name) for f in dataclasses.fields(run)}
      typed = {k: settings_of(v) if k in SECTIONS else dict(v) if k == "env" else v for k, v in typed.items()}
      assert typed == c.to_dict(), (task, preset)
      assert config_dict(run).to_dict() == c.to_dict(), (task, preset)
      assert RunConfig.of(run) is run
  assert set(SECTIONS) == {k for k, v in default_config("square").items() if hasattr(v, "items")} - {"env"}
  with pytest.raises(dataclasses.FrozenInstanceError):
    run.mil.num_steps = 1
  assert hash(run) == hash(RunConfig.of(c))  # hashable: usable as a static argument or a cache key
  assert dict(RunConfig.of(base_config("square", "ci")).env) == {"episode_length": 100}


def test_typed_config_names_an_unknown_or_missing_field():
  from ppguide_jax.sections import RunConfig
  c = base_config("square", "ci")
  c.mil.num_stepz = 3
  with pytest.raises(ValueError, match=r"config\.mil: unknown field 'num_stepz'"):
    RunConfig.of(c)
  c = base_config("square", "ci")
  del c.eval["lanes"]
  with pytest.raises(ValueError, match=r"config\.eval: no field 'lanes'"):
    RunConfig.of(c)
  c = base_config("square", "ci")
  c.extra = 1
  with pytest.raises(ValueError, match=r"config: unknown field 'extra'"):
    RunConfig.of(c)


def test_typed_config_of_an_old_config_json():
  """A config.json written before the later fields and sections existed is migrated when read and
  then builds the typed config like any other."""
  import json
  from ppguide_jax import config as config_lib
  from ppguide_jax.sections import RunConfig
  d = json.loads(json.dumps(base_config("square", "ci").to_dict()))
  for section, field in (p.split(".") for p in config_lib.AS_BEFORE):
    d[section].pop(field, None)
  del d["branches"], d["videos"]
  run = RunConfig.of(config_lib.config_from_dict(d))
  assert not run.branches.enabled and not run.videos.enabled and run.eval.lanes == 0
  assert run.classifier.mode == "noise_aware" and isinstance(run.eval.methods, tuple)


def test_the_runner_refuses_a_field_no_section_has_in_one_line(tmp_path):
  """A config file that sets a field the config does not have: validation knows nothing of it, the
  typed view does; the runner stops with one line naming it, before anything is written."""
  from ppguide_jax import pipeline
  from ppguide_jax.pipeline.errors import PipelineError
  c = base_config("square", "ci")
  c.eval.test_episode = 8  # a typo of test_episodes
  with pytest.raises(PipelineError, match=r"config\.eval: unknown field 'test_episode'.*--config"):
    pipeline.run(c, str(tmp_path / "work"))
  assert not (tmp_path / "work").exists() or not os.listdir(tmp_path / "work")


def test_matched_control_runs_after_its_source_and_needs_it():
  """PPGuide-random-matched takes the cell PPGuide chose: it runs right after PPGuide, whatever the
  order asked, and a config without PPGuide is refused in one line."""
  from ppguide_jax.evaluate import TABLE_METHODS, get_method, method_episodes
  from ppguide_jax.pipeline.evaluation import run_order
  assert run_order(("DP", "PPGuide-random-matched", "PPGuide-CG", "PPGuide")) == (
      "DP", "PPGuide-CG", "PPGuide", "PPGuide-random-matched")
  assert run_order(TABLE_METHODS, order=("PPGuide-random-matched", "DP")) == (
      "DP", "DP-SS", "PPGuide-SS", "PPGuide-CG", "PPGuide", "PPGuide-random-matched")
  assert run_order(("DP", "PPGuide"), order=("PPGuide",)) == ("PPGuide", "DP")
  c = base_config("square", "ci")
  c.eval.methods = ("DP", "PPGuide-random-matched")
  with pytest.raises(ValueError, match=r"'PPGuide-random-matched' runs at the cell 'PPGuide' chose"):
    validate_config(c)
  c.eval.methods = TABLE_METHODS
  validate_config(c)
  # No validation search of its own: its test seeds only.
  epochs, n_test = len(c.eval.epochs), c.eval.test_episodes
  assert method_episodes(c, get_method("PPGuide-random-matched")) == epochs * n_test
  assert method_episodes(c, get_method("PPGuide-random")) > epochs * n_test


def test_a_setting_is_one_field_on_its_section(monkeypatch):
  """A field on a section's dataclass is all a new setting takes: it appears in the ConfigDict (its
  default, overridable), in the typed view and in the fingerprint of the stage that reads the
  section; declared with ``settings.added``, old work directories keep their fingerprints."""
  import dataclasses
  from ppguide_jax import config as config_lib
  from ppguide_jax import sections, settings
  from ppguide_jax.mil.train import MILConfig
  from ppguide_jax.sections import RunConfig

  @dataclasses.dataclass(frozen=True)
  class MILWithTemperature(MILConfig):
    temperature: float = 1.0

  before = fingerprints(base_config("square", "ci"))
  monkeypatch.setitem(sections.SECTIONS, "mil", MILWithTemperature)
  c = base_config("square", "ci")
  assert c.mil.temperature == 1.0
  run = validate_config(c)
  assert isinstance(run.mil, MILWithTemperature) and run.mil.temperature == 1.0
  after = fingerprints(c)
  assert all(after[s] == before[s] for s in ("demos", "policy", "rollouts")) and after["mil"] != before["mil"]
  c.mil.temperature = 2.0  # as --config.mil.temperature=2.0
  assert RunConfig.of(c).mil.temperature == 2.0 and fingerprints(c)["mil"] != after["mil"]

  @dataclasses.dataclass(frozen=True)
  class MILWithAdded(MILConfig):
    temperature: float = settings.added(1.0, as_before=1.0)

  monkeypatch.setitem(sections.SECTIONS, "mil", MILWithAdded)
  # config.AS_BEFORE is derived from the sections when the module loads; here the section changed later.
  monkeypatch.setattr(config_lib, "AS_BEFORE", sections.as_before())
  assert config_lib.AS_BEFORE["mil.temperature"] == 1.0
  assert fingerprints(base_config("square", "ci")) == before
  old = config_lib.config_from_dict(_without_temperature())
  assert old.mil.temperature == 1.0 and fingerprints(old) == before


def _without_temperature():
  """square ci's config.json as written before mil.temperature existed."""
  d = base_config("square", "ci").to_dict()
  del d["mil"]["temperature"]
  return d


def test_settings_not_in_the_config_dict():
  """Env-derived and library-only fields of a section are not settings: not in the ConfigDict."""
  c = base_config("square", "full")
  for section, name in (("policy", "obs_dim"), ("policy", "act_dim"), ("policy", "cond_predict_scale"),
                        ("train", "ema_power"), ("train", "adam_b1"), ("mil", "batch_size")):
    assert name not in c[section], (section, name)
  assert c.policy.num_inference_steps is None
  c.policy.num_inference_steps = 10  # a typed placeholder: an int override parses
  assert validate_config(c).policy.num_inference_steps == 10


def test_committed_config_json_files_build_the_typed_view_and_derive_back():
  """Every committed results/**/config.json passes its sections' checks, and the ConfigDict derived
  from its typed view has the same fields, values and fingerprints."""
  import glob
  import json
  from ppguide_jax import config as config_lib
  from ppguide_jax.sections import RunConfig, config_dict
  paths = sorted(glob.glob(os.path.join(ROOT, "results", "**", "config.json"), recursive=True))
  assert paths
  for path in paths:
    with open(path) as f:
      c = config_lib.config_from_dict(json.load(f))
    back = config_dict(RunConfig.of(c))
    assert back.to_dict() == c.to_dict() and fingerprints(back) == fingerprints(c), path


def test_the_guide_classifiers_library_defaults_are_its_sections():
  """One definition: the library's GuideTrainConfig and GuideClassifier take their defaults from the
  run config's ``classifier`` section (ClassifierConfig), so a default changed there is the default
  everywhere (the noise-aware mode is GuideTrainConfig's own)."""
  import dataclasses
  from ppguide_jax.guidance.classifier import ClassifierConfig, GuideClassifier, GuideTrainConfig
  section, lib = ClassifierConfig(), GuideTrainConfig()
  assert dataclasses.replace(section, mode="noise_aware").train_config() == lib
  assert GuideClassifier().hidden_dims == section.hidden_dims == lib.hidden_dims
  assert GuideClassifier().step_embed_dim == lib.step_embed_dim
