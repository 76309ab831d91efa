"""Episode videos with MuJoCo's renderer, from the qpos of replayed episodes.

Rendering needs an OpenGL backend, which MuJoCo picks once, at ``import mujoco``, from the
``MUJOCO_GL`` variable: ``egl`` on the GPU machines (and wherever Mesa's EGL is installed),
``osmesa`` for Mesa's software renderer (``apt-get install libosmesa6``), ``glfw`` (the default)
only with a display. Set it before anything imports mujoco, e.g. ``MUJOCO_GL=egl python -m ...``.
Without a working backend ``render_videos`` writes nothing and returns the reason
("videos skipped: no OpenGL backend (MUJOCO_GL=...): ..."), for the report to print.

The backend is probed once per process in a child process (a broken GL driver can crash the
process that creates a context; the child takes that risk), then used here.

Files: MP4 through imageio (with its ffmpeg plugin) or matplotlib's ffmpeg writer when either
is available, else an animated GIF through Pillow (matplotlib's own dependency). Writes are
atomic (a temporary file in the same folder, then ``os.replace``).
"""
from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
from typing import Any, Mapping, Optional, Sequence

import mujoco
import numpy as np

# A free camera looking at the table from the front-right, 35 degrees down; the tasks' scenes
# fit in a 0.6 m half-width square around the origin.
DEFAULT_CAMERA = {"lookat": (0.0, 0.0, 0.06), "distance": 0.8, "azimuth": 135.0, "elevation": -35.0}

_PROBE = """
import mujoco
m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><light pos="0 0 1"/><geom type="sphere" size="0.1"/></worldbody></mujoco>')
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 16, 16)
r.update_scene(d)
px = r.render()
r.close()
assert px.shape == (16, 16, 3), px.shape
print("ok")
"""

_STATUS: dict[str, Optional[str]] = {}


@dataclasses.dataclass(frozen=True)
class VideoResult:
  """What ``render_videos`` did.

  Attributes:
    paths: {name: written file}.
    skipped: None when rendering ran, else the reason no video was written.
  """
  paths: dict
  skipped: Optional[str]


def gl_backend() -> str:
  """The MUJOCO_GL value this process's mujoco was imported with ("" = default glfw)."""
  try:
    from mujoco.rendering.classic import gl_context
    return str(getattr(gl_context, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", "")))
  except ImportError:
    return os.environ.get("MUJOCO_GL", "").lower().strip()


NO_GL = "videos skipped: no OpenGL backend"  # how every reason for want of a GL backend begins


def _reason(backend: str, detail: str) -> str:
  detail = " ".join(detail.strip().split())
  if len(detail) > 300:
    detail = "..." + detail[-300:]
  return f"{NO_GL} (MUJOCO_GL={backend or '<unset, glfw>'}): {detail}"


def gl_status(timeout_s: float = 120.0, backend: Optional[str] = None) -> Optional[str]:
  """None when MuJoCo can render with a GL backend, else the skip reason.

  The probe renders one tiny frame in a child process with ``backend`` (default: this process's
  MUJOCO_GL); its result is cached per backend.
  """
  backend = gl_backend() if backend is None else backend
  if backend in _STATUS:
    return _STATUS[backend]
  env = dict(os.environ, MUJOCO_GL=backend)
  try:
    proc = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                          timeout=timeout_s)
    ok = proc.returncode == 0 and proc.stdout.strip().endswith("ok")
    detail = "" if ok else (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
  except subprocess.TimeoutExpired:
    ok, detail = False, f"the probe did not finish in {timeout_s:.0f} s"
  except OSError as e:
    ok, detail = False, f"cannot start the probe: {e}"
  _STATUS[backend] = None if ok else _reason(backend, detail)
  return _STATUS[backend]


def default_backends() -> tuple:
  """The GL backends ``render_videos_isolated`` tries by default: this process's MUJOCO_GL if it
  is set, else "egl" then "osmesa"."""
  return (os.environ["MUJOCO_GL"],) if os.environ.get("MUJOCO_GL") else ("egl", "osmesa")


def usable_backends(backends: Optional[Sequence[str]] = None) -> tuple[tuple, Optional[str]]:
  """The backends of ``backends`` (default ``default_backends()``) that render a tiny frame, each
  probed once in a child process (``gl_status``), and, when none does, the reasons of all.

  Returns:
    (usable backends in the given order, None) or ((), "videos skipped: ... | ...").
  """
  backends = default_backends() if backends is None else tuple(backends)
  usable, reasons = [], []
  for b in backends:
    reason = gl_status(backend=b)
    if reason is None:
      usable.append(b)
    else:
      reasons.append(reason)
  if usable:
    return tuple(usable), None
  return (), " | ".join(reasons) or "videos skipped: no backend to try"


def _model_with(mj_model: mujoco.MjModel, model_fields: Optional[Mapping[str, Any]]) -> mujoco.MjModel:
  if not model_fields:
    return mj_model
  model = copy.deepcopy(mj_model)
  for name, value in model_fields.items():
    getattr(model, name)[...] = np.asarray(value)
  return model


def render_frames(mj_model: mujoco.MjModel, qpos: np.ndarray, *, width: int = 320, height: int = 240,
                  camera: Optional[Mapping[str, Any]] = None,
                  model_fields: Optional[Mapping[str, Any]] = None) -> np.ndarray:
  """Renders one frame per row of ``qpos``.

  Args:
    mj_model: the scene (``env.mj_model`` of a ppguide_jax task).
    qpos: (T, nq) positions, e.g. ``Replay.qpos[i]``.
    width, height: frame size in pixels (at most the model's offscreen buffer, 640 x 480 by
      default).
    camera: free-camera {lookat, distance, azimuth, elevation} (DEFAULT_CAMERA), or
      {"name": camera_name} for a camera of the model.
    model_fields: per-episode model fields (``Replay.model_fields`` of this episode, e.g. a
      randomised fixture's ``body_pos``).

  Returns:
    (T, height, width, 3) uint8 frames.

  Raises:
    Whatever MuJoCo raises without a GL backend (check ``gl_status()`` first).
  """
  qpos = np.asarray(qpos, np.float64)
  if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
    raise ValueError(f"qpos must be (T, nq={mj_model.nq}), got shape {qpos.shape}")
  model = _model_with(mj_model, model_fields)
  data = mujoco.MjData(model)
  cam = mujoco.MjvCamera()
  spec = dict(DEFAULT_CAMERA if camera is None else camera)
  if "name" in spec:
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, spec["name"])
  else:
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = spec.get("lookat", DEFAULT_CAMERA["lookat"])
    cam.distance = spec.get("distance", DEFAULT_CAMERA["distance"])
    cam.azimuth = spec.get("azimuth", DEFAULT_CAMERA["azimuth"])
    cam.elevation = spec.get("elevation", DEFAULT_CAMERA["elevation"])
  renderer = mujoco.Renderer(model, height, width)
  try:
    frames = np.empty((qpos.shape[0], height, width, 3), np.uint8)
    for t, q in enumerate(qpos):
      data.qpos[:] = q
      mujoco.mj_forward(model, data)
      renderer.update_scene(data, camera=cam)
      frames[t] = renderer.render()
  finally:
    renderer.close()
  return frames


def _mp4_writer() -> Optional[str]:
  try:
    import imageio.v2  # noqa: F401  (not a dependency; used when present)
    import imageio_ffmpeg  # noqa: F401
    return "imageio"
  except ImportError:
    pass
  if shutil.which("ffmpeg"):
    return "matplotlib"
  return None


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: float) -> str:
  """Writes (T, H, W, 3) uint8 frames as MP4 when an encoder is available, else as a GIF.

  Args:
    path: the file to write; its suffix is replaced by ``.mp4`` or ``.gif``, whichever is written.
    frames: the frames.
    fps: frames per second.

  Returns:
    The path written.
  """
  frames = np.asarray(frames, np.uint8)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
    raise ValueError(f"frames must be (T >= 1, H, W, 3), got shape {frames.shape}")
  writer = _mp4_writer()
  stem = os.path.splitext(os.fspath(path))[0]
  out = stem + (".mp4" if writer else ".gif")
  from ppguide_jax.checkpoint import atomic_path  # jax and orbax only when a video is written
  with atomic_path(out, suffix=os.path.splitext(out)[1]) as tmp:
    if writer == "imageio":
      import imageio.v2 as imageio
      imageio.mimwrite(tmp, list(frames), fps=fps, macro_block_size=1)
    elif writer == "matplotlib":
      _mp4_matplotlib(tmp, frames, fps)
    else:
      from PIL import Image
      images = [Image.fromarray(f) for f in frames]
      images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                     duration=max(1, int(round(1000.0 / fps))), loop=0)
  return out


def _mp4_matplotlib(path: str, frames: np.ndarray, fps: float) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib import animation
  h, w = frames.shape[1:3]
  fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
  ax = fig.add_axes((0, 0, 1, 1))
  ax.axis("off")
  image = ax.imshow(frames[0])
  writer = animation.FFMpegWriter(fps=fps)
  with writer.saving(fig, path, dpi=100):
    for f in frames:
      image.set_data(f)
      writer.grab_frame()
  plt.close(fig)


def pick_episodes(success: np.ndarray, per_outcome: int = 1) -> dict[str, int]:
  """Names and indices of the first ``per_outcome`` successful and failed episodes.

  Returns:
    e.g. {"success_0": 3, "failure_0": 0}; an outcome that never occurs is left out.
  """
  success = np.asarray(success, bool).reshape(-1)
  picked = {}
  for label, idx in (("success", np.flatnonzero(success)), ("failure", np.flatnonzero(~success))):
    for j, i in enumerate(idx[:per_outcome]):
      picked[f"{label}_{j}"] = int(i)
  return picked


def render_videos(directory: str | os.PathLike, mj_model: mujoco.MjModel, qpos: np.ndarray,
                  episodes: Mapping[str, int], *, fps: float = 20.0, stride: int = 1,
                  lengths: Optional[Sequence[int]] = None,
                  model_fields: Optional[Mapping[str, Any]] = None,
                  width: int = 320, height: int = 240,
                  camera: Optional[Mapping[str, Any]] = None, prefix: str = "") -> VideoResult:
  """Renders chosen episodes to ``<directory>/<prefix><name>.mp4`` (or .gif), if GL allows.

  Args:
    directory: output folder.
    mj_model: the scene (``env.mj_model``).
    qpos: (E, T + 1, nq) positions of the episodes (``Replay.qpos``).
    episodes: {name: episode index}, e.g. ``pick_episodes(success)``.
    fps: playback rate (``1 / env.dt`` plays in real time; 20 for these tasks).
    stride: keep every ``stride``-th frame (the playback rate is divided likewise).
    lengths: optional (E,) steps to show per episode (e.g. ``Replay.length``: stop at success).
    model_fields: ``Replay.model_fields`` (leading axis E), for tasks that randomise fixtures.
    width, height, camera: as in ``render_frames``.
    prefix: file-name prefix (e.g. the method's name).

  Returns:
    VideoResult: the files written, or ``skipped`` with the reason (no GL backend, or the
    renderer failed here) and no files.
  """
  reason = gl_status()
  if reason is not None:
    return VideoResult(paths={}, skipped=reason)
  if stride < 1:
    raise ValueError(f"stride must be >= 1, got {stride}")
  qpos = np.asarray(qpos)
  if qpos.ndim != 3:
    raise ValueError(f"qpos must be (E, T + 1, nq), got shape {qpos.shape}")
  paths = {}
  for name, i in episodes.items():
    steps = qpos.shape[1] if lengths is None else int(lengths[i]) + 1
    fields = None if not model_fields else {k: np.asarray(v)[i] for k, v in model_fields.items()}
    try:
      frames = render_frames(mj_model, qpos[i, :steps:stride], width=width, height=height,
                             camera=camera, model_fields=fields)
    except Exception as e:  # a backend that passed the probe but fails here: report, don't crash
      return VideoResult(paths=paths, skipped=_reason(gl_backend(), f"{type(e).__name__}: {e}"))
    paths[name] = write_video(os.path.join(os.fspath(directory), f"{prefix}{name}"), frames, fps / stride)
  return VideoResult(paths=paths, skipped=None)


def render_videos_isolated(directory: str | os.PathLike, mj_model: mujoco.MjModel, qpos: np.ndarray,
                           episodes: Mapping[str, int], *, backends: Optional[Sequence[str]] = None,
                           fps: float = 20.0, stride: int = 1, lengths: Optional[Sequence[int]] = None,
                           model_fields: Optional[Mapping[str, Any]] = None, width: int = 320,
                           height: int = 240, prefix: str = "", timeout_s: float = 600.0) -> VideoResult:
  """``render_videos`` in a child process per GL backend, for a process whose mujoco is already
  imported with an unknown or unusable MUJOCO_GL (e.g. the sweep, which imports it at start).

  Tries ``backends`` in order (default: this process's MUJOCO_GL if it is set, else "egl" then
  "osmesa") and returns the first that renders; when none does, ``skipped`` gives every
  backend's reason. The child reads the scene (``mj_saveModel``) and the positions from a
  temporary folder; it never touches an accelerator (JAX_PLATFORMS=cpu).
  """
  if backends is None:
    backends = default_backends()
  qpos = np.asarray(qpos)
  if qpos.ndim != 3:
    raise ValueError(f"qpos must be (E, T + 1, nq), got shape {qpos.shape}")
  reasons = []
  with tempfile.TemporaryDirectory() as tmp:
    mujoco.mj_saveModel(mj_model, os.path.join(tmp, "model.mjb"), None)
    arrays = {"qpos": qpos, "lengths": np.asarray(qpos.shape[1] - 1 if lengths is None else lengths).reshape(-1)}
    for k, v in (model_fields or {}).items():
      arrays["field_" + k] = np.asarray(v)
    np.savez(os.path.join(tmp, "episodes.npz"), **arrays)
    spec = {"directory": os.fspath(directory), "episodes": {k: int(v) for k, v in episodes.items()},
            "fps": fps, "stride": stride, "width": width, "height": height, "prefix": prefix,
            "lengths": lengths is not None}
    with open(os.path.join(tmp, "spec.json"), "w") as f:
      json.dump(spec, f)
    for backend in backends:
      env = dict(os.environ, MUJOCO_GL=backend, JAX_PLATFORMS="cpu")
      try:
        proc = subprocess.run([sys.executable, "-m", "ppguide_jax.video", tmp], env=env, capture_output=True,
                              text=True, timeout=timeout_s)
      except subprocess.TimeoutExpired:
        reasons.append(_reason(backend, f"rendering did not finish in {timeout_s:.0f} s"))
        continue
      lines = proc.stdout.strip().splitlines()
      if proc.returncode != 0 or not lines:
        detail = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1]
        reasons.append(_reason(backend, detail))
        continue
      try:
        out = json.loads(lines[-1])
      except ValueError:
        reasons.append(_reason(backend, f"unreadable answer from the renderer: {lines[-1][:200]}"))
        continue
      if out["skipped"] is None:
        return VideoResult(paths=out["paths"], skipped=None)
      reasons.append(out["skipped"])
  return VideoResult(paths={}, skipped=" | ".join(reasons) or "videos skipped: no backend to try")


def _render_child(folder: str) -> None:
  """The child of ``render_videos_isolated``: prints the VideoResult as one JSON line."""
  with open(os.path.join(folder, "spec.json")) as f:
    spec = json.load(f)
  model = mujoco.MjModel.from_binary_path(os.path.join(folder, "model.mjb"))
  with np.load(os.path.join(folder, "episodes.npz")) as z:
    arrays = {k: z[k] for k in z.files}
  fields = {k[len("field_"):]: v for k, v in arrays.items() if k.startswith("field_")}
  result = render_videos(spec["directory"], model, arrays["qpos"], spec["episodes"], fps=spec["fps"],
                         stride=spec["stride"], lengths=arrays["lengths"] if spec["lengths"] else None,
                         model_fields=fields or None, width=spec["width"], height=spec["height"],
                         prefix=spec["prefix"])
  print(json.dumps({"paths": result.paths, "skipped": result.skipped}))


if __name__ == "__main__":
  _render_child(sys.argv[1])
