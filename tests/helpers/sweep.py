"""How the end-to-end tests start `experiments.sweep`: one command line and one environment (a
compilation cache shared by the test's runs, unbuffered output) for tests/test_pipeline.py and
tests/test_errors.py."""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def sweep_argv(*args) -> list:
  """The sweep's command line with ``args`` (config, work directory, overrides)."""
  return [sys.executable, "-m", "experiments.sweep", *args]


def sweep_env(cache) -> dict:
  """The environment of a test's sweep: the shared XLA compilation cache folder ``cache``."""
  return dict(os.environ, PPGUIDE_JAX_CACHE=str(cache), PYTHONUNBUFFERED="1")
