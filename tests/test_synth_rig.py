"""`pipeline synth rig`: rigs of many frames whose truth.json agrees with the images (checked with OpenCV's own
projection, not the renderer's), lens distortion of the right sign and size, presets within their ranges, the CLI."""

import json
import math

import cv2
import numpy as np
import pytest

from pipeline import cli
from pipeline.synth import cli as cli_synth
from pipeline.synth import rig

A = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], np.float64)   # FLU -> optical, by hand
W, H = 160, 120


def to_optical(points, world_from_flu, centre):
    """Scene points (N,3) in a camera's optical frame, by hand (independent of model/camera.py)."""
    return (np.asarray(points) - centre) @ np.asarray(world_from_flu) @ A.T


def project(points_opt, K, D):
    uv, _ = cv2.projectPoints(np.asarray(points_opt, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                              np.asarray(K), np.asarray(D))
    return uv.reshape(-1, 2)


def rays(uv, K, D):
    """Optical-frame rays (N,3) with z = 1 through pixels (N,2) of a camera with lens D (OpenCV's inverse)."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), np.asarray(K), np.asarray(D),
                             criteria=crit).reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], 1)


def inverse_depth_at(depth, uv):
    """1 / depth bilinear at sub-pixel positions where the 4 neighbours lie on one smooth surface, else nan."""
    u, v = uv[:, 0], uv[:, 1]
    x0, y0 = np.floor(u).astype(int), np.floor(v).astype(int)
    ok = (x0 >= 0) & (y0 >= 0) & (x0 < depth.shape[1] - 1) & (y0 < depth.shape[0] - 1)
    x0, y0 = np.where(ok, x0, 0), np.where(ok, y0, 0)
    z = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], 1).astype(np.float64)
    ok &= np.isfinite(z).all(1)
    ok &= np.where(ok, z.max(1) / np.where(ok, z.min(1), 1), 9) < 1.25   # not across a depth edge
    ax, ay = u - x0, v - y0
    inv = 1 / z
    out = (1 - ay) * ((1 - ax) * inv[:, 0] + ax * inv[:, 1]) + ay * ((1 - ax) * inv[:, 2] + ax * inv[:, 3])
    return np.where(ok, out, np.nan)


def load(folder, frame, side):
    image = cv2.cvtColor(cv2.imread(str(folder / f"frame_{frame:04d}" / f"{side}.png")), cv2.COLOR_BGR2RGB)
    return image, np.load(folder / f"frame_{frame:04d}" / f"{side}_depth.npy")


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    """A street rig with every option away from its default: two lenses, aspect, focal ratio, principal points."""
    overrides = {"k1": -0.2, "k2": 0.03, "k1_right": 0.08, "k2_right": -0.02, "fov_deg": 60.0, "aspect": 1.05,
                 "focal_ratio": 1.04, "principal_offset": 0.03, "rotation_deg": 4.0}
    folder = rig.write_rig(tmp_path_factory.mktemp("street"), 3, "general", 2, W, H, seed=5, supersample=1,
                           overrides=overrides)
    return folder, json.loads((folder / "truth.json").read_text())


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A distorted room rig without boxes, so that nothing hides the board's outline; a checker board, anti-aliased
    (supersample 2) for sub-pixel corners."""
    overrides = {"base": "parallel", "k1": -0.25, "k2": 0.02, "fov_deg": 55.0, "objects": 0, "board_texture": "checker"}
    folder = rig.write_rig(tmp_path_factory.mktemp("room"), 0, "distorted", 3, 200, 150, seed=1, supersample=2,
                           overrides=overrides)
    return folder, json.loads((folder / "truth.json").read_text())


def test_layout_and_truth_fields(street):
    folder, truth = street
    assert sorted(p.name for p in folder.iterdir()) == ["frame_0000", "frame_0001", "truth.json"]
    assert sorted(p.name for p in (folder / "frame_0000").iterdir()) == ["left.png", "left_depth.npy", "right.png",
                                                                         "right_depth.npy"]
    for key in ("preset", "seed", "index", "width", "height", "left", "right", "R", "T", "rig", "frames", "motion"):
        assert key in truth
    assert (truth["preset"], truth["seed"], truth["index"], truth["width"], truth["height"]) == ("general", 5, 3, W, H)
    assert set(truth["rig"]) == {"fx", "fy", "px", "py", "b", "tx", "ty", "tz", "pitch", "yaw", "roll"}
    K, D = np.array(truth["left"]["K"]), np.array(truth["left"]["D"])
    assert K[1, 1] / K[0, 0] == pytest.approx(1.05) and D.tolist() == pytest.approx([-0.2, 0.03, 0, 0, 0])
    assert np.array(truth["right"]["K"])[0, 0] / K[0, 0] == pytest.approx(1.04)
    assert truth["right"]["D"] == pytest.approx([0.08, -0.02, 0, 0, 0])
    assert abs(K[0, 2] - (W - 1) / 2) <= 0.03 * W and abs(K[1, 2] - (H - 1) / 2) <= 0.03 * W
    # the relative rig and OpenCV's R, T describe the same rig: T = -R A t, R = A E^T A^T (by hand)
    r = truth["rig"]
    t = np.array([r["tx"], r["ty"], r["tz"]])
    R, T = np.array(truth["R"]), np.array(truth["T"])
    assert np.allclose(T, -R @ A @ t) and r["b"] == pytest.approx(np.linalg.norm(T)) and r["ty"] < 0
    for f in truth["frames"]:   # and the frames' poses
        E = np.array(f["left_world_from_flu"]).T @ np.array(f["right_world_from_flu"])
        assert np.allclose(R, A @ E.T @ A.T, atol=1e-12)
        assert np.allclose(np.array(f["left_world_from_flu"]).T @ (np.subtract(f["right_centre"], f["left_centre"])), t)
    assert truth["motion"] is False and truth["frames"][1]["moved"] == ["rig"]


def transfer(truth, folder, frame):
    """Left pixels with finite depth (u, v), where truth's R, T and lenses put them in the right image (uv), and
    which of them the right depth confirms (not occluded)."""
    KL, DL, KR, DR = (np.array(truth[s][k]) for s in ("left", "right") for k in ("K", "D"))
    R, T = np.array(truth["R"]), np.array(truth["T"])
    _, left = load(folder, frame, "left")
    _, right = load(folder, frame, "right")
    v, u = np.nonzero(np.isfinite(left))
    X = rays(np.stack([u, v], 1), KL, DL) * left[v, u, None].astype(np.float64)
    Xr = X @ R.T + T
    uv = project(Xr, KR, DR)
    err = np.abs(inverse_depth_at(right, uv) * Xr[:, 2] - 1)
    return u, v, uv, err


def test_truth_transfers_left_depth_onto_the_right_depth(street):
    """Every left pixel with finite depth, back-projected with OpenCV's undistortion and its depth, moved by
    truth's R, T and projected with cv2.projectPoints(K_right, D_right), lands where the right image shows that
    depth (unless occluded)."""
    folder, truth = street
    err = np.concatenate([transfer(truth, folder, frame)[3] for frame in range(2)])
    err = err[np.isfinite(err)]
    assert len(err) > 0.4 * 2 * W * H
    # measured: median 3e-6, 80 % below 2e-5; the rest lie along edges that the right view occludes
    assert np.median(err) < 2e-5 and np.percentile(err, 75) < 1e-4, np.percentile(err, [50, 75])
    assert np.mean(err < 1e-3) > 0.8, np.mean(err < 1e-3)


@pytest.mark.parametrize("which", ["street", "room"])
def test_images_align_with_truth_to_a_tenth_of_a_pixel(which, request):
    """The colour of a left pixel is found in the right image where truth sends it, not half a pixel off: the mean
    grey difference over a grid of shifts is least at no shift, and a parabola through it puts its minimum within
    0.15 px of it (measured: 0.03-0.05 px). The depth maps could be right and the images not."""
    folder, truth = request.getfixturevalue(which)
    for frame in range(2):
        u, v, uv, err = transfer(truth, folder, frame)
        good = err < 1e-4
        left, right = (cv2.cvtColor(load(folder, frame, side)[0], cv2.COLOR_RGB2GRAY).astype(np.float32)
                       for side in ("left", "right"))
        target = left[v[good], u[good]]

        def cost(dx, dy):
            m = cv2.remap(right, (uv[good, 0] + dx).astype(np.float32)[:, None],
                          (uv[good, 1] + dy).astype(np.float32)[:, None], cv2.INTER_LINEAR).ravel()
            return np.abs(m - target).mean()

        c0 = cost(0, 0)
        for axis in (0, 1):
            lo, hi = (cost(*(np.eye(2)[axis] * d)) for d in (-0.5, 0.5))
            assert c0 < min(lo, hi, *(cost(*(np.eye(2)[axis] * d)) for d in (-1, 1))), (frame, axis, c0, lo, hi)
            offset = 0.25 * (lo - hi) / (lo - 2 * c0 + hi)
            assert abs(offset) < 0.15, (which, frame, axis, offset)


@pytest.mark.parametrize("which, share", [("street", 0.93), ("room", 0.98)])
def test_distorted_depth_equals_the_ray_oracle(which, share, request):
    """Distorted pixels undistorted by OpenCV, cast into the scene (Scene.intersect, brute force) from truth's
    poses: the written depth is that hit's, exactly, off face edges (measured: 97.5 % of a 160 px street's pixels
    and 99.5 % of a room's within 1e-5, the median 2e-8; a pixel on an edge takes the nearest render pixel's face)."""
    folder, truth = request.getfixturevalue(which)
    scene = rig.scene_of(truth, 1)
    f = truth["frames"][1]
    rng = np.random.default_rng(0)
    for side in ("left", "right"):
        _, depth = load(folder, 1, side)
        K, D = np.array(truth[side]["K"]), np.array(truth[side]["D"])
        assert D.any()
        uv = np.stack([rng.integers(0, depth.shape[1], 200), rng.integers(0, depth.shape[0], 200)], 1)
        d_opt = rays(uv, K, D)
        direction = d_opt @ A @ np.array(f[f"{side}_world_from_flu"]).T        # optical -> FLU -> scene
        hits = np.array([scene.intersect(np.array(f[f"{side}_centre"]), d)[0] / np.linalg.norm(d)
                         for d in direction])
        written = depth[uv[:, 1], uv[:, 0]].astype(np.float64)
        sky = np.isinf(written) & np.isinf(hits)
        err = np.abs(np.where(sky, 1.0, written) / np.where(sky, 1.0, hits) - 1)
        assert np.mean(err < 1e-5) > share, (side, np.mean(err < 1e-5))


def board_outline_agreement(truth, folder, frame, side, D):
    """Share of points along the board's outline, projected with cv2.projectPoints(K, D) and moved 2 px in and out
    along the outline's normal, whose written depth says board inside and not board outside (board: the depth of
    the board's plane along that pixel's ray); and the largest shift between the D and pinhole projections."""
    f = truth["frames"][frame]
    K = np.array(truth[side]["K"])
    corners = np.array(f["board"]["corners"])
    _, depth = load(folder, frame, side)
    centre = corners.mean(0)
    s = np.linspace(0.02, 0.98, 60)[:, None]
    edge = np.concatenate([corners[k] + s * (corners[(k + 1) % 4] - corners[k]) for k in range(4)])
    inner = edge + 0.01 * (centre - edge) / np.linalg.norm(centre - edge, axis=1, keepdims=True)
    pose = (np.array(f[f"{side}_world_from_flu"]), np.array(f[f"{side}_centre"]))
    uv, uv_in = project(to_optical(edge, *pose), K, D), project(to_optical(inner, *pose), K, D)
    normal = (uv_in - uv) / np.linalg.norm(uv_in - uv, axis=1, keepdims=True)
    plane_n = np.array(f["board"]["normal"]) @ pose[0] @ A.T              # the board plane in the optical frame
    plane_d = plane_n @ to_optical(corners[:1], *pose)[0]
    ok = []
    for sign in (1, -1):                                                  # inside, outside
        px = np.floor(uv + sign * 2.0 * normal + 0.5).astype(int)
        keep = (px[:, 0] >= 0) & (px[:, 1] >= 0) & (px[:, 0] < truth["width"]) & (px[:, 1] < truth["height"])
        board = plane_d / (rays(px, K, np.array(truth[side]["D"])) @ plane_n)
        on_board = np.abs(depth[np.clip(px[:, 1], 0, truth["height"] - 1), np.clip(px[:, 0], 0, truth["width"] - 1)]
                          / board - 1) < 1e-3
        ok.append(np.where(keep, on_board == (sign == 1), True))
    shift = np.linalg.norm(uv - project(to_optical(edge, *pose), K, np.zeros(5)), axis=1).max()
    return np.mean(ok[0] & ok[1]), shift


def test_distortion_has_the_right_sign_and_size(room):
    """The board's outline lies where cv2.projectPoints with truth's D puts it, not where a pinhole or the
    opposite k1 would; with k1 < 0 (barrel) its corners move towards the principal point."""
    folder, truth = room
    K, D = np.array(truth["left"]["K"]), np.array(truth["left"]["D"])
    assert D[0] == -0.25 and truth["right"]["D"] == truth["left"]["D"]
    controls = 0
    for frame in range(3):
        for side in ("left", "right"):
            share, shift = board_outline_agreement(truth, folder, frame, side, np.array(truth[side]["D"]))
            assert share > 0.98, (frame, side, share)     # measured: 1.0
            if shift > 4:                                 # the board reaches where the lens moves it by 4 px
                pinhole, _ = board_outline_agreement(truth, folder, frame, side, np.zeros(5))
                flipped, _ = board_outline_agreement(truth, folder, frame, side, D * [-1, -1, 1, 1, 1])
                assert pinhole < share - 0.1 and flipped < pinhole, (share, pinhole, flipped)   # 0.7, 0.5
                controls += 1
        f = truth["frames"][frame]
        corners = to_optical(f["board"]["corners"], np.array(f["left_world_from_flu"]), np.array(f["left_centre"]))
        barrel, pinhole = project(corners, K, D), project(corners, K, np.zeros(5))
        assert (np.linalg.norm(barrel - K[:2, 2], axis=1) < np.linalg.norm(pinhole - K[:2, 2], axis=1)).all()
    assert controls >= 2
    assert truth["frames"][1]["moved"] == ["board", "objects"] and truth["frames"][2]["board"] != \
        truth["frames"][1]["board"]


def test_checker_corners_lie_where_truth_projects_them(room):
    """The images themselves, not only the depth: the board's inner checker corners, projected with truth's pose,
    K and D by cv2.projectPoints and refined in the image by cv2.cornerSubPix, move by a tenth of a pixel
    (measured: median 0.1 px, mean under 0.07 px per axis); a wrong lens or a shifted image moves them further."""
    folder, truth = room
    offsets = []
    for frame in range(3):
        f = truth["frames"][frame]
        c = np.array(f["board"]["corners"])
        nx, ny = f["board"]["cells"]
        s, t = (c[1] - c[0]) / nx, (c[3] - c[0]) / ny
        inner = np.array([c[0] + i * s + j * t for i in range(1, nx) for j in range(1, ny)])
        for side in ("left", "right"):
            pose = (np.array(f[f"{side}_world_from_flu"]), np.array(f[f"{side}_centre"]))
            uv = project(to_optical(inner, *pose), np.array(truth[side]["K"]), np.array(truth[side]["D"]))
            grey = cv2.cvtColor(load(folder, frame, side)[0], cv2.COLOR_RGB2GRAY)
            keep = (uv > 4).all(1) & (uv[:, 0] < grey.shape[1] - 5) & (uv[:, 1] < grey.shape[0] - 5)
            refined = cv2.cornerSubPix(grey, uv[keep].astype(np.float32).reshape(-1, 1, 2).copy(), (3, 3), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)).reshape(-1, 2)
            offsets.append(refined - uv[keep])
    offsets = np.concatenate(offsets)
    assert len(offsets) >= 40 and truth["frames"][0]["board"]["texture"] == "checker"
    assert np.median(np.linalg.norm(offsets, axis=1)) < 0.2 and (np.abs(offsets.mean(0)) < 0.1).all(), \
        (np.median(np.linalg.norm(offsets, axis=1)), offsets.mean(0))


def test_right_camera_agrees_with_R_T_through_the_board(room):
    """The board's outline seen from the left camera's pose, moved by truth's R, T and projected with the right
    camera's K, D, matches the right image (the relative pose, not the right camera's own pose)."""
    folder, truth = room
    R, T = np.array(truth["R"]), np.array(truth["T"])
    f = truth["frames"][0]
    corners = np.array(f["board"]["corners"])
    left = to_optical(corners, np.array(f["left_world_from_flu"]), np.array(f["left_centre"]))
    expected = project(left @ R.T + T, np.array(truth["right"]["K"]), np.array(truth["right"]["D"]))
    right_pose = (np.array(f["right_world_from_flu"]), np.array(f["right_centre"]))
    assert np.abs(expected - project(to_optical(corners, *right_pose), np.array(truth["right"]["K"]),
                                     np.array(truth["right"]["D"]))).max() < 1e-9
    share, _ = board_outline_agreement(truth, folder, 0, "right", np.array(truth["right"]["D"]))
    assert share > 0.98


def rotation_angle_deg(E):
    return math.degrees(math.acos(np.clip((np.trace(E) - 1) / 2, -1, 1)))


def sampled(preset, n=50, overrides=None):
    return [rig.sample_rig(np.random.default_rng([7, i]), preset, 640, overrides, height=480) for i in range(n)]


def fov_deg(cam):
    return math.degrees(2 * math.atan(640 / 2 / cam["fx"]))


def test_presets_respect_their_ranges():
    for r in sampled("general"):
        E, t, _, _ = rig.relative_pose(r)
        assert max(abs(r[k]) for k in ("roll", "pitch", "yaw")) <= math.radians(8) + 1e-12
        assert 0.1 <= np.linalg.norm(t) <= 0.6 and t[1] < -0.9 * np.linalg.norm(t) and r["scene"] == "street"
        assert 40 <= fov_deg(r["left"]) <= 90 and r["left"]["fx"] == r["right"]["fx"] == r["left"]["fy"]
    angles = []
    for r in sampled("parallel"):
        E, t, _, _ = rig.relative_pose(r)
        angles.append(rotation_angle_deg(E))
        assert angles[-1] <= 2 + 1e-9 and max(abs(r[k]) for k in ("roll", "pitch", "yaw")) <= math.radians(2) + 1e-12
        assert 0.05 <= np.linalg.norm(t) <= 0.3 and r["scene"] == "room" and 40 <= fov_deg(r["left"]) <= 90
        assert 2 <= r["room"]["wall"] <= 6 and r["board"]["texture"] in ("checker", "noise")
    assert max(angles) > 1.5 and min(angles) < 0.5
    narrow = sampled("narrow")
    assert all(20 <= fov_deg(r["left"]) <= 35 for r in narrow)
    assert {r["scene"] for r in narrow} == {"street", "room"}
    for r in sampled("distorted"):
        assert -0.35 <= r["left"]["k1"] <= 0.15 and -0.05 <= r["left"]["k2"] <= 0.05
        assert (r["left"]["k1"], r["left"]["k2"]) == (r["right"]["k1"], r["right"]["k2"])
        assert rig.lens_is_valid(r["left"], 640, 480)
    for i, r in enumerate(sampled("moving")):
        assert r["motion"] and r["scene"] == "street"
        frames = rig.sample_frames(np.random.default_rng(i), r, 12, lane_y=-1.5)
        turns = np.abs(np.diff([f["heading_deg"] for f in frames]))
        steps = np.linalg.norm(np.diff([f["left_centre"] for f in frames], axis=0), axis=1)
        assert ((turns >= 1 - 1e-9) & (turns <= 5 + 1e-9)).all() and ((steps >= 0.5) & (steps <= 2.0 + 1e-9)).all()
        assert max(abs(f["left_centre"][1] + 1.5) for f in frames) < 1.5     # it stays in its lane
    # options that apply to any preset
    r = sampled("parallel", 1, {"rotation_deg": 0.0, "baseline": 0.2, "aspect": 1.05, "focal_ratio": 0.95})[0]
    assert (r["roll"], r["pitch"], r["yaw"]) == (0, 0, 0) and np.linalg.norm(r["t"]) == pytest.approx(0.2)
    assert r["left"]["fy"] == pytest.approx(1.05 * r["left"]["fx"])
    assert r["right"]["fx"] == pytest.approx(0.95 * r["left"]["fx"])
    with pytest.raises(ValueError, match="unknown rig option"):
        rig.sample_rig(np.random.default_rng(0), "general", 640, {"k3": 0.1})
    with pytest.raises(ValueError, match="folds back"):
        rig.sample_rig(np.random.default_rng(0), "general", 640, {"k1": -0.35, "fov_deg": 90.0})


def test_deterministic(tmp_path):
    a = rig.write_rig(tmp_path / "a", 1, "moving", 2, 64, 48, seed=3, supersample=1)
    b = rig.write_rig(tmp_path / "b", 1, "moving", 2, 64, 48, seed=3, supersample=1)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 9 and all((a / p).read_bytes() == (b / p).read_bytes() for p in files)
    truth = json.loads((a / "truth.json").read_text())
    assert truth["motion"] is True and truth["moved"] == ["rig"]


def test_cli_writes_the_layout(tmp_path, capsys):
    out = tmp_path / "rigs"
    assert cli.main(["synth", "rig", "--out", str(out), "--rigs", "1", "--frames", "2", "--width", "160",
                     "--height", "120", "--preset", "parallel", "--seed", "0", "--quiet", "--supersample", "1",
                     "--k1", "-0.1", "--baseline", "0.1,0.2"]) == 0
    assert "wrote 1 rig x 2 frames" in capsys.readouterr().out
    for frame in ("frame_0000", "frame_0001"):
        image = cv2.imread(str(out / "rig_0000" / frame / "left.png"))
        assert image.shape == (120, 160, 3) and (out / "rig_0000" / frame / "right.png").is_file()
    truth = json.loads((out / "rig_0000" / "truth.json").read_text())
    assert truth["preset"] == "parallel" and len(truth["frames"]) == 2 and truth["left"]["D"][0] == -0.1
    assert 0.1 <= truth["rig"]["b"] <= 0.2 and truth["sampled"]["ranges"]["baseline"] == [0.1, 0.2]


def test_cli_help_describes_every_option(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["synth", "rig", "--help"])
    assert exit_.value.code == 0 and "--preset" in capsys.readouterr().out
    parser = next(a for a in cli_synth.build_parser()._actions if a.dest == "dataset").choices["rig"]
    assert parser.description and all(a.help for a in parser._actions if a.option_strings)
    assert {a.dest for a in parser._actions} >= set(cli_synth.RIG_FLAGS) and set(cli_synth.RIG_FLAGS) <= set(rig.COMMON)


@pytest.mark.parametrize("args, message", [(["--frames", "0"], "--frames"), (["--preset", "fisheye"], "--preset"),
                                           (["--baseline", "0.3,0.1"], "--baseline"),
                                           (["--k1", "-0.35", "--fov-deg", "90"], "folds back")])
def test_cli_rejects_bad_options(tmp_path, capsys, args, message):
    argv = ["synth", "rig", "--out", str(tmp_path / "x"), "--width", "160", "--height", "120", "--quiet", *args]
    try:
        code = cli.main(argv)
    except SystemExit as exit_:   # argparse's own errors
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert not (tmp_path / "x" / "rig_0000" / "truth.json").exists()
