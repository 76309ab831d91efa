"""Robomimic-format HDF5: layout, export -> import round trip (same windows), named errors."""
import json
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from ppguide_jax import make_env
from ppguide_jax.data import robomimic as rm
from ppguide_jax.data.demos import Demos
from ppguide_jax.data.replay import Replay
from ppguide_jax.diffusion.windows import make_windows
from ppguide_jax.sections import RunConfig

SQUARE_KEYS = ["eef_pos", "eef_yaw_cs", "fingers", "nut_pos", "nut_quat", "handle_rel", "nut_to_peg"]


class Flat(Env):
  """Any brax Env without named observation slices."""
  observation_size = 3
  action_size = 2
  backend = "toy"

  def reset(self, rng):
    return State(pipeline_state=None, obs=jax.random.normal(rng, (3,)), reward=jnp.zeros(()),
                 done=jnp.zeros(()), metrics={"success": jnp.zeros(())}, info={})

  def step(self, state, action):
    return state


@pytest.fixture(scope="module")
def square():
  return make_env("square")


def _demos(n, h, obs_dim, act_dim, lengths, success, seed=0):
  rng = np.random.default_rng(seed)
  return Demos(obs=jnp.asarray(rng.normal(size=(n, h, obs_dim)).astype(np.float32)),
               actions=jnp.asarray(rng.uniform(-1, 1, (n, h, act_dim)).astype(np.float32)),
               length=jnp.asarray(lengths, jnp.int32), success=jnp.asarray(success))


def _windows(d):
  return make_windows(d.obs, d.actions, d.length, 2, 8, 4)


def test_square_layout_names_every_obs_slice(square):
  layout = rm.obs_layout(square)
  assert list(layout) == SQUARE_KEYS
  assert layout["eef_pos"] == (0, 3) and layout["nut_quat"] == (10, 14)
  assert layout["nut_to_peg"][1] == square.observation_size
  assert rm.obs_layout(Flat()) == {"flat": (0, 3)}


def test_round_trip_gives_the_same_windows(square, tmp_path):
  demos = _demos(5, 20, square.observation_size, square.action_size, [20, 7, 1, 13, 20],
                 [False, True, True, True, False])
  states = np.random.default_rng(1).normal(size=(5, 20, 30))
  path = tmp_path / "sub" / "demos.hdf5"
  rm.export_demos(path, demos, square, states=states, splits={"train": [0, 1, 3], "valid": [2, 4]})
  back = rm.load_robomimic(path, SQUARE_KEYS, action_size=square.action_size)
  w0, w1 = _windows(demos), _windows(back)
  np.testing.assert_array_equal(w0.obs, w1.obs)
  np.testing.assert_array_equal(w0.actions, w1.actions)
  np.testing.assert_array_equal(back.length, demos.length)
  np.testing.assert_array_equal(back.success, demos.success)
  assert back.obs.dtype == jnp.float32 and back.obs.shape == (5, 20, square.observation_size)
  # Default keys: the order the file was written with; a filter key reads one split.
  np.testing.assert_array_equal(rm.load_robomimic(path).obs, back.obs)
  valid = rm.load_robomimic(path, filter_key="valid")
  np.testing.assert_array_equal(valid.length, [1, 20])
  # Another key order permutes the columns.
  swapped = rm.load_robomimic(path, ["nut_pos", "eef_pos"])
  np.testing.assert_array_equal(swapped.obs[..., :3], back.obs[..., 7:10])
  assert sorted(os.listdir(path.parent)) == ["demos.hdf5"]  # no temporary file left


def test_file_layout(square, tmp_path):
  demos = _demos(3, 10, square.observation_size, square.action_size, [10, 4, 6], [False, True, True])
  states = np.arange(3 * 10 * 2, dtype=np.float64).reshape(3, 10, 2)
  path = tmp_path / "demos.hdf5"
  rm.export_demos(path, demos, square, states=states, splits={"train": [0, 2], "valid": [1]})
  obs = np.asarray(demos.obs)
  with h5py.File(path, "r") as f:
    data = f["data"]
    assert sorted(data.keys()) == ["demo_0", "demo_1", "demo_2"]
    assert data.attrs["total"] == 20
    args = json.loads(data.attrs["env_args"])
    assert args["env_name"] == "square" and args["type"] == rm.ENV_TYPE
    assert args["env_kwargs"]["episode_length"] == square.episode_length
    d1 = data["demo_1"]
    assert d1.attrs["num_samples"] == 4 and bool(d1.attrs["success"])
    np.testing.assert_array_equal(d1["obs/nut_pos"][()], obs[1, :4, 7:10])
    np.testing.assert_array_equal(d1["next_obs/eef_pos"][()], obs[1, 1:5, 0:3])  # obs[4] follows step 3
    np.testing.assert_array_equal(d1["rewards"][()], [0, 0, 0, 1])
    np.testing.assert_array_equal(d1["dones"][()], [0, 0, 0, 1])
    np.testing.assert_array_equal(d1["states"][()], states[1, :4])
    assert d1["actions"].shape == (4, 5) and d1["obs/eef_yaw_cs"].shape == (4, 2)
    d0 = data["demo_0"]  # never succeeded: whole episode, no reward, last next_obs repeats
    assert d0.attrs["num_samples"] == 10 and not bool(d0.attrs["success"])
    np.testing.assert_array_equal(d0["rewards"][()], np.zeros(10))
    np.testing.assert_array_equal(d0["next_obs/eef_pos"][()][-1], obs[0, 9, 0:3])
    assert [n.decode() for n in f["mask/train"][()]] == ["demo_0", "demo_2"]
    assert [n.decode() for n in f["mask/valid"][()]] == ["demo_1"]
  assert rm.read_env_args(path)["env_name"] == "square"
  rebuilt = rm.make_env_from_file(path)
  assert rebuilt.config.to_dict() == square.config.to_dict()


def test_flat_env_and_foreign_files(tmp_path):
  demos = _demos(2, 6, 3, 2, [6, 3], [True, True])
  path = tmp_path / "flat.hdf5"
  rm.export_demos(path, demos, Flat(), splits=rm.train_valid_split(2, 0.5, jax.random.key(0)))
  back = rm.load_robomimic(path, ["flat"], action_size=2)
  np.testing.assert_array_equal(_windows(back).obs, _windows(demos).obs)
  # A robomimic file written by others: 1-D obs keys, no success attribute, rewards decide.
  other = tmp_path / "other.hdf5"
  with h5py.File(other, "w") as f:
    for i, (n, won) in enumerate([(5, True), (3, False)]):
      g = f.create_group(f"data/demo_{i * 10}")  # numeric order: demo_0, demo_10
      g.create_dataset("obs/object", data=np.arange(n * 2, dtype=np.float64).reshape(n, 2))
      g.create_dataset("obs/gripper", data=np.ones(n))
      g.create_dataset("actions", data=np.zeros((n, 7)))
      g.create_dataset("rewards", data=np.eye(n)[-1] * won)
      g.attrs["num_samples"] = n
  d = rm.load_robomimic(other, ["gripper", "object"], action_size=7)
  assert d.obs.shape == (2, 5, 3)
  np.testing.assert_array_equal(d.length, [5, 3])
  np.testing.assert_array_equal(d.success, [True, False])
  np.testing.assert_array_equal(d.obs[1, 3:], np.repeat(d.obs[1, 2:3], 2, axis=0))  # edge padding
  with pytest.raises(rm.RobomimicFormatError, match="obs_keys"):
    rm.load_robomimic(other)  # not ours: the caller must name the keys


def test_export_rollouts_from_a_replay(tmp_path):
  rng = np.random.default_rng(0)
  success = np.zeros((2, 7), bool)
  success[0, 3:] = True  # succeeded after 3 actions
  rep = Replay(obs=jnp.asarray(rng.normal(size=(2, 7, 3)), jnp.float32),
               actions=jnp.asarray(rng.uniform(-1, 1, (2, 6, 2)), jnp.float32), success=jnp.asarray(success),
               qpos=jnp.asarray(rng.normal(size=(2, 7, 4))), qvel=jnp.asarray(rng.normal(size=(2, 7, 3))),
               model_fields={})
  path = tmp_path / "rollouts.hdf5"
  rm.export_rollouts(path, rep, Flat())
  with h5py.File(path, "r") as f:
    assert f["data/demo_0"].attrs["num_samples"] == 3 and f["data/demo_1"].attrs["num_samples"] == 6
    np.testing.assert_array_equal(f["data/demo_1/next_obs/flat"][()][-1], np.asarray(rep.obs[1, 6]))
    np.testing.assert_allclose(f["data/demo_0/states"][()],
                               np.concatenate([rep.qpos[0, :3], rep.qvel[0, :3]], axis=-1))
  back = rm.load_robomimic(path, ["flat"], action_size=2)
  np.testing.assert_array_equal(back.length, [3, 6])
  np.testing.assert_array_equal(back.success, [True, False])
  np.testing.assert_array_equal(_windows(back).actions, _windows(rep.to_demos()).actions)


def test_named_errors(square, tmp_path):
  demos = _demos(2, 8, square.observation_size, square.action_size, [8, 5], [False, True])
  good = tmp_path / "good.hdf5"
  rm.export_demos(good, demos, square)
  with pytest.raises(FileNotFoundError, match="missing.hdf5"):
    rm.load_robomimic(tmp_path / "missing.hdf5", SQUARE_KEYS)
  text = tmp_path / "text.hdf5"
  text.write_text("not an hdf5 file")
  with pytest.raises(rm.RobomimicFormatError, match="text.hdf5.*not a readable HDF5"):
    rm.load_robomimic(text, SQUARE_KEYS)
  truncated = tmp_path / "truncated.hdf5"
  truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
  with pytest.raises(rm.RobomimicFormatError, match="truncated.hdf5"):
    rm.load_robomimic(truncated, SQUARE_KEYS)
  with pytest.raises(rm.RobomimicFormatError, match=r"good.hdf5.*'data/demo_0/obs/robot0_eef_pos'.*available"):
    rm.load_robomimic(good, ["eef_pos", "robot0_eef_pos"])
  with pytest.raises(rm.RobomimicFormatError, match=r"good.hdf5.*'data/demo_0/actions' has action size 5, the env's is 7"):
    rm.load_robomimic(good, SQUARE_KEYS, action_size=7)
  with pytest.raises(rm.RobomimicFormatError, match="mask/train"):
    rm.load_robomimic(good, SQUARE_KEYS, filter_key="train")
  empty = tmp_path / "empty.hdf5"
  with h5py.File(empty, "w") as f:
    f.create_group("other")
  with pytest.raises(rm.RobomimicFormatError, match="empty.hdf5: missing group 'data'"):
    rm.load_robomimic(empty, SQUARE_KEYS)
  short = tmp_path / "short.hdf5"
  with h5py.File(short, "w") as f:
    f.create_dataset("data/demo_0/actions", data=np.zeros((4, 5)))
    f.create_dataset("data/demo_0/obs/a", data=np.zeros((3, 2)))
  with pytest.raises(rm.RobomimicFormatError, match="'data/demo_0/obs/a' has 3 rows"):
    rm.load_robomimic(short, ["a"])
  assert issubclass(rm.RobomimicFormatError, ValueError)


def test_export_checks_and_atomicity(square, tmp_path):
  demos = _demos(2, 8, square.observation_size, square.action_size, [8, 5], [False, True])
  path = tmp_path / "demos.hdf5"
  rm.export_demos(path, demos, square)
  before = path.read_bytes()
  with pytest.raises(ValueError, match="split 'valid'"):
    rm.export_demos(path, demos, square, splits={"valid": [0, 2]})
  with pytest.raises(ValueError, match="act_dim 2 != the env's action_size 5"):
    rm.export_demos(path, _demos(2, 8, square.observation_size, 2, [8, 5], [False, True]), square)
  with pytest.raises(ValueError, match="length must lie in"):
    rm.export_demos(path, demos.replace(length=jnp.array([0, 5])), square)
  assert path.read_bytes() == before  # a failed export leaves the old file untouched
  assert sorted(os.listdir(tmp_path)) == ["demos.hdf5"]


def test_demos_stage_trains_on_an_hdf5_file(square, tmp_path):
  """config.demos.hdf5_path: the demos stage reads the file (the subset of its successful demos
  that the seed picks) instead of running the expert; bad keys, sizes and paths are named."""
  from ppguide_jax.config import base_config, validate_config
  from ppguide_jax.pipeline.demos import stage_demos
  from ppguide_jax.data.demos import load_demos
  demos = _demos(6, 20, square.observation_size, square.action_size, [20, 7, 3, 13, 20, 9],
                 [True, True, False, True, True, True], seed=3)
  path = tmp_path / "demos.hdf5"
  rm.export_demos(path, demos, square)
  cfg = base_config("square", "ci")
  cfg.demos.hdf5_path = str(path)
  cfg.demos.fraction = 1.0
  validate_config(cfg)
  out = tmp_path / "stage"
  out.mkdir()
  summary = stage_demos(RunConfig.of(cfg), square, str(out))
  assert summary["source"] == str(path) and len(summary["source_sha256"]) == 64
  assert summary["num_successful"] == 5 and summary["num_train_demos"] == 5
  train = load_demos(str(out / "train.npz"))
  back = rm.load_robomimic(path)
  ok = np.flatnonzero(np.asarray(back.success))
  got = sorted(map(tuple, np.asarray(train.obs)[:, 0, :2].round(5).tolist()))
  want = sorted(map(tuple, np.asarray(back.obs)[ok, 0, :2].round(5).tolist()))
  assert got == want
  # Keys that do not make the env's observation: named, with the sizes.
  cfg.demos.hdf5_obs_keys = ("eef_pos", "fingers")
  with pytest.raises(rm.RobomimicFormatError, match="have 5 values per step.*hdf5_obs_keys"):
    stage_demos(RunConfig.of(cfg), square, str(out))
  cfg.demos.hdf5_path = str(tmp_path / "missing.hdf5")
  with pytest.raises(ValueError, match="demos.hdf5_path.*no such file"):
    validate_config(cfg)
  cfg.demos.hdf5_path = ""
  with pytest.raises(ValueError, match="demos.hdf5_obs_keys"):
    validate_config(cfg)
