"""The main job: the PPGuide pipeline for one task, resumable, into a work directory.

  python -m experiments.sweep --config=configs/square.py:smoke --workdir=workdir/square_smoke

An error prints one line naming the problem and the fix (the traceback with --traceback or
--verbosity=1); Ctrl-C exits with status 130, and rerunning the same command resumes.
"""
from absl import flags, logging
from ml_collections import config_flags

from ppguide_jax import pipeline
from ppguide_jax import runtime
from ppguide_jax.pipeline.errors import run_app

_CONFIG = config_flags.DEFINE_config_file("config", None, "Task config file, e.g. configs/square.py:smoke.",
                                          lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Folder for the stages' outputs (resumable).")
_UNTIL = flags.DEFINE_enum("until", None, list(pipeline.STAGES),
                           "Stop after this stage (e.g. classifiers, for experiments.probe_guidance).")
_PARTIAL = flags.DEFINE_bool("partial_report", False,
                             "Run nothing: write <workdir>/report_partial/ from the finished stages and the "
                             "methods the evaluation has finished so far (a sweep cut short).")
_EVAL_ORDER = flags.DEFINE_list("eval_order", [],
                                "Methods of eval.methods the evaluation runs first, in this order (e.g. the "
                                "cheap ones before a time limit); changes no number and no fingerprint.")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too (as --verbosity=1 does).")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  del argv
  # orbax logs every checkpoint operation at INFO; progress bars and stage summaries say enough.
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  if _CONFIG.value.deterministic:
    runtime.request_deterministic_gpu()  # before the first JAX computation
  if _PARTIAL.value:
    pipeline.partial_report(_CONFIG.value, _WORKDIR.value)
    return
  pipeline.run(_CONFIG.value, _WORKDIR.value, until=_UNTIL.value, eval_order=tuple(_EVAL_ORDER.value))


if __name__ == "__main__":
  run_app(main)  # one line per error, flag parsing included
