"""Experiment configuration: the default config, its presets and its validation.

``default_config(task)`` is the paper's protocol: the ConfigDict derived from the run config's
sections (``ppguide_jax/sections.py``: each setting's default, comment and check sits on its
section's dataclass, e.g. ``PolicyConfig``), with the task's decision states. A preset is a small
function that takes that config and overrides a few fields; ``PRESET_TABLE`` maps its name to it
and ``base_config(task, preset)`` applies one. A task's ``configs/<task>.py`` calls ``base_config``
and may override a few fields more. Presets:
  "full"   (default) the paper's protocol, powered: reference network, 100 DDPM steps, rollouts
           of epochs 250..450, evaluation at 500 and 550 on a small grid, 250 validation episodes
           per cell and 1000 test episodes per method and checkpoint.
  "hetero" as full, evaluated on much later checkpoints (1300..1600), the guide still trained
           on rollouts of 250..450 (the paper's heterogeneous setting).
  "smoke"  CPU, the whole pipeline in minutes: tiny networks, few episodes.
  "ci"     smaller still, for the end-to-end test.
"""
from __future__ import annotations

import difflib
import os
from typing import Any, Callable

import ml_collections

from ppguide_jax import sections
from ppguide_jax.evaluate.methods import METHODS, PAPER_METHODS

ConfigDict = ml_collections.ConfigDict


def did_you_mean(name: str, choices) -> str:
  """' (did you mean X?)' for the closest of ``choices`` to a misspelt ``name``, else ''."""
  close = difflib.get_close_matches(str(name), [str(c) for c in choices], n=1, cutoff=0.6)
  return f" (did you mean {close[0]!r}?)" if close else ""


# ----------------------------------------------------------------------------------------------
# The default config ("full"): the sections' defaults (``sections.SECTIONS``), and what depends on the task.

# Decision states of the branches stage at the GPU presets: call indices during the expert's task.
# square: its expert's whole task is 72 steps (9 calls of T_a = 8); states picked by relative
# position put half of a failed bag's states after it, where nothing is left to decide.
_DECISION_CALLS = {"square": (0, 2, 4, 6, 8), "square_bimodal": (0, 2, 4, 6, 8)}


def default_config(task: str) -> ConfigDict:
  """Returns a fresh config for ``task`` at the default preset, "full" (the module docstring)."""
  c = sections.config_dict(sections.RunConfig.defaults(task))
  c.branches.calls = _DECISION_CALLS.get(task, ())
  # The first evaluation checkpoint's own decisions (not a rollouts checkpoint: the branches stage
  # rolls its episodes out itself, on fresh seeds), and the action-value guide from them.
  c.branches.epoch = c.eval.epochs[0]
  return c


# ----------------------------------------------------------------------------------------------
# Presets: each takes the default config and overrides a few fields.


# Episode horizons of the CPU presets: square's are cut to what its expert (at most 76 steps) and
# a weak policy need; every other task keeps its default horizon, which its longer expert needs
# (transport ~270 steps, kitchen ~265, coffee_prep ~225: a 200-step cut would leave no demos).
_CPU_HORIZONS = {"square": {"smoke": 120, "ci": 100}, "square_bimodal": {"smoke": 120, "ci": 100}}


def _full(c: ConfigDict) -> ConfigDict:
  """The default config as it is: the paper's protocol, powered."""
  return c


def _hetero(c: ConfigDict) -> ConfigDict:
  """As full, evaluated on much later checkpoints; the guide still trains on epochs 250..450."""
  c.train.num_epochs = 1600
  c.train.checkpoint_epochs = (250, 300, 350, 400, 450, 1300, 1400, 1500, 1600)
  c.eval.epochs = (1300, 1400, 1500, 1600)
  c.branches.epoch = c.eval.epochs[0]
  return c


def _cpu(c: ConfigDict, preset: str) -> ConfigDict:
  """What the CPU presets share: small batches and networks, no lane refill, no videos."""
  c.demos.batch_size = 50
  c.train.learning_rate = 1e-3
  c.mil.encoder_dims, c.mil.attention_dim = (64,), 32
  c.classifier.hidden_dims = (64, 64)
  c.classifier.batch_size = 256
  # The paper's five methods on every z of z_grid (smoke takes a subset of the methods).
  c.eval.methods = PAPER_METHODS
  c.eval.z_choices = ()
  # No lane refill on the CPU presets: each compiled call holds all its items at once (nothing to
  # refill), and the refill loop's compile cost 40 s more than the fixed batch's on 2 cores.
  c.eval.lanes = 0
  c.videos.enabled = False
  c.branches.calls = ()  # the CPU presets branch at relative positions of their short episodes
  if c.task in _CPU_HORIZONS:
    c.env.episode_length = _CPU_HORIZONS[c.task][preset]
  return c


def _smoke(c: ConfigDict) -> ConfigDict:
  """CPU, the whole pipeline in minutes: tiny networks, few episodes."""
  c = _cpu(c, "smoke")
  c.demos.num_episodes = 100
  c.policy.down_dims = (32, 64, 128)
  c.policy.diffusion_step_embed_dim = 32
  c.policy.num_train_steps = 20
  # Measured on 2 CPU cores: batch 64 x 11 steps/epoch reaches 19-25% success by epoch 100-200
  # with this tiny network (batch 256 x 3 steps/epoch for 150 epochs stayed at 0%).
  c.train.batch_size = 64
  c.train.num_epochs = 200
  c.train.checkpoint_epochs = (100, 125, 150, 175, 200)
  c.train.warmup_steps = 50
  c.rollouts.epochs = (100, 125, 150)
  c.rollouts.episodes_per_checkpoint = 24
  c.mil.num_steps = 500
  c.classifier.num_steps = 500
  c.branches.enabled = False  # the CPU smoke run stays short; the ci preset covers the stage
  c.z_grid = (1.5, 2.0)
  c.eval.epochs = (175, 200)
  c.eval.w_sr_grid = (0.03,)
  c.eval.w_fr_grid = (0.25, 0.35)
  c.eval.val_episodes = 8
  c.eval.test_episodes = 16
  c.eval.chunk = 16  # divides every item count above: one compiled shape, no padded work
  # A stated subset of the paper's five methods, in one compiled evaluator: the stochastic-
  # sampling pair (DP-SS, PPGuide-SS) needs a second compile and 4x the sampling, which cost
  # 3 of the 10 minutes of a 2-core first run (2026-12-15); the ci and full presets run them.
  c.eval.methods = ("DP", "PPGuide-CG", "PPGuide")
  return c


def _ci(c: ConfigDict) -> ConfigDict:
  """Smaller still than smoke, for the end-to-end test: every stage, a few episodes each."""
  c = _cpu(c, "ci")
  c.demos.num_episodes = 8
  c.demos.fraction = 0.5
  c.policy.down_dims = (16, 32)
  c.policy.diffusion_step_embed_dim = 16
  c.policy.num_train_steps = 10
  c.train.num_epochs = 6
  c.train.checkpoint_epochs = (2, 4, 6)
  c.train.warmup_steps = 5
  c.train.resume_every = 2
  c.rollouts.epochs = (2, 4)
  c.rollouts.episodes_per_checkpoint = 4
  c.mil.num_steps = 50
  c.classifier.num_steps = 50
  c.branches.epoch = 4
  c.branches.num_states = 4
  c.branches.num_candidates = 2
  c.branches.num_continuations = 2
  c.branches.positions = (0.2, 0.6)
  c.branches.chunk = 4
  c.branches.value_steps = 20
  c.branches.value_hidden_dims = (32, 32)
  c.z_grid = (1.0, 1.5)
  c.eval.epochs = (4, 6)
  c.eval.w_sr_grid = (0.03,)
  c.eval.w_fr_grid = (0.3,)
  c.eval.val_episodes = 2
  c.eval.test_episodes = 4
  c.eval.chunk = 4
  return c


def decision_data(c: ConfigDict) -> ConfigDict:
  """Decision data at scale (a variant of a preset, e.g. ``configs/square_bimodal.py:full,decisions``):
  the branches stage on 2,000 decision states (calls 0..8) of 500 fresh episodes of the first
  evaluation checkpoint, 8 candidates x 2 continuations each (32,000 branch episodes), the data the
  guides' learning curve (``experiments.learning_curve``) trains on. Its branches run on 1,024
  refilled lanes, 256 states (4,096 branches) per compiled call."""
  c.branches.enabled = True
  c.branches.lanes = 1024
  c.branches.chunk = 256
  c.branches.epoch = int(c.eval.epochs[0])
  c.branches.num_episodes = 500
  c.branches.num_states = 2000
  c.branches.calls = tuple(range(9))
  c.branches.num_candidates = 8
  c.branches.num_continuations = 2
  return c


PRESET_TABLE: dict[str, Callable[[ConfigDict], ConfigDict]] = {
    "full": _full,
    "hetero": _hetero,
    "smoke": _smoke,
    "ci": _ci,
}
PRESETS = tuple(PRESET_TABLE)


def base_config(task: str, preset: str = "full") -> ConfigDict:
  """Returns a fresh config for ``task`` at ``preset`` (see the module docstring)."""
  if preset not in PRESET_TABLE:
    raise ValueError(f"unknown preset {preset!r}{did_you_mean(preset, PRESETS)}; expected one of {PRESETS}")
  c = PRESET_TABLE[preset](default_config(task))
  c.preset = preset
  return c


# ----------------------------------------------------------------------------------------------
# Reading a config.json back, and migrating one written before a field existed.

# Fields added after work directories were written (declared with ``settings.added`` on their
# section), with the value that means "as before" (not always today's default: branches.value_select
# was "last" before "held_out" existed). A config.json without one gets that value when it is read
# (``config_from_dict``), and at that value a field is left out of every stage's fingerprint
# (``pipeline.workdir``), so older work directories keep theirs. The eval fields that only the
# methods added with them read are neutral at their defaults.
AS_BEFORE: dict[str, Any] = sections.as_before()


def migrate(c: ConfigDict) -> ConfigDict:
  """Fills in, in place, what a config written before a field or section existed lacks: the
  fields of ``AS_BEFORE`` at their "as before" value, the later optional sections switched off.
  A config that has them all is unchanged; so are its stage fingerprints (returns ``c``)."""
  added = [name for name in sections.ADDED_SECTIONS if name not in c]
  for name in added:
    c[name] = sections.default_section(name)
    c[name].enabled = False
  for path, value in AS_BEFORE.items():
    section, field = path.split(".")
    if field not in c[section] or section in added:
      c[section][field] = value
  return c


def config_from_dict(d: dict) -> ConfigDict:
  """The inverse of the pipeline's ``config.json``: nested dicts -> ConfigDict, lists -> tuples,
  migrated (``migrate``) when the file predates a field.

  ``pipeline.fingerprints`` of the result equal those of the config that wrote the JSON.
  """
  def conv(v):
    if isinstance(v, dict):
      return ConfigDict({k: conv(x) for k, x in v.items()})
    if isinstance(v, list):
      return tuple(conv(x) for x in v)
    return v
  return migrate(conv(d))


# ----------------------------------------------------------------------------------------------
# Validation: each setting's own check lives on its section (``sections``), run when the typed view
# is built; here, what relates fields of different sections, in this order (the first failure is
# the one reported). A config.json written before a field existed is migrated when read
# (``config_from_dict``).


def _fail(field: str, msg: str):
  raise ValueError(f"config.{field}: {msg}")


def _check_task(c: ConfigDict) -> None:
  from ppguide_jax.envs import list_envs  # pylint: disable=import-outside-toplevel
  if c.task not in list_envs():
    _fail("task", f"unknown task {c.task!r}{did_you_mean(c.task, list_envs())}; registered: {list_envs()}")


def _check_z_choices(run: sections.RunConfig) -> None:
  for z in run.eval.z_choices:
    if not any(abs(z - g) < 1e-9 for g in run.z_grid):
      _fail("eval.z_choices", f"{z} is not in z_grid {tuple(run.z_grid)}")


def _check_videos(run: sections.RunConfig) -> None:
  if not run.videos.enabled:
    return
  for m in run.videos.methods:
    if m not in run.eval.methods:
      _fail("videos.methods", f"{m!r} is not one of eval.methods {run.eval.methods}")


def _check_branches(run: sections.RunConfig) -> None:
  """On when a Value-* method needs it; when on, its checkpoint is a saved one."""
  uses_value = any(METHODS[m].guide == "value" for m in run.eval.methods)
  if uses_value and not run.branches.enabled:
    _fail("branches.enabled", "the Value-* methods need the branches stage (its action-value guide)")
  uses_branch = [m for m in run.eval.methods if METHODS[m].guide == "branch"]
  if uses_branch and not run.branches.enabled:
    _fail("branches.enabled", f"{uses_branch[0]!r} needs the branches stage (its outcomes are the labels)")
  if run.branches.enabled and run.branches.epoch not in run.train.checkpoint_epochs:
    _fail("branches.epoch", f"{run.branches.epoch} is not a saved policy checkpoint (train.checkpoint_epochs "
          f"{run.train.checkpoint_epochs})")


def _check_truth(run: sections.RunConfig) -> None:
  """The ground-truth guide exists on the fork alone (its decision is known)."""
  truth = [m for m in run.eval.methods if METHODS[m].guide == "truth"]
  if truth and run.task != "fork":
    _fail("eval.methods", f"{truth[0]!r} needs the fork's ground-truth labels; task {run.task!r} has none")


def _check_epochs(run: sections.RunConfig) -> None:
  """Rolled-out and evaluated epochs are saved checkpoints."""
  saved = set(run.train.checkpoint_epochs)
  for field, epochs in (("rollouts.epochs", run.rollouts.epochs), ("eval.epochs", run.eval.epochs)):
    missing = [e for e in epochs if e not in saved]
    if missing:
      _fail(field, f"epochs {missing} are not in train.checkpoint_epochs {tuple(sorted(saved))}")


def _check_demos_file(run: sections.RunConfig) -> None:
  path = str(run.demos.hdf5_path or "")
  if path and not os.path.isfile(path):
    _fail("demos.hdf5_path", f"no such file: {path}")


_CHECKS = (_check_z_choices, _check_videos, _check_branches, _check_truth, _check_epochs, _check_demos_file)


def validate_config(c: ConfigDict) -> sections.RunConfig:
  """Checks a config once, before any work; raises ValueError naming the offending field
  (``sections.FieldNameError`` for a field that no section has). Returns the typed view."""
  _check_task(c)
  run = sections.RunConfig.of(c)
  for check in _CHECKS:
    check(run)
  return run
