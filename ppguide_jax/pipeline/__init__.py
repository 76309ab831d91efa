"""The PPGuide pipeline as resumable stages cached in a work directory.

demos -> policy -> rollouts -> mil -> relabel -> classifiers [-> branches] -> evaluation [-> videos] -> report

Each stage is a function of the config and the outputs of earlier stages, one module each
(``demos.py`` ... ``report.py``), side by side; ``stages.py`` holds the stage table,
``artifacts.py`` the loaders of each stage's outputs, ``adapters.py`` the config -> library-object
adapters and the named PRNG streams (``stage_key``), ``batches.py`` the batched, resumable runner
of evaluation items, ``workdir.py`` the fingerprints, stage folders and lock, ``run.py`` the
runner, ``errors.py`` the one-line errors of the command line. ``api.py`` is what experiments and
benchmarks use instead of those internal modules (open a finished work directory, load its
outputs, build a method's evaluator, run cells resumably). A stage works in
``<workdir>/<stage>.partial/`` and, when complete, renames that folder to ``<workdir>/<stage>/``
with a ``stage.json`` holding its fingerprint (a hash of the config fields it reads and the
fingerprints of the stages before it), its wall time and a summary. A rerun skips every stage
whose fingerprint matches; a changed config field re-runs the stages that read it and those after
them. A process killed at any moment loses at most the stage in progress, and less for the long
ones: training resumes from its last orbax save, the branches from their last finished chunk of
states and the evaluation from its last finished chunk of a method's items. The stages read the
config as ``sections.RunConfig`` (typed, frozen), built once by the runner. ``partial_report`` writes a report from what is finished so far.
"""
from ppguide_jax.pipeline.errors import PipelineError
from ppguide_jax.pipeline.stages import STAGES
from ppguide_jax.pipeline.run import partial_report  # noqa: E402
from ppguide_jax.pipeline.run import run  # after the submodules: `pipeline.run` is the function

__all__ = ["PipelineError", "STAGES", "partial_report", "run"]
