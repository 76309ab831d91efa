"""The paper's Table I on all eight tasks and Table II on square and transport.

  python -m experiments.table --config=configs/table.py --workdir=workdir/table

get_config("full") (default): Table I at each task's `full` preset, Table II at `hetero`;
get_config("ci"): Table I on square and stack_d1 at the `ci` preset (the CPU test), no Table II.
`overrides` maps a task to `--config.<field>=<value>` flags for its sweep (also in its
fingerprint), e.g. {"transport": ("--config.eval.test_episodes=500",)}.
"""
import ml_collections

ALL_TASKS = ("stack_d1", "stack_three_d1", "coffee_d2", "coffee_prep_d1", "kitchen_d1", "mug_cleanup_d1",
             "square", "transport")


def get_config(arg: str = "full"):
  arg = arg or "full"
  if arg not in ("full", "ci"):
    raise ValueError(f"unknown table preset {arg!r}; expected 'full' or 'ci'")
  c = ml_collections.ConfigDict()
  c.preset = arg
  c.hetero_preset = "hetero"
  if arg == "full":
    # Square first: it is the one task whose sweep has run end to end.
    c.tasks = ("square",) + tuple(t for t in ALL_TASKS if t != "square")
    c.hetero_tasks = ("square", "transport")
  else:
    c.tasks = ("square", "stack_d1")
    c.hetero_tasks = ()
  c.overrides = ml_collections.ConfigDict()
  return c
