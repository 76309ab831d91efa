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
