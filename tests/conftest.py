"""Test order for the two CI workers.

pytest-xdist's `loadfile` hands whole files to workers in collection order (with
`--no-loadscope-reorder`; by default it would start with the files that have the most tests).
The pipeline file runs the whole sweep and takes about half of the suite's time, so it goes first
and the other worker takes the rest; started last, it alone would decide the wall time.
"""
import os

# Longest files first (durations on the 2-core CI kind); the others keep their order.
FIRST = ("test_pipeline.py", "test_errors.py", "test_branch.py", "test_rollout.py", "test_lanes.py")


def pytest_collection_modifyitems(session, config, items):
  def rank(item):
    name = os.path.basename(str(item.path))
    return FIRST.index(name) if name in FIRST else len(FIRST)
  items.sort(key=rank)  # stable: the order within a file is kept
