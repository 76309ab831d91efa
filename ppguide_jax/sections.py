"""Typed, frozen views of a run's config: one dataclass per section, built once per run.

The ConfigDict of ``ppguide_jax.config`` stays what the user edits, what ``config.json`` stores and
what the stage fingerprints hash. ``RunConfig.of(cfg)`` turns a validated one into these frozen
dataclasses (sequences as tuples), which the runner hands to the stages: a stage reads
``run.mil.num_steps`` as before, but it cannot change the config under the next stage, a field
that does not exist is an AttributeError at its first read, and the fields of every section are
listed here with their types. The fields' meanings and defaults are in ``config.py`` beside them
(``_demos()``, ``_policy()``, ...); ``tests/test_config.py`` checks that both list the same fields.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Optional

Floats = tuple[float, ...]
Ints = tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class DemosSection:
  num_episodes: int
  noise_std: float
  fraction: float
  batch_size: int
  hdf5_path: str
  hdf5_obs_keys: tuple[str, ...]
  hdf5_filter_key: str


@dataclasses.dataclass(frozen=True)
class PolicySection:
  obs_horizon: int
  pred_horizon: int
  action_horizon: int
  down_dims: Ints
  diffusion_step_embed_dim: int
  kernel_size: int
  n_groups: int
  num_train_steps: int
  schedule: str
  sampler: str
  num_inference_steps: Optional[int]
  conv_impl: str
  inference_dtype: str


@dataclasses.dataclass(frozen=True)
class TrainSection:
  num_epochs: int
  checkpoint_epochs: Ints
  batch_size: int
  learning_rate: float
  weight_decay: float
  warmup_steps: int
  resume_every: int


@dataclasses.dataclass(frozen=True)
class RolloutsSection:
  epochs: Ints
  episodes_per_checkpoint: int


@dataclasses.dataclass(frozen=True)
class MilSection:
  encoder_dims: Ints
  attention_dim: int
  num_steps: int
  learning_rate: float
  weight_decay: float
  val_fraction: float
  select: str
  skip_calls: int


@dataclasses.dataclass(frozen=True)
class ClassifierSection:
  hidden_dims: Ints
  num_steps: int
  batch_size: int
  learning_rate: float
  imbalance: str
  noise_actions: bool
  mode: str


@dataclasses.dataclass(frozen=True)
class BranchesSection:
  enabled: bool
  epoch: int
  num_states: int
  num_candidates: int
  num_continuations: int
  positions: Floats
  calls: Ints
  chunk: int
  value_steps: int
  value_hidden_dims: Ints
  value_select: str


@dataclasses.dataclass(frozen=True)
class EvalSection:
  epochs: Ints
  methods: tuple[str, ...]
  w_sr_grid: Floats
  w_fr_grid: Floats
  scale_by_sigma: bool
  ss_steps: int
  val_episodes: int
  test_episodes: int
  chunk: int
  z_choices: Floats
  shift_grid: Floats
  sr_fr_ratio: float
  rerank_candidates: int
  lanes: int
  baselines_on_val: bool


@dataclasses.dataclass(frozen=True)
class VideosSection:
  enabled: bool
  methods: tuple[str, ...]
  per_outcome: int
  fps: float
  stride: int
  width: int
  height: int


SECTIONS: dict[str, type] = {
    "demos": DemosSection, "policy": PolicySection, "train": TrainSection, "rollouts": RolloutsSection,
    "mil": MilSection, "classifier": ClassifierSection, "branches": BranchesSection, "eval": EvalSection,
    "videos": VideosSection,
}


@dataclasses.dataclass(frozen=True)
class RunConfig:
  """A run's whole config, typed and frozen (``RunConfig.of``). ``env``: the task env's overrides
  (free-form: each task has its own default_config) as sorted (name, value) pairs, so that the
  whole config is hashable; ``dict(run.env)`` gives them as keyword arguments."""
  task: str
  preset: str
  seed: int
  deterministic: bool
  env: tuple[tuple[str, Any], ...]
  z_grid: Floats
  demos: DemosSection
  policy: PolicySection
  train: TrainSection
  rollouts: RolloutsSection
  mil: MilSection
  classifier: ClassifierSection
  branches: BranchesSection
  eval: EvalSection
  videos: VideosSection

  @classmethod
  def of(cls, cfg) -> "RunConfig":
    """The typed view of ``cfg`` (a ConfigDict or nested mapping with every field; a config.json read
    back is migrated first, see ``config.config_from_dict``); a RunConfig is returned as it is.
    Raises ValueError naming a field that is missing or that no section has."""
    if isinstance(cfg, RunConfig):
      return cfg
    _check_names("", {f.name for f in dataclasses.fields(cls)}, set(cfg.keys()))
    values = {name: _section(name, kind, cfg[name]) for name, kind in SECTIONS.items()}
    values.update({f.name: _frozen(cfg[f.name]) for f in dataclasses.fields(cls) if f.name not in values})
    values["env"] = tuple(sorted((str(k), _frozen(v)) for k, v in dict(cfg["env"]).items()))
    return cls(**values)


def _check_names(where: str, expected: set[str], got: set[str]) -> None:
  extra, missing = sorted(got - expected), sorted(expected - got)
  if extra:
    raise ValueError(f"config{where}: unknown field {extra[0]!r} (known: {sorted(expected)})")
  if missing:
    raise ValueError(f"config{where}: no field {missing[0]!r} (a partial config? build it with config.base_config)")


def _section(name: str, kind: type, values) -> Any:
  fields = {f.name for f in dataclasses.fields(kind)}
  _check_names(f".{name}", fields, set(values.keys()))
  return kind(**{f: _frozen(values[f]) for f in fields})


def _frozen(value):
  """Sequences as tuples (a JSON list or a ConfigDict tuple alike), scalars as they are."""
  if isinstance(value, (list, tuple)):
    return tuple(_frozen(v) for v in value)
  return value
