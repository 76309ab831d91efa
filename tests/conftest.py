"""Test order for the two CI workers, and a summary of the slow tests left out.

pytest-xdist's `loadfile` hands whole files to workers in collection order (with
`--no-loadscope-reorder`; by default it would start with the files that have the most tests).
The pipeline file runs the whole sweep and takes about half of the suite's time, so it goes first
and the other worker takes the rest; started last, it alone would decide the wall time.
"""
import os
import shutil
import tempfile

# Compile-time settings of the test processes. Most of the suite's time on 2 CPU cores is XLA
# compiling small programs that then run for milliseconds, many of them the same program built
# again by another test. So: XLA's CPU backend without its costly LLVM passes (slower code, faster
# compiles: -18% on test_rollout.py + test_branch.py; the sweeps the tests start and the training
# tests' runs (tests/helpers/train_toy.py), which train and evaluate more than they compile, go
# without: tests/helpers/sweep.py; the sharding test's processes keep them), and one persistent
# compilation cache for the run, shared by both workers (another -23% there), in a
# fresh temporary folder so that no earlier run's entries are used (the tests' sweeps keep their
# own, PPGUIDE_JAX_CACHE). Neither changes what a test checks. To opt out, put your own
# --xla_backend_optimization_level=... in XLA_FLAGS, or set JAX_COMPILATION_CACHE_DIR.
from helpers.sweep import FAST_COMPILE_FLAGS  # noqa: E402  (the sweeps the tests start drop them)

_FAST_COMPILE = " ".join(FAST_COMPILE_FLAGS)
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()
_OWN_CACHE = None  # the folder this process made (the controller's), removed when the run ends
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # inherited by the workers it starts
  _OWN_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="ppguide_jax_test_cache_")
  os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

# Longest files first (durations on the 2-core CI kind); the others keep their order.
FIRST = ("test_pipeline.py", "test_envs.py", "test_errors.py", "test_branch.py", "test_rollout.py", "test_lanes.py", "test_fork.py")


def pytest_collection_modifyitems(session, config, items):
  def rank(item):
    name = os.path.basename(str(item.path))
    return FIRST.index(name) if name in FIRST else len(FIRST)
  items.sort(key=rank)  # stable: the order within a file is kept


def pytest_deselected(items):
  """Keeps the names of the deselected slow tests (xdist's controller hears node ids as strings)."""
  for item in items:
    if isinstance(item, str) or item.get_closest_marker("slow"):
      config = _CONFIG[0] if _CONFIG else None
      if config is not None:
        config._slow_deselected = getattr(config, "_slow_deselected", set()) | {getattr(item, "nodeid", item)}


_CONFIG = []


def pytest_configure(config):
  _CONFIG[:] = [config]


def pytest_unconfigure(config):
  if _OWN_CACHE is not None:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def pytest_sessionfinish(session, exitstatus):
  config = session.config
  if hasattr(config, "workeroutput"):  # an xdist worker: hand the names to the controller
    config.workeroutput["slow_deselected"] = sorted(getattr(config, "_slow_deselected", ()))


def pytest_testnodedown(node, error):
  """xdist's controller: the names its workers deselected."""
  names = getattr(node, "workeroutput", {}).get("slow_deselected", [])
  node.config._slow_deselected = getattr(node.config, "_slow_deselected", set()) | set(names)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
  """Names the slow tests the default `-m 'not slow'` left out, and the command that runs them."""
  names = sorted(getattr(config, "_slow_deselected", ()))
  if "not slow" not in (config.getoption("markexpr") or "") or config.getoption("keyword") or not names:
    return
  terminalreporter.write_sep("-", f"{len(names)} slow tests deselected (run them with: python -m pytest -m slow)")
  for name in names:
    terminalreporter.write_line(f"  {name}")
