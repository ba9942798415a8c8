"""Human demonstration videos -> training data (equibot.human_demos).

One short synthetic recording (Cloth Folding, 6 control steps = 19 frames at 15 Hz, about 10 s to
film) is shared by the module; the alignment, gripper and malformed-recording tests use small
hand-made inputs.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from equibot.geometry import random_rotation
from equibot.human_demos import (
    AlignmentConfig,
    FrameSizeError,
    GripperConfig,
    HandKeypointsError,
    InvalidDepthError,
    MaskError,
    MetadataError,
    MissingFramesError,
    ProcessConfig,
    Recording,
    TimestampError,
    eef_frame,
    gripper_command,
    gripper_opening,
    process_recording,
    process_recordings,
    robust_similarity,
    umeyama,
    write_recording,
)
from equibot.human_demos.hand_to_eef import hand_keypoints_from_eef
from equibot.human_demos.perception import DepthSegmenter, PrecomputedKeypoints, PrecomputedMasks
from equibot.human_demos.pipeline import align_hands, object_pixels
from equibot.human_demos.recording import Intrinsics
from equibot.human_demos.resample import velocities
from equibot.layouts import eef_state_layout, eef_velocity_action_layout

STATE, ACTION = eef_state_layout(2), eef_velocity_action_layout(2)


def _rot_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    c = (np.einsum("...ij,...ij->...", Ra, Rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


# ---------------------------------------------------------------------------------- alignment
def test_umeyama_is_exact_on_clean_pairs():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10, 3))
    R, t, s = random_rotation(rng), rng.normal(size=3), 1.7
    Rf, tf, sf = umeyama(x, s * x @ R.T + t)
    assert np.allclose(Rf, R, atol=1e-10) and np.allclose(tf, t, atol=1e-10) and abs(sf - s) < 1e-10


def test_alignment_recovers_similarity_from_noisy_keypoints_with_outliers():
    """21 hand keypoints, 2 mm noise, 5 of 21 pairs replaced by occluder / off-hand depth (3-10 cm
    away): over 30 random transforms, rotation within 3°, translation within 6 mm, scale within 3 %,
    and at least 90 % of the outliers rejected."""
    rng = np.random.default_rng(1)
    base = hand_keypoints_from_eef(np.zeros(3), np.eye(3), 0.6)
    rejected, total = 0, 0
    for trial in range(30):
        R, t, s = random_rotation(rng), rng.normal(0, 0.5, 3), rng.uniform(0.5, 2.0)
        cam = base @ random_rotation(rng).T + np.array([0, 0, 0.8])  # the hand somewhere in front of the camera
        src = ((cam - t) @ R) / s  # detector frame: cam = s R src + t
        dst = cam + rng.normal(0, 0.002, cam.shape)
        bad = rng.choice(21, 5, replace=False)
        off = rng.normal(size=(5, 3))
        dst[bad] += off / np.linalg.norm(off, axis=1, keepdims=True) * rng.uniform(0.03, 0.10, (5, 1))
        fit = robust_similarity(src, dst, AlignmentConfig(seed=trial))
        assert fit.ok
        assert _rot_angle_deg(fit.rotation, R) < 3.0
        assert np.linalg.norm(fit.apply(src) - cam, axis=1).mean() < 0.006
        assert abs(fit.scale / s - 1) < 0.03
        rejected += int((~fit.inliers[bad]).sum())
        total += 5
    assert rejected / total >= 0.9


def test_alignment_flags_a_fit_with_no_structure():
    rng = np.random.default_rng(2)
    fit = robust_similarity(rng.normal(size=(21, 3)), rng.normal(size=(21, 3)))
    assert not fit.ok
    fit = robust_similarity(np.full((21, 3), np.nan), np.zeros((21, 3)))
    assert not fit.ok and fit.rms == float("inf")


def test_rigid_alignment_keeps_unit_scale():
    rng = np.random.default_rng(3)
    x = hand_keypoints_from_eef(np.zeros(3), np.eye(3), 0.5)
    R, t = random_rotation(rng), rng.normal(size=3)
    fit = robust_similarity(x, x @ R.T + t, AlignmentConfig(with_scale=False))
    assert fit.scale == 1.0 and _rot_angle_deg(fit.rotation, R) < 1e-6


# ---------------------------------------------------------------------------------- hand -> eef
def test_eef_frame_and_opening_invert_the_hand_model():
    rng = np.random.default_rng(4)
    for _ in range(10):
        R, p, o = random_rotation(rng), rng.normal(size=3), rng.uniform()
        kp = hand_keypoints_from_eef(p, R, o)
        pos, rot = eef_frame(kp)
        assert np.allclose(pos, p, atol=1e-12) and np.allclose(rot, R, atol=1e-9)
        assert abs(gripper_opening(kp) - o) < 1e-9


def test_gripper_command_has_hysteresis():
    cfg = GripperConfig(close_below=0.3, open_above=0.5)
    opening = np.array([1.0, 0.6, 0.35, 0.29, 0.32, 0.45, 0.28, 0.49, 0.51, 0.45, 0.31, 0.2])
    assert gripper_command(opening, cfg).tolist() == [0, 0, 0, 1, 1, 1, 1, 1, 0, 0, 0, 1]
    # noise around one threshold does not chatter
    noisy = 0.3 + 0.04 * np.sin(np.arange(40))
    assert np.abs(np.diff(gripper_command(noisy, cfg))).sum() == 1


def test_velocities_of_a_constant_twist():
    from scipy.spatial.transform import Rotation

    hz, v, w = 5.0, np.array([0.1, -0.2, 0.05]), np.array([0.0, 0.3, -0.4])
    k = np.arange(6)
    pos = (k[:, None] * v / hz)[:, None]
    rot = Rotation.from_rotvec(k[:, None] * w / hz).as_matrix()[:, None]
    lin, ang = velocities(pos, rot, hz)
    assert np.allclose(lin[:-1, 0], v) and np.allclose(ang[:-1, 0], w) and not lin[-1].any()


# ---------------------------------------------------------------------------------- synthetic recording
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    from equibot.human_demos.synthetic import synthesize_recording

    out = tmp_path_factory.mktemp("human") / "fold_seed0000"
    info = synthesize_recording(out, seed=0, horizon=6)
    truth = dict(np.load(out / "synthetic_truth.npz"))
    return out, truth, info


def test_synthetic_recording_is_valid_and_hand_only(synthetic):
    path, truth, info = synthetic
    rec = Recording.open(path)
    rec.validate()
    assert rec.num_frames == info["frames"] == 19 and np.allclose(np.diff(rec.timestamps), 1 / 15, atol=1e-6)
    assert rec.hands["keypoints_3d"].shape == (19, 2, 21, 3)
    # the hand is in the depth images, and it is never an object pixel of the masks
    assert truth["hand_mask"].sum(axis=(1, 2)).min() > 200
    for i in range(rec.num_frames):
        assert not (rec.mask(i)[truth["hand_mask"][i]] > 0).any()
    # the detector frame is not the camera frame (the alignment has work to do)
    assert np.median(truth["detector_scale"]) != pytest.approx(1.0, abs=0.05)


def _recovery(ep, truth):
    sf = ep.source_frame
    st = ep.state.reshape(len(sf), 2, 13)
    pos_err = np.linalg.norm(st[..., :3] - truth["eef_pos"][sf], axis=-1)
    x, z = st[..., 3:6], st[..., 6:9]
    R = np.stack([x, np.cross(z, x), z], axis=-1)
    ang = _rot_angle_deg(R, truth["eef_rot"][sf])
    act = ep.action.reshape(len(sf), 2, 7)
    true_cmd = truth["command"][np.minimum(sf + 1, len(truth["command"]) - 1)]  # the command executed after step k
    agree = float(((act[..., 0] >= 0.5) == (true_cmd >= 0.5)).mean())
    open_err = np.abs(st[..., 12] - truth["opening"][sf])
    return float(np.sqrt((pos_err**2).mean())), float(np.median(ang)), float(ang.max()), agree, float(open_err.mean())


def test_pipeline_recovers_the_true_gripper_trajectory(synthetic):
    """Measured on this recording (seed 0): position RMS 11 mm, orientation median 5° / max 12°,
    gripper command agreement 100 %, opening error 0.03. Asserted with margins."""
    path, truth, _ = synthetic
    ep = process_recording(path, STATE, ACTION, 256, 5.0, PrecomputedMasks())
    pos_rms, ang_med, ang_max, agree, open_err = _recovery(ep, truth)
    print(f"pos RMS {pos_rms * 1000:.1f} mm, orientation median {ang_med:.1f}° max {ang_max:.1f}°, "
          f"gripper agreement {agree:.2f}, opening error {open_err:.3f}; report {ep.report}")
    assert pos_rms < 0.02
    assert ang_med < 10.0 and ang_max < 25.0
    assert agree >= 0.9
    assert open_err < 0.1
    r = ep.report
    assert r["frames"] == 19 and r["steps"] == len(ep.state) == 7
    assert r["frames_fit_ok"] + r["frames_flagged"] == 19 and r["frames_interpolated"] > 0  # the dropped detections
    assert r["residual_rms_median"] < 0.01
    assert len(r["residual_mm_per_frame"]) == 19 and len(r["flagged_frames"]) == r["frames_flagged"]
    assert all(not ok or res < 10.0 for row_r, row_ok in zip(r["residual_mm_per_frame"], r["fit_ok_per_frame"])
               for res, ok in zip(row_r, row_ok))
    # gravity from the extrinsics, unit rotation columns
    st = ep.state.reshape(7, 2, 13)
    assert np.allclose(st[..., 9:12], [0, 0, -1], atol=1e-6)
    assert np.allclose(np.linalg.norm(st[..., 3:6], axis=-1), 1, atol=1e-5)
    assert np.allclose((st[..., 3:6] * st[..., 6:9]).sum(-1), 0, atol=1e-5)


def test_without_alignment_the_hand_does_not_line_up(synthetic):
    """The paper's finding: the detector's keypoints used as they are land far from the true hand."""
    path, truth, _ = synthetic
    rec = Recording.open(path)
    k3 = rec.hands["keypoints_3d"]
    raw = rec.camera_to_world(k3)
    err = np.nanmedian(np.linalg.norm(raw - truth["keypoints_world"], axis=-1))
    al = align_hands(rec, PrecomputedKeypoints())
    err_aligned = np.nanmedian(np.linalg.norm(al["keypoints"] - truth["keypoints_world"], axis=-1))
    assert err > 0.1 and err_aligned < 0.012


def test_episode_alignment_mode_and_drop_policy(synthetic):
    path, truth, _ = synthetic
    cfg = ProcessConfig(alignment=AlignmentConfig(mode="episode", max_rms=1.0, inlier_threshold=0.05, occluder_margin=0.05), bad_frames="drop")
    ep = process_recording(path, STATE, ACTION, 128, 5.0, PrecomputedMasks(), config=cfg)
    assert ep.state.shape[1] == STATE.size and ep.report["frames_interpolated"] == 0
    # one transform cannot follow the detector's per-frame jitter: worse than per frame
    per_frame = process_recording(path, STATE, ACTION, 128, 5.0, PrecomputedMasks())
    assert ep.report["residual_rms_median"] > per_frame.report["residual_rms_median"]


@pytest.mark.parametrize("segmenter", [PrecomputedMasks(), DepthSegmenter()], ids=["masks", "depth"])
def test_the_hands_fingers_are_not_in_the_object_cloud(synthetic, segmenter):
    """No pixel of the rendered hand reaches the cloud, with the segmentation buffer's masks and
    with the depth segmenter (which sees the hand: the aligned hand's points are removed); no
    robot is in the images."""
    path, truth, _ = synthetic
    rec = Recording.open(path)
    al = align_hands(rec, PrecomputedKeypoints())
    checked, seen_by_segmenter = 0, 0
    for i in np.flatnonzero(al["ok"].all(1)):
        mask, pts = object_pixels(rec, i, segmenter, al["keypoints"][i], ProcessConfig().hand_radius)
        hand = truth["hand_mask"][i] & (rec.depth(i) > 0)
        assert len(pts) > (1000 if isinstance(segmenter, PrecomputedMasks) else -1)
        assert (mask & hand).sum() == 0, f"frame {i}: {(mask & hand).sum()} hand pixels in the cloud"
        seen_by_segmenter += int((segmenter.segment(rec, i, rec.color(i), rec.depth(i)) & hand).sum())
        # nothing else stands above the floor: the robots (whose bases stand 0.5 m outside the cloth) are never filmed
        assert len(pts) == 0 or np.abs(pts[:, :2]).max() < 0.25
        checked += 1
    assert checked >= 8
    if isinstance(segmenter, DepthSegmenter):  # it does see the hand: the removal is what keeps it out
        assert seen_by_segmenter > 100 * checked


def test_processed_store_trains_like_a_scripted_one(synthetic, tmp_path):
    import torch

    from equibot.data.store import EpisodeStore
    from equibot.data.windows import WindowDataset
    from equibot.policies import EquiBotConfig, EquiBotPolicy
    from equibot.tasks import get_task

    path, _, _ = synthetic
    task = get_task("fold")
    store_path = tmp_path / "human.zarr"
    s = process_recordings([path], "fold", store_path, progress=False)
    assert s["processed"] == [path.name] and s["episodes"] == 1 and not s["failed"]
    with EpisodeStore.open(store_path) as st:
        assert st.state_layout == task.state_layout and st.action_layout == task.action_layout
        assert st.num_points == task.num_points and st.num_episodes == 1
        ep = st.episode(0)
        assert np.isfinite(ep["pc"]).all() and np.isfinite(ep["action"]).all()
    policy = EquiBotPolicy(EquiBotConfig.preset("tiny", state_layout=task.state_layout, action_layout=task.action_layout, num_points=64))
    cfg = policy.config
    ds = WindowDataset(store_path, cfg.obs_horizon, cfg.pred_horizon, num_points=64, action_padding="zero")
    ds.expect_layouts(task.state_layout, task.action_layout)
    batch = torch.utils.data.default_collate([ds[i] for i in range(len(ds))])
    assert torch.isfinite(policy.compute_loss(batch))
    # resumable: a second run skips the recording and adds nothing
    s2 = process_recordings([path.parent], "fold", store_path, progress=False)
    assert s2["skipped"] == [path.name] and s2["episodes"] == 1


def test_cli_process_and_check(synthetic, tmp_path, capsys):
    from equibot.cli import main

    path, _, _ = synthetic
    bad = tmp_path / "broken"
    shutil.copytree(path, bad)
    (bad / "depth" / "000005.png").unlink()
    store, summary = tmp_path / "cli.zarr", tmp_path / "summary.json"
    with pytest.raises(SystemExit) as e:
        main(["human-demos", "process", str(path), str(bad), "--task", "fold", "--out", str(store), "--quiet",
              "--summary", str(summary)])
    assert e.value.code == 1  # one recording failed; the good one is in the store
    out, err = capsys.readouterr()
    assert "1 episodes (1 new" in out and "median alignment residual" in out
    assert "broken" in err and "lacks frame(s) [5]" in err and "Traceback" not in err
    data = json.loads(summary.read_text())
    assert data["reports"][0]["frames"] == 19 and data["failed"][0]["recording"] == "broken"
    main(["human-demos", "check", str(path), "--out", str(tmp_path / "check.png"), "--frame", "9"])
    assert (tmp_path / "check.png").stat().st_size > 10_000
    # another task's store is refused with a one-line error
    with pytest.raises(SystemExit) as e:
        main(["human-demos", "process", str(path), "--task", "pusht", "--out", str(tmp_path / "p.zarr"), "--quiet"])
    assert e.value.code == 2 and "not end-effector poses" in capsys.readouterr().err


def test_cli_synthesize_is_resumable(tmp_path, capsys):
    from equibot.cli import main

    args = ["human-demos", "synthesize", "--num", "1", "--horizon", "2", "--keep-failed", "--workers", "1", "--out", str(tmp_path)]
    main(args)
    assert "seed 0: 7 frames" in capsys.readouterr().out
    Recording.open(tmp_path / "fold_seed0000").validate()
    main(args)
    assert "1 recordings already; nothing to do" in capsys.readouterr().out


# ---------------------------------------------------------------------------------- malformed recordings
def _tiny(path: Path, T: int = 3, **kw) -> Path:
    h, w = 6, 8
    color = np.full((T, h, w, 3), 100, np.uint8)
    depth = np.full((T, h, w), 0.8, np.float32)
    masks = np.ones((T, h, w), np.uint8)
    hands = {"keypoints_3d": np.zeros((T, 1, 21, 3)), "keypoints_2d": np.zeros((T, 1, 21, 2))}
    args = dict(color=color, depth=depth, timestamps=np.arange(T) / 15, intrinsics=Intrinsics(10, 10, 3.5, 2.5),
                world_from_camera=np.eye(4), masks=masks, hands=hands)
    args.update(kw)
    return write_recording(path, **args)


def _edit_meta(path: Path, **changes) -> None:
    meta = json.loads((path / "meta.json").read_text())
    meta.update(changes)
    (path / "meta.json").write_text(json.dumps(meta))


def test_a_tiny_recording_reads_back(tmp_path):
    rec = Recording.open(_tiny(tmp_path / "ok"))
    rec.validate()
    assert rec.depth(0).dtype == np.float32 and np.allclose(rec.depth(0), 0.8) and rec.color(1).shape == (6, 8, 3)
    with pytest.raises(FileExistsError):
        _tiny(tmp_path / "ok")


@pytest.mark.parametrize("case", ["no_meta", "bad_json", "no_intrinsics", "bad_extrinsics", "missing_depth_frame",
                                  "extra_color_frame", "no_timestamps", "non_monotonic", "depth_size", "color_size",
                                  "nan_depth", "negative_depth", "hands_shape", "hands_missing_array", "empty_masks"])
def test_malformed_recordings_raise_their_named_error(tmp_path, case):
    from PIL import Image

    p = _tiny(tmp_path / "rec")
    expected: tuple[type, str]
    if case == "no_meta":
        (p / "meta.json").unlink()
        expected = (MetadataError, "meta.json is missing")
    elif case == "bad_json":
        (p / "meta.json").write_text("{not json")
        expected = (MetadataError, "not valid JSON")
    elif case == "no_intrinsics":
        meta = json.loads((p / "meta.json").read_text())
        del meta["intrinsics"]
        (p / "meta.json").write_text(json.dumps(meta))
        expected = (MetadataError, "lacks 'intrinsics'")
    elif case == "bad_extrinsics":
        _edit_meta(p, world_from_camera=(2 * np.eye(4)).tolist())
        expected = (MetadataError, "rigid transform")
    elif case == "missing_depth_frame":
        (p / "depth" / "000001.png").unlink()
        expected = (MissingFramesError, r"depth lacks frame\(s\) \[1\]")
    elif case == "extra_color_frame":
        shutil.copy(p / "color" / "000000.png", p / "color" / "000007.png")
        expected = (MissingFramesError, r"frame\(s\) \[7\] beyond")
    elif case == "no_timestamps":
        (p / "timestamps.txt").unlink()
        expected = (TimestampError, "timestamps.txt is missing")
    elif case == "non_monotonic":
        (p / "timestamps.txt").write_text("0.0\n0.1\n0.05\n")
        expected = (TimestampError, "time of frame 2 .* is not after frame 1")
    elif case == "depth_size":
        Image.fromarray(np.zeros((5, 8), np.uint16)).save(p / "depth" / "000002.png")
        expected = (FrameSizeError, "000002.png: the depth image is 8 x 5 pixels")
    elif case == "color_size":
        Image.fromarray(np.zeros((6, 9, 3), np.uint8)).save(p / "color" / "000001.png")
        expected = (FrameSizeError, "000001.png: the colour image is 9 x 6")
    elif case == "nan_depth":
        (p / "depth" / "000001.png").unlink()
        d = np.full((6, 8), 0.8, np.float32)
        d[2, 3] = np.nan
        np.save(p / "depth" / "000001.npy", d)
        expected = (InvalidDepthError, r"000001.npy \(frame 1\): 1 pixel\(s\) are NaN.*u=3, v=2.*write 0")
    elif case == "negative_depth":
        (p / "depth" / "000000.png").unlink()
        np.save(p / "depth" / "000000.npy", np.full((6, 8), -1.0, np.float32))
        expected = (InvalidDepthError, "NaN, infinite or negative")
    elif case == "hands_shape":
        np.savez(p / "hands.npz", keypoints_3d=np.zeros((3, 1, 20, 3)), keypoints_2d=np.zeros((3, 1, 20, 2)))
        expected = (HandKeypointsError, r"keypoints_3d has shape \(3, 1, 20, 3\)")
    elif case == "hands_missing_array":
        np.savez(p / "hands.npz", keypoints_3d=np.zeros((3, 1, 21, 3)))
        expected = (HandKeypointsError, "lacks 'keypoints_2d'")
    elif case == "empty_masks":
        for i in range(3):
            Image.fromarray(np.zeros((6, 8), np.uint8)).save(p / "masks" / f"{i:06d}.png")
        expected = (MaskError, "no frame has an object pixel")
    err, pattern = expected
    with pytest.raises(err, match=pattern):
        Recording.open(p).validate()


def test_a_malformed_recording_leaves_the_store_untouched(synthetic, tmp_path):
    from equibot.data.store import EpisodeStore

    path, _, _ = synthetic
    store = tmp_path / "s.zarr"
    process_recordings([path], "fold", store, progress=False)
    bad = tmp_path / "recs" / "nan_depth"
    shutil.copytree(path, bad)
    (bad / "depth" / "000004.png").unlink()
    d = np.full((240, 240), 0.9, np.float32)
    d[0, 0] = np.nan
    np.save(bad / "depth" / "000004.npy", d)
    s = process_recordings([bad], "fold", store, progress=False)
    assert s["failed"] and "NaN" in s["failed"][0]["error"] and s["episodes"] == 1
    with EpisodeStore.open(store) as st:
        assert st.num_episodes == 1 and st.num_frames == 7
