"""The PPGuide pipeline as resumable stages cached in a work directory.

demos -> policy -> rollouts -> mil -> relabel -> classifiers -> evaluation -> report

Each stage is a function of the config and the outputs of earlier stages, one module each
(``demos.py`` ... ``report.py``); ``workdir.py`` holds the stage table, the fingerprints and the
stage folders, ``run.py`` the runner (a lock, stage checksums, stage times summed over resumes), ``errors.py``
the one-line errors of the command line, ``adapters.py`` the config -> library-object adapters. A
stage works in ``<workdir>/<stage>.partial/`` and, when complete, renames that folder to
``<workdir>/<stage>/`` with a ``stage.json`` holding its fingerprint (a hash of the config fields
it reads and the fingerprints of the stages before it), its wall time and a summary. A rerun skips
every stage whose fingerprint matches; a changed config field re-runs the stages that read it and
those after them. A process killed at any moment loses at most the stage in progress, and less for
the long ones: training resumes from its last orbax save and evaluation from its last finished
chunk of a method's items. ``partial_report`` writes a report from what is finished so far.
"""
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.pipeline.adapters import guide_config, log, make_task_env, mil_config, policy_config, train_config
from ppguide_jax.pipeline.classifiers import guide_params_like, stage_classifiers
from ppguide_jax.pipeline.demos import stage_demos
from ppguide_jax.pipeline.errors import PipelineError, guard
from ppguide_jax.pipeline.evaluation import (call_shape, episode_keys, evaluator_key, make_evaluator,
                                            make_guidance_builder, run_cell, run_items, stage_evaluation)
from ppguide_jax.pipeline.mil import mil_split, stage_mil
from ppguide_jax.pipeline.policy import load_policy_series, stage_policy
from ppguide_jax.pipeline.relabel import stage_relabel
from ppguide_jax.pipeline.report import stage_report
from ppguide_jax.pipeline.rollouts import load_bags, stage_rollouts
from ppguide_jax.pipeline.workdir import (LEGACY_NEUTRAL, STAGE_TABLE, STAGES, Context, Stage, Workdir, fingerprints,
                                          open_workdir, save_config)
from ppguide_jax.pipeline.run import partial_report  # noqa: E402
from ppguide_jax.pipeline.run import run  # after the submodules: `pipeline.run` is the function

__all__ = [
    "Context", "DiffusionPolicy", "LEGACY_NEUTRAL", "PipelineError", "STAGES", "STAGE_TABLE", "Stage", "Workdir", "call_shape", "episode_keys", "evaluator_key",
    "fingerprints", "guard", "guide_config", "guide_params_like", "load_bags", "load_policy_series", "log",
    "make_evaluator", "make_guidance_builder", "make_task_env", "mil_config", "mil_split", "open_workdir", "partial_report", "policy_config", "run",
    "run_cell", "run_items", "save_config", "stage_classifiers", "stage_demos", "stage_evaluation", "stage_mil",
    "stage_policy", "stage_relabel", "stage_report", "stage_rollouts", "train_config",
]
