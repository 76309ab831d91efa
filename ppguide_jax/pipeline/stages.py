"""The stage table: every stage of the pipeline in run order, what it reads and how it runs.

A new stage is one entry of ``STAGE_TABLE`` and its module. The work directory, fingerprints and
stage folders are in ``workdir.py``; the runner in ``run.py``.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable


from ppguide_jax.evaluate.methods import METHODS
from ppguide_jax.sections import RunConfig
from ppguide_jax.pipeline import (artifacts, branch_labels, branches, classifiers, demos, evaluation, mil, policy, relabel, report,
                                  rollouts, truth, videos)


@dataclasses.dataclass(frozen=True)
class Context:
  """What a stage function gets besides its output folder: ``cfg`` is the run's typed, frozen config
  (``sections.RunConfig``, built once by the runner from the validated ConfigDict)."""
  cfg: RunConfig
  env: Any
  policy: Any                       # DiffusionPolicy
  root: str                         # the work directory
  dirs: dict[str, str]              # finished stage -> its folder (every stage read is in it)
  timings: dict[str, float]         # finished stage -> wall seconds
  # Methods the evaluation runs first, in this order (then the rest of eval.methods in theirs): a
  # schedule for a run cut short, not a config field (a method's numbers do not depend on it).
  eval_order: tuple[str, ...] = ()
  # The stages this process ran (not those it found finished): a finished stage that reads one of
  # them may be stale (see Stage.stale).
  ran: set[str] = dataclasses.field(default_factory=set)


@dataclasses.dataclass(frozen=True)
class Stage:
  """One pipeline stage.

  name: its folder name. fields: the config fields it reads ("a" a field or section, "a.b" a
  field of section a, "a.-b,c" section a without fields b and c). reads: the stages whose
  folders it reads, a tuple or ``cfg -> tuple`` (the optional stages among them count in its
  fingerprint only when enabled and read). fn: ``fn(ctx, out) -> summary dict``, writing into
  the folder ``out``. enabled: None for a stage that always runs (the legacy chain), else
  ``cfg -> bool``. about, rerun_if_changed, stale: see below. The callables read the config by
  attribute only: the runner hands them the typed RunConfig, the fingerprints (``workdir.py``) the
  ConfigDict they hash, which may hold fields a RunConfig does not know yet.
  """
  name: str
  fields: tuple[str, ...]
  reads: tuple[str, ...] | Callable[[RunConfig], tuple[str, ...]]
  fn: Callable[[Context, str], dict]
  enabled: Callable[[RunConfig], bool] | None = None
  # (cfg, env) -> what the stage does and its size, printed when it starts.
  about: Callable[[RunConfig, Any], str] | None = None
  # A finished stage whose files no longer match their checksums re-runs; False for a stage too
  # costly to redo unasked (the policy's training): the run stops and says what to delete.
  rerun_if_changed: bool = True
  # True for a stage whose files are independent results that it skips when present (the
  # evaluation's per-method files): a changed file is deleted and only it is redone.
  redo_changed_only: bool = False
  # (ctx, its folder, its stage.json record) -> why a finished stage whose files check out must run again
  # (logged), or None to take it as it is. For stages whose output depends on more than their
  # fingerprint: the videos a missing OpenGL backend skipped, the report after a stage it reads ran.
  stale: Callable[[Context, str, dict], str | None] | None = None

  def reads_for(self, cfg) -> tuple[str, ...]:
    return tuple(self.reads(cfg) if callable(self.reads) else self.reads)

  def runs_for(self, cfg) -> bool:
    return self.enabled is None or bool(self.enabled(cfg))


# How the policy samples (DDPM/DDIM, step count, compute dtype) does not change its training, so
# a DDIM sweep reuses the trained checkpoints and re-runs from the rollouts on.
_INFERENCE_FIELDS = ("sampler", "num_inference_steps", "inference_dtype")
# The mil section's fields that only the relabel stage reads (not the MIL's training).
_RELABEL_FIELDS = ("relabel_rule", "reachable_fraction")

def _branches_enabled(cfg) -> bool:
  return bool(cfg.branches.enabled)


def _videos_enabled(cfg) -> bool:
  return bool(cfg.videos.enabled)


def _uses_guide(cfg, guide: str) -> bool:
  """Whether one of the evaluated methods guides with ``guide`` ("value", "truth", "branch")."""
  return any(METHODS[m].guide == guide for m in cfg.eval.methods if m in METHODS)


def _uses_value(cfg) -> bool:
  return _uses_guide(cfg, "value")


def _branches_stale(ctx: Context, folder: str, rec: dict) -> str | None:
  """Branches run before the rollouts recorded their states (a replayed prefix) are run again from
  the recorded states, which the rollouts' own hook makes sure exist."""
  if os.path.exists(os.path.join(folder, "diagnostics.json")) and \
     artifacts.load_diagnostics(folder).get("state_source") == "recorded":
    return None
  return "its states were replayed, not the rollouts' recorded ones"


def _uses_truth(cfg) -> bool:
  return _uses_guide(cfg, "truth")


def _uses_branch_labels(cfg) -> bool:
  return _uses_guide(cfg, "branch")


def _evaluation_reads(cfg) -> tuple[str, ...]:
  return (("policy", "classifiers") + (("branches",) if _uses_value(cfg) else ())
          + (("truth",) if _uses_truth(cfg) else ()) + (("branch_labels",) if _uses_branch_labels(cfg) else ()))


def _evaluation_stale(ctx: Context, folder: str, rec: dict) -> str | None:
  """The Value-* methods' files were made with the action-value guide of branches that ran again
  (the branch-label guide's stage then runs again too, and reruns the evaluation itself)."""
  return "the branches (its action-value guide) ran again" if _uses_value(ctx.cfg) and "branches" in ctx.ran else None


def _report_reads(cfg) -> tuple[str, ...]:
  return (("rollouts", "mil", "relabel", "evaluation") + (("branches",) if _branches_enabled(cfg) else ())
          + (("videos",) if _videos_enabled(cfg) else ()))


def _report_stale(ctx: Context, folder: str, rec: dict) -> str | None:
  """A finished report is rewritten when a stage it summarises ran in this process (re-run because
  its files changed, or the videos once a GL backend renders)."""
  ran = [s for s in _report_reads(ctx.cfg) if s in ctx.ran]
  return f"{', '.join(ran)} ran again since the report was written" if ran else None


# The stages in run order. A new stage is one entry here (and its module).
STAGE_TABLE: tuple[Stage, ...] = (
    Stage("demos", ("task", "env", "seed", "demos"), (),
          lambda c, out: demos.stage_demos(c.cfg, c.env, out), about=demos.about),
    Stage("policy", ("policy.-" + ",".join(_INFERENCE_FIELDS), "train"), ("demos",),
          lambda c, out: policy.stage_policy(c.cfg, c.policy, c.dirs["demos"], out), about=policy.about,
          rerun_if_changed=False),
    Stage("rollouts", ("rollouts",) + tuple("policy." + f for f in _INFERENCE_FIELDS), ("policy",),
          lambda c, out: rollouts.stage_rollouts(c.cfg, c.env, c.policy, c.dirs["policy"], out),
          about=rollouts.about, stale=lambda c, folder, rec: rollouts.stale(c.cfg, c.env, c.policy, folder)),
    Stage("mil", ("mil.-" + ",".join(_RELABEL_FIELDS),), ("rollouts",),
          lambda c, out: mil.stage_mil(c.cfg, c.dirs["rollouts"], out), about=mil.about),
    Stage("relabel", ("z_grid",) + tuple("mil." + f for f in _RELABEL_FIELDS), ("rollouts", "mil"),
          lambda c, out: relabel.stage_relabel(c.cfg, c.dirs["rollouts"], c.dirs["mil"], out), about=relabel.about),
    Stage("classifiers", ("classifier",), ("rollouts", "relabel"),
          lambda c, out: classifiers.stage_classifiers(c.cfg, c.policy, c.dirs["rollouts"], c.dirs["relabel"], out),
          about=classifiers.about),
    Stage("branches", ("branches.-label_margin",), ("rollouts", "policy", "mil", "relabel", "classifiers"),
          lambda c, out: branches.stage_branches(c.cfg, c.env, c.policy, c.dirs["rollouts"], c.dirs["policy"],
                                                 c.dirs["mil"], c.dirs["relabel"], c.dirs["classifiers"], out),
          enabled=_branches_enabled, stale=_branches_stale),
    # The fork's ground-truth guide, only for the PPGuide-truth methods (an optional stage: the other
    # stages' fingerprints are unchanged).
    Stage("truth", ("classifier",), ("policy", "rollouts"),
          lambda c, out: truth.stage_truth(c.cfg, c.env, c.policy, c.dirs["policy"], c.dirs["rollouts"], out),
          enabled=_uses_truth, about=truth.about),
    # The paper's classifier on labels from the branch outcomes, only for the PPGuide-branch methods.
    Stage("branch_labels", ("classifier", "branches.label_margin"), ("policy", "branches"),
          lambda c, out: branch_labels.stage_branch_labels(c.cfg, c.policy, c.dirs["branches"], out),
          enabled=_uses_branch_labels, about=branch_labels.about),
    Stage("evaluation", ("eval",), _evaluation_reads,
          lambda c, out: evaluation.stage_evaluation(c.cfg, c.env, c.policy, c.dirs["policy"],
                                                     c.dirs["classifiers"], out, c.dirs.get("branches"),
                                                     order=c.eval_order, truth_dir=c.dirs.get("truth"),
                                                     branch_labels_dir=c.dirs.get("branch_labels")),
          about=evaluation.about, redo_changed_only=True, stale=_evaluation_stale),
    Stage("videos", ("videos",), lambda cfg: ("policy", "classifiers", "evaluation")
          + (("branches",) if _uses_value(cfg) else ()) + (("truth",) if _uses_truth(cfg) else ())
          + (("branch_labels",) if _uses_branch_labels(cfg) else ()),
          lambda c, out: videos.stage_videos(c.cfg, c.env, c.policy, c.dirs["policy"], c.dirs["classifiers"],
                                             c.dirs["evaluation"], out, c.dirs.get("branches"),
                                             truth_dir=c.dirs.get("truth"),
                                             branch_labels_dir=c.dirs.get("branch_labels")),
          enabled=_videos_enabled, about=videos.about, stale=lambda c, folder, rec: videos.stale(folder, rec)),
    Stage("report", (), _report_reads,
          lambda c, out: report.stage_report(c.cfg, c.root, c.dirs, c.timings, out), about=report.about,
          stale=_report_stale),
)
STAGES = tuple(s.name for s in STAGE_TABLE)
STAGE_BY_NAME = {s.name: s for s in STAGE_TABLE}
_STAGE_FIELDS = {s.name: s.fields for s in STAGE_TABLE}


def _check_order(table: tuple[Stage, ...]) -> None:
  seen = set()
  for s in table:
    early = [] if callable(s.reads) else [r for r in s.reads if r not in seen]
    assert not early, f"stage {s.name} reads {early}, which do not run before it"
    seen.add(s.name)


_check_order(STAGE_TABLE)
