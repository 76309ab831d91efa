"""The paper's Table I across tasks and Table II, one resumable command.

  python -m experiments.table --config=configs/table.py --workdir=workdir/table

Runs or resumes each task's sweep (experiments.sweep) in <workdir>/<task>_<preset>/, one after
the other: a finished task is skipped, a failing one is reported and the others go on. Then
writes <workdir>/table.md and table.csv from what is finished (missing cells listed).
"""
import os

from absl import flags
from ml_collections import config_flags

from ppguide_jax import table
from ppguide_jax.pipeline.errors import run_app

_CONFIG = config_flags.DEFINE_config_file("config", None, "Table config, e.g. configs/table.py:ci.", lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", None, "Folder holding one work directory per task, and the table.")
_ASSEMBLE_ONLY = flags.DEFINE_bool("assemble_only", False, "Only assemble the table from what is finished.")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  del argv
  runs = table.plan(_CONFIG.value, _WORKDIR.value)  # every task config checked before any work
  os.makedirs(_WORKDIR.value, exist_ok=True)
  statuses = [] if _ASSEMBLE_ONLY.value else table.run_tasks(runs)
  out = table.write_table(_WORKDIR.value, runs, statuses)
  print(f"[table] {out['rows']} rows in {os.path.join(_WORKDIR.value, 'table.md')}; "
        f"missing cells: {len(out['missing'])}; failed: {', '.join(out['failed']) or 'none'}")
  if out["failed"]:
    raise SystemExit(1)


if __name__ == "__main__":
  run_app(main)  # one line per error, flag parsing included
