"""The run config's sections, typed and frozen: each setting's one default, comment and check.

A run config is a ``RunConfig``: a few top-level fields and one frozen dataclass per section
(``SECTIONS``). Where the library has a dataclass for a section, that dataclass is the section
(``PolicyConfig``, ``TrainConfig``, ``MILConfig``, the guide's ``ClassifierConfig``, the
evaluation's ``EvalConfig``); the stages without one have theirs here. The ml_collections
ConfigDict that the CLI overrides, config.json stores and the stage fingerprints hash is derived
from these dataclasses (``config_dict``); presets (``ppguide_jax/config.py``, ``configs/``) override
a few of its fields, and ``RunConfig.of(cfg)`` turns it back into the typed view that the runner
hands to the stages, running each section's checks. A new setting is one field on one section
(``ppguide_jax/settings.py`` says how to mark a field that is not a setting, or one added after work
directories were written).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Any

import ml_collections

from ppguide_jax import settings
from ppguide_jax.diffusion.policy import PolicyConfig
from ppguide_jax.diffusion.train import TrainConfig
from ppguide_jax.evaluate.section import EvalConfig
from ppguide_jax.guidance.classifier import ClassifierConfig
from ppguide_jax.mil.train import MILConfig

Floats = tuple[float, ...]
Ints = tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class DemosSection:
  """Expert demonstrations; the base policy trains on ``fraction`` of the successful ones.

  Attributes:
    num_episodes: expert episodes to generate.
    noise_std: the expert's action noise.
    fraction: share of the successful demos the policy trains on.
    batch_size: episodes per compiled expert rollout (0 = all at once). The CPU presets use 50:
      jaxlib 0.10's batched CPU Cholesky (MJX's Newton solver) was seen to deadlock at 100+
      parallel episodes.
    hdf5_path: a low-dim robomimic-format file to train on instead of the scripted expert's
      demos ("" = the expert); hdf5_obs_keys: its obs keys in order (empty: the order the file
      stores); hdf5_filter_key: an optional mask/ split.
  """
  num_episodes: int = 200
  noise_std: float = 0.1
  fraction: float = 0.1
  batch_size: int = 0
  hdf5_path: str = settings.added("", as_before="")
  hdf5_obs_keys: tuple[str, ...] = settings.added((), as_before=())
  hdf5_filter_key: str = settings.added("", as_before="")

  def __post_init__(self):
    check = functools.partial(settings.check, owner=self)
    settings.check_at_least_one(self, "num_episodes")
    check(0.0 < self.fraction <= 1.0, field="fraction", msg=f"must be in (0, 1], got {self.fraction}")
    check(self.noise_std >= 0, field="noise_std", msg=f"must be >= 0, got {self.noise_std}")
    for name in ("hdf5_obs_keys", "hdf5_filter_key"):
      check(not getattr(self, name) or bool(self.hdf5_path), field=name,
            msg="set only with demos.hdf5_path (the file to read from)")
    check(int(self.batch_size) >= 0, field="batch_size",
          msg=f"must be >= 0 (0 = all episodes at once), got {self.batch_size}")


@dataclasses.dataclass(frozen=True)
class RolloutsSection:
  """Rollouts of early checkpoints: the MIL's training bags.

  Attributes:
    epochs: the rolled-out policy checkpoints.
    episodes_per_checkpoint: episodes (bags) per checkpoint.
  """
  epochs: Ints = (250, 300, 350, 400, 450)
  episodes_per_checkpoint: int = 100

  def __post_init__(self):
    settings.check(len(self.epochs) > 0, self, "epochs", "empty grid")
    settings.check_at_least_one(self, "episodes_per_checkpoint")


@dataclasses.dataclass(frozen=True)
class BranchesSection:
  """Counterfactual branch rollouts (ppguide_jax/rollout/branch.py, stage ``branches``).

  The stage runs after ``classifiers``: from ``num_states`` states along the episodes of
  checkpoint ``epoch`` (any saved checkpoint: the rollouts stage's episodes when it is one of
  ``rollouts.epochs``, else the stage's own rollout of it on fresh seeds; either way each branch
  starts from its episode's recorded state), at relative positions ``positions`` of the episodes
  (or at the call indices ``calls``), ``num_candidates`` policy chunks each, executed and
  continued with the unguided policy under ``num_continuations`` seeds. Gives the ground truth of
  whether the action matters and whether the guide ranks actions, and trains the action-value
  guide of the Value-* methods.

  Attributes:
    epoch: the branched checkpoint (``config.default_config`` sets the first evaluation one).
    calls: absolute call indices (decision states); when set, used instead of positions.
    chunk: states per compiled call, a batch of states (each runs num_candidates x
      num_continuations lanes); the name is the one the stage fingerprints fix, no action chunk.
    value_steps: Adam steps of the action-value guide; value_hidden_dims: its widths.
    value_select: Adam steps chosen on the out-of-fold loss ("last": all value_steps).
    label_margin: the branch labels of the PPGuide-branch methods (stage ``branch_labels``): a
      candidate is SR when its continuation success exceeds its state's mean by more than this,
      FR when it falls short by more, IR otherwise. Read by that stage only.
    num_episodes: episodes of checkpoint ``epoch`` the stage rolls out itself when it is not a
      rollouts checkpoint, the states' source (0: ``rollouts.episodes_per_checkpoint``).
    lanes: 0 runs each batch of ``chunk`` states as one vmapped loop that lasts as long as its
      longest branch; K > 0 runs the batch's branches on K refilled lanes (a finished branch's
      lane takes the next; ``rollout.branch_lanes``), from recorded states (replayed states run
      without). Give it a ``chunk`` whose chunk x num_candidates x num_continuations branches are
      several times K.
  """
  enabled: bool = True
  epoch: int = 450
  num_states: int = 200
  num_candidates: int = 8
  num_continuations: int = 4
  positions: Floats = (0.1, 0.3, 0.5, 0.7, 0.9)
  calls: Ints = settings.added((), as_before=())
  chunk: int = 64
  value_steps: int = 2000
  value_hidden_dims: Ints = (256, 256)
  value_select: str = settings.added("held_out", as_before="last")
  label_margin: float = settings.added(0.25, as_before=0.25)
  num_episodes: int = settings.added(0, as_before=0)
  lanes: int = settings.added(0, as_before=0)

  def __post_init__(self):
    if not self.enabled:
      return
    check = functools.partial(settings.check, owner=self)
    check(self.lanes >= 0, field="lanes", msg=f"must be >= 0 (0: no lane refill), got {self.lanes}")
    settings.check_at_least_one(self, "num_states", "num_candidates", "num_continuations", "chunk", "value_steps")
    check(all(int(q) == q and q >= 0 for q in self.calls), field="calls",
          msg=f"call indices must be integers >= 0, got {tuple(self.calls)}")
    check(0.0 <= self.label_margin < 1.0, field="label_margin", msg=f"must be in [0, 1), got {self.label_margin}")
    check(self.num_episodes >= 0, field="num_episodes", msg=f"must be >= 0, got {self.num_episodes}")
    check(self.value_select in ("held_out", "last"), field="value_select",
          msg=f"must be 'held_out' or 'last', got {self.value_select!r}")
    check(bool(self.positions) and all(0.0 <= q < 1.0 for q in self.positions), field="positions",
          msg=f"relative call positions must lie in [0, 1), got {tuple(self.positions)}")


@dataclasses.dataclass(frozen=True)
class VideosSection:
  """Videos (stage ``videos``, after ``evaluation``); off on the CPU presets.

  Per method of ``methods``, the first ``per_outcome`` successful and failed test episodes on the
  first evaluation checkpoint, re-run and rendered with MuJoCo's renderer (EGL, else OSMesa, or
  MUJOCO_GL's backend) into the report; without a GL backend the report says why none was
  rendered.

  Attributes:
    methods: one compiled episode serves both defaults.
    stride: every stride-th env step (played at fps / stride).
  """
  enabled: bool = True
  methods: tuple[str, ...] = ("DP", "PPGuide")
  per_outcome: int = 1
  fps: float = 20.0
  stride: int = 2
  width: int = 320
  height: int = 240

  def __post_init__(self):
    if not self.enabled:
      return
    settings.check_at_least_one(self, "per_outcome", "stride", "width", "height")
    settings.check(self.fps > 0, self, "fps", f"must be > 0, got {self.fps}")


# Section name -> its dataclass, in the order of the ConfigDict; "optional" sections (an
# ``enabled`` field) that a config.json written before them lacks read as off (``config.migrate``).
SECTIONS: dict[str, type] = {
    "demos": DemosSection, "policy": PolicyConfig, "train": TrainConfig, "rollouts": RolloutsSection,
    "mil": MILConfig, "classifier": ClassifierConfig, "eval": EvalConfig, "branches": BranchesSection,
    "videos": VideosSection,
}
ADDED_SECTIONS = ("branches", "videos")


class FieldNameError(ValueError):
  """A config field that no section has, or a section without one of its fields."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
  """A run's whole config, typed and frozen (``RunConfig.of``); its fields in the ConfigDict's order.

  Attributes:
    task: the registered env (``envs.list_envs()``).
    preset: the preset that built the config (``config.PRESETS``).
    seed: every stage's PRNG stream derives from it (``pipeline.adapters.STREAMS``).
    deterministic: deterministic XLA:GPU kernels (ppguide_jax/runtime.py): same config and seed,
      same numbers on the GPU too. Set False to trade that for the speed of XLA's default GPU
      kernels.
    env: the task env's overrides of its default_config() (e.g. episode_length; free-form:
      each task has its own) as sorted (name, value) pairs, so that the whole config is
      hashable; ``dict(run.env)`` gives them as keyword arguments.
    z_grid: the MIL's z-score relabelling grid: one guide classifier per threshold.
    demos ... videos: the sections (``SECTIONS``).
  """
  task: str
  preset: str = "full"
  seed: int = 0
  deterministic: bool = True
  env: tuple[tuple[str, Any], ...] = ()
  demos: DemosSection = dataclasses.field(default_factory=DemosSection)
  policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
  train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
  rollouts: RolloutsSection = dataclasses.field(default_factory=RolloutsSection)
  mil: MILConfig = dataclasses.field(default_factory=MILConfig)
  z_grid: Floats = (1.5, 1.75, 2.0, 2.25)
  classifier: ClassifierConfig = dataclasses.field(default_factory=ClassifierConfig)
  eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
  branches: BranchesSection = dataclasses.field(default_factory=BranchesSection)
  videos: VideosSection = dataclasses.field(default_factory=VideosSection)

  def __post_init__(self):
    settings.check(len(self.z_grid) > 0, self, "z_grid", "empty grid")
    settings.check(all(0.0 < z < 5.0 for z in self.z_grid), self, "z_grid",
                   f"z thresholds must lie in (0, 5), got {tuple(self.z_grid)}")

  @classmethod
  def defaults(cls, task: str) -> "RunConfig":
    """Every field at its default (the sections of ``SECTIONS``)."""
    return cls(task=task, **{name: kind() for name, kind in SECTIONS.items()})

  @classmethod
  def of(cls, cfg) -> "RunConfig":
    """The typed view of ``cfg`` (a ConfigDict or nested mapping with every field; a config.json read
    back is migrated first, see ``config.config_from_dict``); a RunConfig is returned as it is.

    Raises:
      FieldNameError: a field that is missing or that no section has, named.
      ValueError: "config.<section>.<field>: ..." for a setting out of range.
    """
    if isinstance(cfg, RunConfig):
      return cfg
    _check_names("", set(_TOP) | set(SECTIONS), set(cfg.keys()))
    values = {name: _section(name, kind, cfg[name]) for name, kind in SECTIONS.items()}
    values.update({name: _frozen(cfg[name]) for name in _TOP})
    values["env"] = tuple(sorted((str(k), _frozen(v)) for k, v in dict(cfg["env"]).items()))
    with _named(""):
      return cls(**values)


_TOP = tuple(f.name for f in dataclasses.fields(RunConfig) if f.name not in SECTIONS)


def _check_names(where: str, expected: set[str], got: set[str]) -> None:
  extra, missing = sorted(got - expected), sorted(expected - got)
  if extra:
    raise FieldNameError(f"config{where}: unknown field {extra[0]!r} (known: {sorted(expected)})")
  if missing:
    raise FieldNameError(f"config{where}: no field {missing[0]!r} (a partial config? build it with config.base_config)")


@contextlib.contextmanager
def _named(section: str):
  """Re-raises a section's SettingError as "config.<section>.<field>: ..." (the field the CLI sets)."""
  try:
    yield
  except settings.SettingError as e:
    raise ValueError(f"config.{section + '.' if section else ''}{e.field}: {e}") from e


def _section(name: str, kind: type, values) -> Any:
  names = settings.setting_names(kind)
  _check_names(f".{name}", set(names), set(values.keys()))
  with _named(name):
    return kind(**{f: _frozen(values[f]) for f in names})


def _frozen(value):
  """Sequences as tuples (a JSON list or a ConfigDict tuple alike), scalars as they are."""
  if isinstance(value, (list, tuple)):
    return tuple(_frozen(v) for v in value)
  return value


def section_dict(section: Any) -> ml_collections.ConfigDict:
  """The ConfigDict section of a section instance: its settings in declaration order (a None
  default of an ``optional`` field as a typed placeholder)."""
  d = ml_collections.ConfigDict()
  for f in settings.setting_fields(type(section)):
    value = getattr(section, f.name)
    kind = settings.placeholder_type(f)
    d[f.name] = ml_collections.config_dict.placeholder(kind) if value is None and kind else value
  return d


def config_dict(run: RunConfig) -> ml_collections.ConfigDict:
  """The ConfigDict of a RunConfig: what the CLI overrides, config.json stores and the stage
  fingerprints hash; ``RunConfig.of`` of it gives ``run`` back."""
  c = ml_collections.ConfigDict()
  for f in dataclasses.fields(run):
    value = getattr(run, f.name)
    if f.name in SECTIONS:
      c[f.name] = section_dict(value)
    elif f.name == "env":
      c.env = ml_collections.ConfigDict(dict(value))
    else:
      c[f.name] = value
  return c


def default_section(name: str) -> ml_collections.ConfigDict:
  """The ConfigDict section ``name`` at its defaults."""
  return section_dict(SECTIONS[name]())


def as_before() -> dict[str, Any]:
  """"section.field" -> the value that a config.json without the field means, for every field
  declared with ``settings.added``."""
  return {f"{name}.{field}": value for name, kind in SECTIONS.items()
          for field, value in settings.as_before(kind).items()}
