"""The paper's Table I on all eight tasks and Table II on square and transport.

  python -m experiments.table --config=configs/table.py --workdir=workdir/table

get_config("full") (default): Table I at each task's `full` preset, Table II at `hetero`;
get_config("ci"): Table I on square and stack_d1 at the `ci` preset (the CPU test), no Table II.

Every task of a table runs the table's methods (`evaluate.TABLE_METHODS`: the paper's five and
PPGuide's random-direction control at the cell PPGuide chose) with the branches stage off: the
decision-state branches cost about 8 minutes per task on an H100 and no cell of the tables reads
them. `common_overrides` (Table I) and `hetero_overrides` (Table II) are these settings as
`--config.<field>=<value>` flags, applied to every task of their table before its own;
`overrides` maps a task to flags of its own (also in its fingerprint), e.g.
{"transport": ("--config.eval.test_episodes=500",)}.
"""
import ml_collections

from ppguide_jax.evaluate.methods import TABLE_METHODS

ALL_TASKS = ("stack_d1", "stack_three_d1", "coffee_d2", "coffee_prep_d1", "kitchen_d1", "mug_cleanup_d1",
             "square", "transport")
# Table II reports DP and PPGuide (the paper's two rows) and the control at PPGuide's cell.
HETERO_METHODS = ("DP", "PPGuide", "PPGuide-random-matched")


def _flags(methods) -> tuple[str, ...]:
  return (f"--config.eval.methods={tuple(methods)}", "--config.branches.enabled=False")


def get_config(arg: str = "full"):
  arg = arg or "full"
  if arg not in ("full", "ci"):
    raise ValueError(f"unknown table preset {arg!r}; expected 'full' or 'ci'")
  c = ml_collections.ConfigDict()
  c.preset = arg
  c.hetero_preset = "hetero"
  c.common_overrides = _flags(TABLE_METHODS)
  c.hetero_overrides = _flags(HETERO_METHODS)
  if arg == "full":
    # Square first: it is the one task whose sweep has run end to end.
    c.tasks = ("square",) + tuple(t for t in ALL_TASKS if t != "square")
    c.hetero_tasks = ("square", "transport")
  else:
    c.tasks = ("square", "stack_d1")
    c.hetero_tasks = ()
  c.overrides = ml_collections.ConfigDict()
  return c
