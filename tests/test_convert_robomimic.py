"""robomimic HDF5 -> episode store, on tiny files written with h5py (skipped without h5py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

h5py = pytest.importorskip("h5py")

from equibot.cli import main  # noqa: E402
from equibot.data.convert import ConversionError, convert_robomimic_hdf5  # noqa: E402
from equibot.data.convert.robomimic_hdf5 import PANDA_HAND_TO_SITE  # noqa: E402
from equibot.data.store import EpisodeStore  # noqa: E402
from equibot.envs.robomimic import ROBOMIMIC_ACTION_LAYOUT, ROBOMIMIC_STATE_LAYOUT  # noqa: E402

T, H, W = 3, 24, 32
K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])
# camera 2 m above the origin looking straight down (OpenCV axes: x right, y down, z forward)
POSE = np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 2.0], [0, 0, 0, 1]])
CAN_PIXEL = (5, 10)  # the can: one pixel at depth 1.1 m -> world (-0.066, 0.077, 0.9)
CAN_WORLD = np.array([(10 - 16) / 100 * 1.1, -(5 - 12) / 100 * 1.1, 0.9])
ROT_SITE = Rotation.from_euler("xyz", [2.9, 0.2, -0.4]).as_matrix()


def env_args(env_name="PickPlaceCan", **controller):
    cfg = {"type": "OSC_POSE", "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5], **controller}
    return json.dumps({"env_name": env_name, "type": 1, "env_kwargs": {"control_freq": 20, "controller_configs": cfg}})


def write_file(path, depth=True, normalised=False, site_quat=False, args=None):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = args or env_args()
        for k in range(2):
            g = data.create_group(f"demo_{k}")
            obs = g.create_group("obs")
            obs["robot0_eef_pos"] = np.tile([0.1 * k, 0.2, 1.0], (T, 1))
            q_site = Rotation.from_matrix(ROT_SITE).as_quat()  # (x, y, z, w) like robosuite
            obs["robot0_eef_quat"] = np.tile(Rotation.from_matrix(ROT_SITE @ PANDA_HAND_TO_SITE.T).as_quat(), (T, 1))
            if site_quat:
                obs["robot0_eef_quat_site"] = np.tile(q_site, (T, 1))
            obs["robot0_gripper_qpos"] = np.array([[0.04, -0.04], [0.02, -0.02], [0.0, 0.0]])
            g["actions"] = np.tile([0.5, 0, 0, 0, 0, 0.2, 1.0 - 2 * k], (T, 1))
            if depth:
                d = np.full((T, H, W, 1), 1.2)  # the table top, z = 0.8
                seg = np.zeros((T, H, W, 1), np.int32)
                d[:, CAN_PIXEL[0], CAN_PIXEL[1]] = 1.1
                seg[:, CAN_PIXEL[0], CAN_PIXEL[1]] = 3
                d[:, 15:20, 20:30] = 1.15  # the bin's rim, z = 0.85
                seg[:, 15:20, 20:30] = 7
                d[:, 20:22, 20:30] = 1.3  # a bin leg below the table top, dropped
                seg[:, 20:22, 20:30] = 7
                obs["agentview_depth"] = 0.95 + d / 100 if normalised else d
                obs["agentview_segmentation_instance"] = seg
                g.attrs["camera_info"] = json.dumps({"agentview": {"intrinsics": K.tolist(), "extrinsics": POSE.tolist()}})


@pytest.mark.parametrize("site_quat", [False, True])
def test_mapping(tmp_path, site_quat):
    src, out = tmp_path / "can.hdf5", tmp_path / "can.zarr"
    write_file(src, site_quat=site_quat)
    # the can's group by one id, the bin's by a list of ids (as the geoms of a body)
    info = convert_robomimic_hdf5(src, out, segment_ids=[3, [6, 7]], progress=False)
    assert info["task"] == "can" and info["episodes"] == 2 and info["frames"] == 2 * T
    store = EpisodeStore.open(out)
    assert store.state_layout == ROBOMIMIC_STATE_LAYOUT and store.action_layout == ROBOMIMIC_ACTION_LAYOUT
    ep = store.episode(1)
    s = ep["state"]
    np.testing.assert_allclose(s[:, 0:3], [[0.1, 0.2, 1.0]] * T, atol=1e-6)
    np.testing.assert_allclose(s[:, 3:6], np.tile(ROT_SITE[:, 0], (T, 1)), atol=1e-6)  # grip-site x axis
    np.testing.assert_allclose(s[:, 6:9], np.tile(ROT_SITE[:, 2], (T, 1)), atol=1e-6)  # grip-site z axis
    np.testing.assert_allclose(s[:, 9:12], [[0, 0, -1]] * T)
    np.testing.assert_allclose(s[:, 12], [1.0, 0.5, 0.0])
    # 0.5 of 0.05 m per 1/20 s step = 0.5 m/s; 0.2 of 0.5 rad per step = 2 rad/s; -1 opens
    np.testing.assert_allclose(ep["action"], [[0.0, 0.5, 0, 0, 0, 0, 2.0]] * T, atol=1e-6)
    assert (store.episode(0)["action"][:, 0] == 1.0).all()
    pc = ep["pc"]
    assert pc.shape == (T, 256, 3)
    np.testing.assert_allclose(pc[:, :128], np.broadcast_to(CAN_WORLD, (T, 128, 3)), atol=1e-6)  # the can's group
    np.testing.assert_allclose(pc[:, 128:, 2], 0.85, atol=1e-6)  # the bin rim; its leg below the table is dropped


def test_refusals(tmp_path, capsys):
    src = tmp_path / "low_dim.hdf5"
    write_file(src, depth=False)
    with pytest.raises(ConversionError, match="dataset_states_to_obs.py"):
        convert_robomimic_hdf5(src, tmp_path / "a.zarr", segment_ids=[3], progress=False)
    write_file(tmp_path / "norm.hdf5", normalised=True)
    with pytest.raises(ConversionError, match="get_real_depth_map"):
        convert_robomimic_hdf5(tmp_path / "norm.hdf5", tmp_path / "b.zarr", segment_ids=[3], progress=False)
    write_file(tmp_path / "ok.hdf5")
    with pytest.raises(ConversionError, match="--segment-ids"):
        convert_robomimic_hdf5(tmp_path / "ok.hdf5", tmp_path / "c.zarr", progress=False)
    with pytest.raises(ConversionError, match="task 'can', not 'square'"):
        convert_robomimic_hdf5(tmp_path / "ok.hdf5", tmp_path / "d.zarr", task="square", segment_ids=[3], progress=False)
    write_file(tmp_path / "lift.hdf5", args=env_args("Lift"))
    with pytest.raises(ConversionError, match="'Lift'"):
        convert_robomimic_hdf5(tmp_path / "lift.hdf5", tmp_path / "e.zarr", progress=False)
    write_file(tmp_path / "abs.hdf5", args=env_args(input_type="absolute"))
    with pytest.raises(ConversionError, match="OSC_POSE delta"):
        convert_robomimic_hdf5(tmp_path / "abs.hdf5", tmp_path / "f.zarr", segment_ids=[3], progress=False)
    assert not any((tmp_path / f"{c}.zarr").exists() for c in "abcdef")
    # the command line: the message, no traceback
    with pytest.raises(SystemExit) as e:
        main(["data", "convert", str(src), str(tmp_path / "g.zarr"), "--from", "robomimic-hdf5", "--segment-ids", "3", "--quiet"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no depth images" in err and "Traceback" not in err
    main(["data", "convert", str(tmp_path / "ok.hdf5"), str(tmp_path / "g.zarr"), "--from", "robomimic-hdf5",
          "--segment-ids", "3", "6-7", "--quiet", "--max-episodes", "1"])
    assert EpisodeStore.open(tmp_path / "g.zarr").num_episodes == 1
