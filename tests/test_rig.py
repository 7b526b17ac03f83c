"""Rig mode (pipeline/rig.py, solver.solve with frames, solver.focal_from_motion): frames found, repeats counted
once, a frame that disagrees left out, the joint fit and its sigma, f from the rig's own motion."""

import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import validate_calibration_json

from model import camera, solver
from pipeline import matching, rig
from test_solver import SIZE, rig_projections, synthetic_matches, t64, visible

ROT = dict(roll=0.004, pitch=0.006, yaw=0.008)   # a nearly parallel rig: 0.6 deg in all
T = (0.01, -0.2, 0.005)


def matched_frames(count, f=220.0, n=160, seed=0, **rig_kw):
    """Frames of one fixed rig as rig._Matched: each frame its own scene (points 4-40 m ahead)."""
    kw = {**ROT, "t": T, **rig_kw}
    blank = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    return [rig._Matched(rig.Frame(f"f{i}"), i, blank, blank,
                         synthetic_matches(f=f, n=n, seed=seed + i, noise=0.3, outliers=0.1, **kw))
            for i in range(count)]


def fx_error(result, f=220.0):
    return result.params["fx"] / f - 1.0


def test_find_frames_reads_every_naming(tmp_path):
    names = ("a/frame_0000/left.png", "a/frame_0000/right.png", "a/frame_0001/left.png", "a/frame_0001/right.png",
             "b/0001_L.png", "b/0001_R.png", "b/0002_L.png", "b/0002_R.png", "c/x/im0.png", "c/x/im1.png",
             "d/cam0/001.png", "d/cam1/001.png", "e/left/7.png", "e/right/7.png", "f/only_left.png")
    for rel in names:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(b"")
    found = lambda sub: [(f.left.relative_to(tmp_path).as_posix(), f.right.relative_to(tmp_path).as_posix())
                         for f in rig.find_frames(tmp_path / sub)]
    assert found("a") == [("a/frame_0000/left.png", "a/frame_0000/right.png"),
                          ("a/frame_0001/left.png", "a/frame_0001/right.png")]
    assert found("b") == [("b/0001_L.png", "b/0001_R.png"), ("b/0002_L.png", "b/0002_R.png")]
    assert found("c") == [("c/x/im0.png", "c/x/im1.png")]
    assert found("d") == [("d/cam0/001.png", "d/cam1/001.png")]
    assert found("e") == [("e/left/7.png", "e/right/7.png")]
    with pytest.raises(FileNotFoundError, match="no stereo frames"):
        rig.find_frames(tmp_path / "f")


def test_a_rig_folder_s_left_image_alone_is_a_reject_not_dropped(tmp_path):
    """On main a left image without its right one was left out of rig mode without a word; now it is a frame
    (after the pairs, whose order is the rig's motion) whose read is its reject, naming the missing file."""
    from pipeline import calibrate
    for name in ("0001_L.png", "0001_R.png", "0002_L.png", "0003_L.png", "0003_R.png"):
        cv2.imwrite(str(tmp_path / name), np.full((8, 8, 3), 50, np.uint8))
    frames = rig.find_frames(tmp_path)
    assert [(f.left.name, f.right.name) for f in frames] == [("0001_L.png", "0001_R.png"), ("0003_L.png", "0003_R.png"),
                                                             ("0002_L.png", "0002_R.png")]
    kept, rejects = rig.match_frames(frames[2:], calibrate.read_image, lambda *a: None, rig.make_config({}), {}, False)
    assert not kept and rejects == [{"frame": frames[2].name, "kind": "unreadable_image",
                                     "reason": f"{tmp_path / '0002_R.png'}: No such file or directory"}]


def test_video_frames_reads_every_nth_frame_and_refuses_what_is_not_a_video(tmp_path):
    """Two 7-frame videos (each frame a grey level of its own): --every 3 gives frames 0, 3, 6 of both, in step.
    On main a PNG given as a video was opened by FFmpeg as one frame, and its reject named frames, not files."""
    for name, offset in (("left", 0), ("right", 5)):
        writer = cv2.VideoWriter(str(tmp_path / f"{name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
        for i in range(7):
            writer.write(np.full((48, 64, 3), 30 * i + offset, np.uint8))
        writer.release()
    frames = rig.video_frames(tmp_path / "left.avi", tmp_path / "right.avi", every=3, limit=10)
    assert [f.name for f in frames] == ["frame_000000", "frame_000003", "frame_000006"]
    for frame, i in zip(frames, (0, 3, 6)):
        assert [int(np.median(image)) for image in frame.images] == pytest.approx([30 * i, 30 * i + 5], abs=2)
    assert len(rig.video_frames(tmp_path / "left.avi", tmp_path / "right.avi", every=1, limit=2)) == 2
    cv2.imwrite(str(tmp_path / "still.png"), np.zeros((48, 64, 3), np.uint8))
    (tmp_path / "short.txt").write_text("not a video")
    (tmp_path / "notes.txt").write_text("hello\n" * 100)   # FFmpeg's tty demuxer opens this as a 640x400 video
    writer = cv2.VideoWriter(str(tmp_path / "small.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 24))
    writer.write(np.zeros((24, 32, 3), np.uint8))
    writer.release()
    for bad in ("still.png", "short.txt", "notes.txt", "small.avi"):
        with pytest.raises(FileNotFoundError, match=f"{tmp_path / bad}: (an image, not a video|cannot be read|a text "
                                                    "file, not a video|32x24 frames)"):
            rig.video_frames(tmp_path / bad, tmp_path / "right.avi", every=1, limit=10)


def test_repeated_matches_count_once():
    frames = matched_frames(2)
    two, _ = rig.union(frames, {})
    assert len(two) >= len(frames[0].matches) + len(frames[1].matches) - 2    # other scenes: hardly a repeat
    again = rig._Matched(rig.Frame("again"), 2, frames[0].left, frames[0].right, frames[0].matches)
    everything, ids = rig.union(frames + [again], {})
    assert len(everything) == len(two) and set(ids.tolist()) == {0, 1}       # the third frame: all repeats


def test_joint_fit_of_a_parallel_rig_beats_one_frame_and_its_sigma_holds():
    """Six frames of a nearly parallel rig: one frame's f is weak (measured 6-9 %), the joint fit's is not and
    its sigma holds the truth (measured 0.6 %, sigma 1.5 %)."""
    frames = matched_frames(6)
    everything, ids = rig.union(frames, {})
    joint = solver.solve(everything, frames=ids)
    one = solver.solve(frames[0].matches)
    assert abs(fx_error(joint)) < 0.03 and abs(fx_error(joint)) < abs(fx_error(one))
    assert abs(joint.params["fx"] - 220.0) < 2 * joint.sigma["fx"] and joint.sigma["fx"] < one.sigma["fx"]
    for name, truth in (("roll", ROT["roll"]), ("yaw", ROT["yaw"])):
        assert abs(getattr(joint, name) - truth) < 2 * getattr(joint, f"sigma_{name}") + 1e-4
    assert abs(joint.params["pitch"] - ROT["pitch"]) < 2 * joint.sigma["pitch"] + 1e-4


def test_the_jackknife_leaves_out_whole_frames(monkeypatch):
    seen = []
    original = solver._jackknife_variance
    monkeypatch.setattr(solver.result, "_jackknife_variance",
                        lambda fit, *a: seen.append(fit["data"].get("blocks")) or original(fit, *a))
    frames = matched_frames(3)
    everything, ids = rig.union(frames, {})
    solver.solve(everything, frames=ids)
    blocks = seen[-1]
    assert len(blocks) == 3 and sorted(np.concatenate(blocks).tolist()) == list(range(sum(map(len, blocks))))


def test_a_frame_of_another_rig_is_named_and_left_out():
    frames = matched_frames(4)
    other = matched_frames(1, seed=50, pitch=0.036)[0]   # the rig bumped: 1.7 deg more pitch (a yaw would move the
                                                          # matches along the epipolar lines: no F sees it)
    other.frame.name, other.index = "bumped", 4
    result, report = rig.solve_rig(frames + [other], None, None, {}, {}, rig.make_config({"motion": "off"}))
    assert report["frames"] == ["f0", "f1", "f2", "f3"]
    assert [(r["frame"], r["kind"]) for r in report["rejects"]] == [("bumped", "disagrees_with_rig")]
    assert abs(result.params["pitch"] - ROT["pitch"]) < 0.002


def test_at_most_max_frames_chosen_for_coverage():
    frames = matched_frames(4, n=80)
    kept, rejects = rig.select_frames(frames, rig.make_config({"max_frames": 2}))
    assert len(kept) == 2 and [r["kind"] for r in rejects] == ["not_selected"] * 2
    assert [m.index for m in kept] == sorted(m.index for m in kept)


def motion_matches(seed, f=220.0, tilt_deg=25.0, turn_deg=4.0):
    """A camera tilted down by tilt_deg that drives 1 m forward and turns turn_deg about the world's vertical."""
    tilt, turn = math.radians(tilt_deg), math.radians(turn_deg)
    Ry = camera.pitch_to_rotation(t64(tilt))[0].numpy()
    Rz = camera.euler_to_rotation(t64(0.0), t64(0.0), t64(turn))[0].numpy()
    R = Ry.T @ Rz @ Ry                                   # the second pose in the first camera's FLU frame
    angles = dict(pitch=-math.asin(R[2, 0]), roll=math.atan2(R[2, 1], R[2, 2]), yaw=math.atan2(R[1, 0], R[0, 0]))
    return synthetic_matches(f=f, t=tuple(Ry.T @ np.array([1.0, 0.0, 0.0])), seed=seed, n=250, noise=0.3,
                             outliers=0.1, **angles)


def test_f_from_the_rigs_own_motion():
    """Three steps of a tilted camera that turns: f from the summed profiles within 3 %, the truth in its 68 %
    interval (measured 0.4 %); the generic band alone would leave it anywhere in 15-130 deg."""
    motion = solver.focal_from_motion([motion_matches(s) for s in range(3)], None, *SIZE)
    assert motion["pairs"] == 3 and motion["closed"]
    assert abs(motion["f"] / 220.0 - 1) < 0.03
    assert motion["interval"][0] <= 220.0 <= motion["interval"][1]


def test_motion_pairs_fitted_in_worker_processes_give_the_same_f():
    """rig mode's pool (2 spawned workers, pipeline/rig.py) maps the pairs' fits and profiles: bit-identical."""
    pairs = [motion_matches(s) for s in range(3)]
    alone = solver.focal_from_motion(pairs, None, *SIZE)
    with rig._pool(2) as pool:
        mapped = []   # the fits and both grids' profiles go through the pool
        pooled = solver.focal_from_motion(pairs, None, *SIZE,
                                          map_=lambda f, items: mapped.append(len(items)) or pool.map(f, items))
        workers = [p.pid for p in pool._pool]
    assert pooled == alone and len(workers) == 2 and mapped == [3, 3, 3]
    deadline = time.time() + 10                          # the pool's workers go with it
    while any(_alive(pid) for pid in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not [pid for pid in workers if _alive(pid)]
    with rig._pool(1) as none:
        assert none is None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not Path(f"/proc/{pid}/stat").exists() or Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_motion_pairs_that_disagree_widen_fs_sigma():
    """Four steps at f = 220 and one of a camera with f = 300 (a pair the profile takes at its word): the summed
    profile's interval alone misses the truth, the delete-one-pair jackknife's sigma holds it within 2 sigma."""
    pairs = [motion_matches(s) for s in range(4)] + [motion_matches(10, f=300.0)]
    motion = solver.focal_from_motion(pairs, None, *SIZE)
    assert motion["pairs"] == 5
    assert motion["sigma_jackknife"] > 2 * motion["sigma_profile"]
    assert motion["sigma"] == motion["sigma_jackknife"]
    assert abs(motion["f"] - 220.0) < 2 * motion["sigma"]
    assert motion["interval"][1] >= motion["f"] * math.exp(motion["sigma"] / motion["f"]) - 1e-6
    good = solver.focal_from_motion(pairs[:4], None, *SIZE)
    assert good["sigma_jackknife"] < 2 * good["sigma_profile"] and good["sigma"] < motion["sigma"]


def test_a_still_camera_before_a_moving_scene_is_no_motion_pair():
    """A camera that moved (every match moves), and a still one that sees a board move in front of a wall that
    stays (30 % of the matches in place): only the first is a motion pair."""
    config = rig.make_config({})
    moved = motion_matches(0)
    assert rig._camera_moved(moved, config)
    still = motion_matches(1)
    wall = np.arange(len(still.x1)) % 10 < 3
    still.x2[wall] = still.x1[wall] + 0.1
    still.inliers_f[:] = True
    assert not rig._camera_moved(still, config)
    assert rig._camera_moved(still, rig.make_config({"still_share": 0.5}))


@pytest.fixture(scope="module")
def rendered_rig(tmp_path_factory):
    """A nearly parallel rig in a room (pipeline synth rig's parallel preset), 4 frames at 256x192, plus a frame
    whose images are blank."""
    from pipeline.synth import rig as synth
    folder = synth.write_rig(tmp_path_factory.mktemp("rig"), 0, "parallel", 4, 256, 192, seed=7, supersample=1)
    for side in ("left", "right"):
        (folder / "frame_9999").mkdir(exist_ok=True)
        cv2.imwrite(str(folder / "frame_9999" / f"{side}.png"), np.full((192, 256, 3), 90, np.uint8))
    return folder


def test_calibrate_rig_writes_one_calibration_and_names_the_frames_left_out(rendered_rig, tmp_path, capsys):
    import json

    import pyarrow.parquet as pq

    from pipeline import calibrate
    out = tmp_path / "out"
    assert calibrate.main(["--rig", str(rendered_rig), "--out", str(out), "--quiet", "--baseline", "0.1"]) == 0
    err = capsys.readouterr().err
    assert "frames matched; fitting the rig" in err and "left out frame_9999" in err and "placeholder" not in err
    truth = json.loads((rendered_rig / "truth.json").read_text())["rig"]
    cal = json.loads((out / "calibration.json").read_text())
    validate_calibration_json(cal)
    p = {k: v["value"] for k, v in cal["parameters"].items()}
    s = {k: v["sigma"] for k, v in cal["parameters"].items()}
    assert p["b"] == 0.1 and cal["parameters"]["b"]["source"] == "fixed"
    fs = cv2.FileStorage(str(out / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    assert np.linalg.norm(fs.getNode("T").mat()) == pytest.approx(0.1, rel=1e-9)
    fs.release()
    # 4 frames of a parallel rig: f weak (measured interval 47-435 px about the truth's 179), the angles good
    lo, hi = cal["f_interval_px"]
    assert lo <= truth["fx"] <= hi and cal["flags"]["f_weak"]
    assert abs(p["pitch"] - truth["pitch"]) <= 2 * s["pitch"] and s["pitch"] < math.radians(0.1)
    report = json.loads((out / "rig.json").read_text())
    assert report["frames"] == [f"frame_{i:04d}" for i in range(4)] and len(report["agreement"]) == 4
    assert [(r["frame"], r["kind"]) for r in json.loads((out / "rejects.json").read_text())] == \
        [("frame_9999", "blank_image")]
    rows = pq.read_table(out / "calibrations.parquet").to_pylist()
    assert [r["method"] for r in rows] == ["rig"] and rows[0]["pred_fx"] == p["fx"]
    # the same frames by two globs
    args = calibrate.build_parser().parse_args(["--out", "x", "--left", str(rendered_rig / "frame_000?/left.png"),
                                                "--right", str(rendered_rig / "frame_000?/right.png")])
    assert [f.left for f in calibrate.rig_frames(args, calibrate.make_config({}))] == \
        [rendered_rig / f"frame_{i:04d}" / "left.png" for i in range(4)]


def test_a_rig_of_blank_frames_is_rejected_and_writes_nothing_else(rendered_rig, tmp_path, capsys):
    from pipeline import calibrate
    out = tmp_path / "out"
    assert calibrate.main(["--left", str(rendered_rig / "frame_9999/left.png"), "--right",
                           str(rendered_rig / "frame_9999/right.png"), "--out", str(out), "--quiet"]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["rejects.json"]
    assert "could not be calibrated" in capsys.readouterr().out
