"""The paper's Table I across tasks and Table II, one resumable command.

  python -m experiments.table --config=configs/table.py --workdir=workdir/table

Runs or resumes each task's sweep (experiments.sweep) in <workdir>/<task>_<preset>/, one after
the other: a finished task is skipped, a failing one is reported and the others go on. Then
writes <workdir>/table.md, table.csv and table.png from what is finished (missing cells listed).
--only=square,transport:II runs only those sweeps (the table still shows every finished one);
--until=classifiers stops each sweep after that stage; --print_sweep=task[:I|II] prints that
sweep's command line, one argument per line, and runs nothing (for scripts that run it themselves).
"""
import os

from absl import flags
from ml_collections import config_flags

from ppguide_jax import table
from ppguide_jax.pipeline import STAGES
from ppguide_jax.pipeline.errors import run_app

_CONFIG = config_flags.DEFINE_config_file("config", None, "Table config, e.g. configs/table.py:ci.", lock_config=False)
_WORKDIR = flags.DEFINE_string("workdir", None, "Folder holding one work directory per task, and the table.")
_ASSEMBLE_ONLY = flags.DEFINE_bool("assemble_only", False, "Only assemble the table from what is finished.")
_ONLY = flags.DEFINE_list("only", [], "Run only these sweeps: task (all its tables) or task:I / task:II.")
_UNTIL = flags.DEFINE_enum("until", None, list(STAGES), "Stop each sweep after this stage.")
_PRINT = flags.DEFINE_string("print_sweep", None, "Print the command line of this sweep (task or task:II) and exit.")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  del argv
  runs = table.plan(_CONFIG.value, _WORKDIR.value)  # every task config checked before any work
  if _PRINT.value:
    run = table.select(runs, [_PRINT.value])[0]  # Table I's when the task is in both
    print("\n".join(table.sweep_command(run, _UNTIL.value)[1:]))
    return
  chosen = table.select(runs, _ONLY.value)
  os.makedirs(_WORKDIR.value, exist_ok=True)
  statuses = [] if _ASSEMBLE_ONLY.value else table.run_tasks(chosen, until=_UNTIL.value)
  out = table.write_table(_WORKDIR.value, runs, statuses)
  print(f"[table] {out['rows']} rows in {os.path.join(_WORKDIR.value, 'table.md')}; "
        f"missing cells: {len(out['missing'])}; failed: {', '.join(out['failed']) or 'none'}")
  if out["failed"]:
    raise SystemExit(1)


if __name__ == "__main__":
  run_app(main)  # one line per error, flag parsing included
