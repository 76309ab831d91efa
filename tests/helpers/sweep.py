"""How the end-to-end tests start `experiments.sweep`: one command line and one environment (a
compilation cache shared by the test's runs, unbuffered output) for tests/test_pipeline.py and
tests/test_errors.py; the environment without the cheaper-compile flags also serves
tests/test_train.py's training helper."""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def sweep_argv(*args) -> list:
  """The sweep's command line with ``args`` (config, work directory, overrides)."""
  return [sys.executable, "-m", "experiments.sweep", *args]


# The cheaper-compile XLA flags tests/conftest.py gives the test processes (their small programs
# compile more than they run). A sweep runs more than it compiles: on 2 CPU cores the fork's ci
# sweep took 198 s with them and 131 s without, so its process goes without.
FAST_COMPILE_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")


def full_compile_env() -> dict:
  """The environment of a test's process that runs more than it compiles (a sweep, the training
  helper): XLA_FLAGS without the test processes' cheaper-compile flags, unbuffered output."""
  flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if f not in FAST_COMPILE_FLAGS)
  return dict(os.environ, PYTHONUNBUFFERED="1", XLA_FLAGS=flags)


def sweep_env(cache) -> dict:
  """The environment of a test's sweep: ``full_compile_env`` and the shared XLA compilation cache
  folder ``cache``."""
  return dict(full_compile_env(), PPGUIDE_JAX_CACHE=str(cache))
