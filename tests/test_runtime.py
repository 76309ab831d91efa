import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = """
import importlib.util, os
from ppguide_jax import pipeline, runtime
spec = importlib.util.spec_from_file_location("cfg", os.path.join({root!r}, "configs", "square.py"))
mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
cfg = mod.get_config("ci")
# Loading the package and a config must not start JAX's backends, or the flag would come too late.
assert not runtime.backends_started()
assert cfg.deterministic and runtime.request_deterministic_gpu()
assert runtime.DETERMINISTIC_FLAG in os.environ["XLA_FLAGS"]
assert os.environ["XLA_FLAGS"].startswith("--xla_force_host_platform_device_count=1")
import jax
jax.numpy.zeros(1).block_until_ready()
assert runtime.backends_started()
print("ok")
"""


def test_deterministic_flag_is_requested_before_jax_starts():
  env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", JAX_PLATFORMS="cpu")
  out = subprocess.run([sys.executable, "-c", SCRIPT.format(root=ROOT)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
  assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_too_late_request_warns_and_returns_false():
  script = ("import os, jax; jax.numpy.zeros(1).block_until_ready(); from ppguide_jax import runtime; "
            "os.environ.pop('XLA_FLAGS', None); print(runtime.request_deterministic_gpu())")
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert out.returncode == 0 and out.stdout.strip().endswith("False"), out.stderr[-3000:]
  assert "GPU results may vary" in out.stderr


def test_compile_totals_count_a_new_program_once():
  """A jitted function compiles once for a shape (one program, some seconds), not again when it is
  called again, and once more for a new shape."""
  import jax
  import jax.numpy as jnp
  from ppguide_jax import runtime
  runtime.track_compiles()
  runtime.track_compiles()  # idempotent: one listener, events counted once
  f = jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.125)
  x3, x5 = jax.block_until_ready((jnp.ones((3,)), jnp.ones((5,))))  # their own programs, before
  before = runtime.compile_totals()
  f(x3).block_until_ready()
  first = runtime.compile_since(before)
  f(x3).block_until_ready()
  again = runtime.compile_since(before)
  f(x5).block_until_ready()
  other = runtime.compile_since(before)
  assert first["compiles"] == 1 and first["compile_s"] > 0 and first["trace_s"] > 0
  assert again["compiles"] == 1 and other["compiles"] == 2
  assert " s compiling (1 programs, " in runtime.describe_compiles(first)
