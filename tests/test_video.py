"""Episode videos: a GL backend renders a tiny episode to a file; without one, the skip reason.

MuJoCo fixes its GL backend at import, so both paths run in child processes with their own
MUJOCO_GL: "disable" (no backend anywhere) and egl / osmesa (whichever renders on this machine;
skipped, with the reason, where none does).
"""
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from PIL import Image

from ppguide_jax import video

_RENDER = textwrap.dedent("""
    import json, sys
    import numpy as np
    from ppguide_jax import make_env, video
    env = make_env("square")
    # A tiny episode: the gripper descends and closes over 6 steps (qpos, no physics needed).
    qpos = np.repeat(env.mj_model.qpos0[None, None], 7, axis=1)
    qpos[0, :, 2] = np.linspace(0.15, 0.04, 7)
    qpos[0, :, 4:6] = np.linspace(0.045, 0.0, 7)[:, None]
    status = video.gl_status()
    result = video.render_videos(sys.argv[1], env.mj_model, qpos, {"success_0": 0, "failure_0": 0},
                                 fps=20.0, stride=2, lengths=[6], width=96, height=72)
    frames = None
    if result.skipped is None:
      frames = video.render_frames(env.mj_model, qpos[0, [0, 6]], width=96, height=72)
      frames = [float(frames[0].mean()), float(np.abs(frames[0].astype(int) - frames[1]).mean())]
    print(json.dumps({"status": status, "skipped": result.skipped, "paths": result.paths,
                      "backend": video.gl_backend(), "frames": frames}))
""")


def _run(tmp_path, backend):
  env = dict(os.environ, MUJOCO_GL=backend, JAX_PLATFORMS="cpu")
  env.pop("DISPLAY", None)
  env.pop("PYOPENGL_PLATFORM", None)
  proc = subprocess.run([sys.executable, "-c", _RENDER, str(tmp_path / backend)], env=env,
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return json.loads(proc.stdout.strip().splitlines()[-1])


def test_without_a_backend_the_reason_is_returned(tmp_path):
  out = _run(tmp_path, "disable")
  assert out["backend"] == "disable"
  assert out["skipped"].startswith("videos skipped: no OpenGL backend (MUJOCO_GL=disable): ")
  assert out["status"] == out["skipped"] and out["paths"] == {}
  assert not (tmp_path / "disable").exists()


def test_with_a_backend_an_episode_is_rendered(tmp_path):
  reasons = []
  for backend in ("egl", "osmesa"):
    out = _run(tmp_path, backend)
    if out["skipped"] is not None:
      reasons.append(out["skipped"])
      continue
    assert sorted(out["paths"]) == ["failure_0", "success_0"]
    path = out["paths"]["success_0"]
    assert os.path.dirname(path) == str(tmp_path / backend) and os.path.getsize(path) > 0
    if path.endswith(".gif"):
      with Image.open(path) as gif:
        assert gif.n_frames == 4  # steps 0..6, every 2nd frame
        assert gif.size == (96, 72)
    mean, change = out["frames"]
    assert 5 < mean < 250 and change > 0.1  # a lit scene, and the gripper moved
    return
  pytest.skip("no GL backend renders here: " + " | ".join(reasons))


def test_write_video_and_pick_episodes(tmp_path):
  frames = np.zeros((3, 8, 10, 3), np.uint8)
  frames[1] = 128
  frames[2] = 255
  path = video.write_video(tmp_path / "clip.mp4", frames, fps=10)
  assert os.path.exists(path) and os.path.splitext(path)[1] in (".mp4", ".gif")
  if path.endswith(".gif"):
    with Image.open(path) as gif:
      assert gif.n_frames == 3 and gif.size == (10, 8)
  assert sorted(os.listdir(tmp_path)) == [os.path.basename(path)]
  with pytest.raises(ValueError, match="frames must be"):
    video.write_video(tmp_path / "bad", frames[..., 0], fps=10)
  assert video.pick_episodes([False, True, True, False]) == {"success_0": 1, "failure_0": 0}
  assert video.pick_episodes([True, True], per_outcome=2) == {"success_0": 0, "success_1": 1}


def test_status_in_this_process_is_a_reason_or_none():
  status = video.gl_status()
  assert status is None or status.startswith("videos skipped: no OpenGL backend (MUJOCO_GL=")
  assert video.gl_status() is status  # cached per backend


def test_usable_backends_lists_the_ones_that_render_or_every_reason():
  usable, reason = video.usable_backends(("disable", "no-such-backend"))
  assert usable == () and reason.count("videos skipped: no OpenGL backend (MUJOCO_GL=") == 2
  assert "MUJOCO_GL=disable" in reason and "MUJOCO_GL=no-such-backend" in reason
  usable, reason = video.usable_backends(("disable",) + video.default_backends())
  assert (reason is None) == bool(usable) and "disable" not in usable


def test_model_fields_move_fixtures_in_a_copy():
  from ppguide_jax import make_env
  env = make_env("coffee_d2")
  body_pos = np.array(env.mj_model.body_pos)
  body_pos[-1] += 0.1
  model = video._model_with(env.mj_model, {"body_pos": body_pos})
  np.testing.assert_allclose(model.body_pos, body_pos)
  assert not np.allclose(env.mj_model.body_pos, body_pos)  # the env's model is untouched
  assert video._model_with(env.mj_model, {}) is env.mj_model
