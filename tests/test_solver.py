"""model/solver/ and pipeline/matching.py: known rigs recovered, degenerate rigs flagged, bad input reported."""

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from model import camera, solver
from model.parameters import PARAMS
from pipeline import calibrate, matching
from pipeline.sources import cvgl as cvgl_source
from pipeline.synth import cvgl

D = torch.float64
SIZE = (320, 240)


def t64(*values):
    return torch.tensor(values, dtype=D)


def rig_projections(f, roll, pitch, yaw, t, size=SIZE, aspect=1.0, offset=(0.0, 0.0), ratio=1.0):
    """K and the left and right P of a rig: the left camera is W, the right one (focal lengths ratio x the left's)
    rotated by the angles, at t."""
    w, h = size
    pp = (t64((w - 1) / 2 + offset[0]), t64((h - 1) / 2 + offset[1]))
    K = camera.intrinsics_matrix(t64(f), t64(f * aspect), *pp)
    K2 = camera.intrinsics_matrix(t64(ratio * f), t64(ratio * f * aspect), *pp)
    left = camera.camera_projection_matrix(K, t64(0.0), torch.zeros(1, 3, dtype=D))
    right_rot = camera.world_to_optical_rotation(camera.euler_to_rotation(t64(roll), t64(pitch), t64(yaw)))
    return K, left, camera.projection_matrix(K2, right_rot, torch.tensor([t], dtype=D))


def visible(P_left, P_right, X, size=SIZE):
    """Pixels (N,2) in both images of the world points X (1,N,3) that both cameras see."""
    x1, z1 = camera.project_points(P_left, X)
    x2, z2 = camera.project_points(P_right, X)
    w, h = size
    inside = lambda x: (x[..., 0] >= 0) & (x[..., 0] <= w - 1) & (x[..., 1] >= 0) & (x[..., 1] <= h - 1)
    keep = (z1 > 0) & (z2 > 0) & inside(x1) & inside(x2)
    return x1[keep].numpy(), x2[keep].numpy(), keep[0].numpy()


def synthetic_matches(f=220.0, pitch=0.2, t=(0.3, -0.5, 0.1), roll=0.0, yaw=0.0, n=300, noise=0.5, outliers=0.2,
                      seed=0, size=SIZE, **intrinsics):
    """Matches of a scene of points 4-40 m ahead seen by the rig, 0.5 px noise and 20 % random outliers."""
    rng = np.random.default_rng(seed)
    K, P_left, P_right = rig_projections(f, roll, pitch, yaw, t, size, **intrinsics)
    uv = torch.tensor(rng.uniform(0, size, (1, 4 * n, 2)), dtype=D)
    depth = torch.tensor(rng.uniform(4.0, 40.0, (1, 4 * n)), dtype=D)
    X = camera.disparity_to_points(uv, f / depth, K, t64(1.0), t64(0.0), torch.zeros(1, 3, dtype=D))
    x1, x2, _ = visible(P_left, P_right, X, size)
    x1, x2 = x1[:n] + rng.normal(0, noise, (min(n, len(x1)), 2)), x2[:n] + rng.normal(0, noise, (min(n, len(x2)), 2))
    bad = rng.random(len(x1)) < outliers
    x2[bad] = rng.uniform(0, size, (int(bad.sum()), 2))
    return make_matches(x1, x2, size)


def make_matches(x1, x2, size=SIZE):
    config = matching.make_config()
    F, inliers_f, H, inliers_h = matching.robust_models(x1, x2, config)
    return matching.Matches(x1, x2, inliers_f, inliers_h, F, H, size, (len(x1), len(x2)))


def direction_error_deg(result, t):
    est = np.array([result.params[k] for k in ("tx", "ty", "tz")])
    true = np.asarray(t, float)
    return math.degrees(math.acos(np.clip(est @ true / np.linalg.norm(est) / np.linalg.norm(true), -1, 1)))


@pytest.fixture(scope="module")
def general():
    return solver.solve(synthetic_matches())


def test_general_rig_recovers_f_pitch_and_t_direction(general):
    r = general
    assert r.model == "general" and not any(r.flags[k] for k in ("few_matches", "f_unobservable", "t_unobservable"))
    assert r.flags["b_from_prior"] and r.sources["b"] == "prior" and r.sources["fx"] == "geometry"
    # measured: 0.3 % in f, 0.03 deg in pitch, 0.5 deg in t; sigma about 0.7 % and 0.08 deg
    assert abs(r.params["fx"] / 220.0 - 1) < 0.015 and r.params["fy"] == r.params["fx"]
    assert abs(math.degrees(r.params["pitch"] - 0.2)) < 0.2 and abs(math.degrees(r.yaw)) < 0.2
    assert abs(math.degrees(r.roll)) < 0.2
    assert direction_error_deg(r, (0.3, -0.5, 0.1)) < 1.5
    assert abs(r.params["fx"] - 220.0) < 4 * r.sigma["fx"] and abs(r.params["pitch"] - 0.2) < 4 * r.sigma["pitch"]
    assert 0.3 < r.sampson_rms_px < 0.8 and r.inliers > 200        # 0.5 px noise per coordinate
    assert set(r.params) == set(r.sigma) == set(PARAMS) and all(s > 0 for s in r.sigma.values())


def test_result_is_consistent_with_opencv_extrinsics_and_covariance(general):
    r = general
    angles = (t64(r.roll), t64(r.params["pitch"]), t64(r.yaw))
    R, T = camera.rig_to_stereo_extrinsics(*angles, torch.tensor([[r.params[k] for k in ("tx", "ty", "tz")]], dtype=D))
    np.testing.assert_allclose(r.R, R[0].numpy(), atol=1e-9)
    np.testing.assert_allclose(r.T, T[0].numpy(), atol=1e-9)
    assert abs(np.linalg.norm(r.T) - r.params["b"]) < 1e-9                       # |t| = b, metric from the prior
    names = list(r.covariance_names)
    assert r.covariance.shape == (len(names), len(names)) and np.allclose(r.covariance, r.covariance.T)
    assert np.all(np.linalg.eigvalsh(r.covariance) > -1e-9)
    for name in PARAMS:
        assert r.sigma[name] == pytest.approx(math.sqrt(r.covariance[names.index(name), names.index(name)]))


def test_yaw_and_roll_are_recovered():
    """Within 2 sigma, sigma under 0.3 deg (each camera its own f, the 7th degree of freedom of F: yaw 0.42 deg off,
    sigma 0.27; with one f 0.15 deg, sigma 0.2)."""
    r = solver.solve(synthetic_matches(f=260.0, pitch=-0.15, roll=0.05, yaw=-0.08, t=(0.2, -0.6, 0.05), seed=3))
    assert r.model == "general" and abs(r.params["fx"] / 260.0 - 1) < 0.03
    for value, sigma, truth in ((r.params["pitch"], r.sigma["pitch"], -0.15), (r.roll, r.sigma_roll, 0.05),
                                (r.yaw, r.sigma_yaw, -0.08)):
        assert abs(value - truth) < 2 * sigma and math.degrees(sigma) < 0.3


def test_principal_point_and_aspect_when_asked():
    """Two views see the principal point and fy / fx weakly (here sigma ~9 px, ~18 %): fitted when asked, the
    truth inside the posterior, the fixed one carries the prior's sigma."""
    matches = synthetic_matches(f=230.0, pitch=0.3, yaw=0.1, t=(0.4, -0.5, 0.3), noise=0.2, n=500, seed=9,
                                aspect=1.03, offset=(6.0, -4.0))
    fixed = solver.solve(matches)
    assert fixed.sources["px"] == "prior" and fixed.params["px"] == (SIZE[0] - 1) / 2
    assert fixed.sigma["px"] == solver.generic_prior(*SIZE)["px"][1]
    free = solver.solve(matches, config={"fit_principal_point": True, "shared_focal": False})
    assert free.sources["px"] == free.sources["fy"] == "geometry" and free.model == "general"
    for name, truth in (("px", (SIZE[0] - 1) / 2 + 6.0), ("py", (SIZE[1] - 1) / 2 - 4.0)):
        assert free.sigma[name] <= fixed.sigma[name] and abs(free.params[name] - truth) < 3 * free.sigma[name]
    i, j = free.covariance_names.index("fx"), free.covariance_names.index("fy")
    fx, fy, c = free.params["fx"], free.params["fy"], free.covariance
    sigma_log_aspect = math.sqrt(c[i, i] / fx ** 2 + c[j, j] / fy ** 2 - 2 * c[i, j] / (fx * fy))
    # measured 0.32 (0.18 from the Hessian alone): the focal profile's valley moves fy with the refitted aspect
    assert abs(math.log(fy / fx / 1.03)) < 3 * sigma_log_aspect and sigma_log_aspect < 0.4


def test_rectified_rig_reports_f_from_the_prior():
    """R = I, t along x: F = [t]x does not depend on f; the result says so and carries the prior's f and sigma."""
    matches = synthetic_matches(pitch=0.0, t=(0.0, -0.5, 0.0), seed=1)
    r = solver.solve(matches, prior={"fx": (250.0, 25.0)})
    assert r.model == "general" and r.flags["f_unobservable"] and r.sources["fx"] == "prior"
    assert r.params["fx"] == 250.0 and r.sigma["fx"] == 25.0 and r.params["fy"] == 250.0
    # with f free, t's forward part trades off against f (R = I): looser than the general rig, inside its sigma
    assert abs(math.degrees(r.params["pitch"])) < 0.1 and direction_error_deg(r, (0, -1, 0)) < 2.5
    assert abs(r.params["tx"]) < 3 * r.sigma["tx"] and abs(r.params["tz"]) < 3 * r.sigma["tz"]
    generic = solver.solve(matches)                                               # no network: the weak prior's f
    assert generic.flags["f_unobservable"] and generic.params["fx"] == solver.generic_prior(*SIZE)["fx"][0]


def test_pure_rotation_is_flagged_and_gives_f_and_rotation():
    r = solver.solve(synthetic_matches(f=240.0, pitch=0.25, yaw=0.1, t=(0.0, -1e-5, 0.0), seed=2))
    assert r.model == "rotation" and r.flags["t_unobservable"] and r.flags["d_from_prior"]
    assert abs(r.params["fx"] / 240.0 - 1) < 0.02 and not r.flags["f_unobservable"]
    assert abs(math.degrees(r.params["pitch"] - 0.25)) < 0.2 and abs(math.degrees(r.yaw - 0.1)) < 0.2
    prior = solver.generic_prior(*SIZE)
    assert direction_error_deg(r, [prior[k][0] for k in ("tx", "ty", "tz")]) < 1e-6   # t: the prior's
    assert r.gric["rotation"] < r.gric["general"]


def test_too_few_matches_return_the_prior_flagged():
    matches = synthetic_matches(n=12, outliers=0.0)
    r = solver.solve(matches, prior={"fx": (300.0, 30.0), "pitch": (0.1, 0.05)})
    assert r.model == "prior" and r.flags["few_matches"] and r.inliers == 0
    assert r.params["fx"] == 300.0 and r.sigma["fx"] == 30.0 and r.params["pitch"] == 0.1
    assert all(math.isfinite(s) and s > 0 for s in r.sigma.values())


def test_prior_is_fused_by_precision():
    """MAP fusion: where the data see f weakly, the prior's precision adds to theirs and pulls the value."""
    weak = synthetic_matches(pitch=0.03, t=(0.1, -0.5, 0.05), seed=4)          # nearly rectified: f poorly seen
    wide = solver.solve(weak, prior={"fx": (220.0, 2200.0)})
    tight = solver.solve(weak, prior={"fx": (198.0, 22.0)})
    assert not tight.flags["f_unobservable"] and wide.sigma["fx"] > 8.0        # the data alone: about 15 px
    precision = 1 / wide.sigma["fx"] ** 2 + 1 / 22.0 ** 2
    assert 1 / tight.sigma["fx"] ** 2 == pytest.approx(precision, rel=0.25)
    fused = (wide.params["fx"] / wide.sigma["fx"] ** 2 + 198.0 / 22.0 ** 2) / precision
    assert abs(tight.params["fx"] - fused) < 0.3 * tight.sigma["fx"]
    strong = synthetic_matches(pitch=0.3, t=(0.3, -0.5, 0.2), seed=5)
    low, high = (solver.solve(strong, prior={"fx": (mu, 22.0)}) for mu in (198.0, 242.0))
    assert abs(high.params["fx"] - low.params["fx"]) < 3.0 and low.sigma["fx"] < 5.0


def street_points(rng, walls: int) -> tuple[np.ndarray, np.ndarray]:
    """W points of a street: 1500 on the road 1.5 m below the left camera, 3-30 m ahead, and `walls` on two
    facades 7 m to either side."""
    road = np.column_stack([rng.uniform(3, 30, 1500), rng.uniform(-8, 8, 1500), np.full(1500, -1.5)])
    return road, np.column_stack([rng.uniform(5, 60, walls), rng.choice([-7.0, 7.0], walls),
                                  rng.uniform(-1.5, 8, walls)])


def seen_pixels(P_left, P_right, points: np.ndarray, rng, noise: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """The pixels of the W points (N,3) both cameras see, with `noise` px of Gaussian noise."""
    x1, x2, _ = visible(P_left, P_right, torch.tensor(points[None], dtype=D))
    return x1 + rng.normal(0, noise, x1.shape), x2 + rng.normal(0, noise, x2.shape)


def test_d_of_a_road_pixel_from_triangulated_road_points():
    f, pitch, t = 230.0, 0.12, (0.4, -0.5, 0.2)
    rng = np.random.default_rng(6)
    K, P_left, P_right = rig_projections(f, 0.0, pitch, 0.0, t)
    x1, x2 = seen_pixels(P_left, P_right, np.concatenate(street_points(rng, 400)), rng)
    target = torch.tensor([[[9.0, -1.0, -1.5]]], dtype=D)                          # a road point 9 m ahead
    ref, depth = camera.project_points(P_right, target)
    d_true = f * np.linalg.norm(t) / float(depth)
    r = solver.solve(make_matches(x1, x2), reference_pixels=ref[0].numpy())
    assert r.model == "general" and not r.flags["d_from_prior"] and r.sources["d"] == "triangulation"
    assert abs(r.params["d"] / d_true - 1) < 0.03 and r.d_all[0] == r.params["d"]
    assert abs(r.params["d"] - d_true) < 4 * r.sigma["d"]


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (1b3bf77 still ran over); run by hand (make test-slow)
def test_a_scene_that_is_mostly_one_plane_is_flagged():
    """Road points only: f, R and t are a one-parameter family there (the flag); road and walls: no flag."""
    f, pitch, t = 230.0, 0.12, (0.4, -0.5, 0.2)
    rng = np.random.default_rng(6)
    _, P_left, P_right = rig_projections(f, 0.0, pitch, 0.0, t)
    road, walls = street_points(rng, 600)
    flagged = {}
    for name, points in (("road", road), ("road and walls", np.concatenate([road[:300], walls]))):
        x1, x2 = seen_pixels(P_left, P_right, points, rng)
        flagged[name] = solver.solve(make_matches(x1, x2)).flags["plane_dominant"]
    assert flagged == {"road": True, "road and walls": False}
    assert solver.prior_result(solver.generic_prior(*SIZE), *SIZE).flags["plane_dominant"] is False


def test_a_disparity_that_is_not_positive_is_the_priors(monkeypatch):
    refs = np.array([[160.0, 200.0], [60.0, 200.0]])
    # the further pixel's d -0.3: "behind the camera"
    monkeypatch.setattr(solver.disparity, "_other_disparity", lambda fit, plan, config: (-0.3, 0.01))
    r = solver.solve(synthetic_matches(), prior={"d": (12.0, 3.0)}, reference_pixels=refs)
    assert r.d_all[1] == 12.0 and r.sigma_d_all[1] == 3.0 and r.d_all[0] > 0


def test_focal_from_rotation_homography_is_exact():
    K = camera.intrinsics_matrix(t64(180.0), t64(180.0), t64(159.5), t64(119.5))
    R = camera.axis_angle_to_rotation(torch.tensor([[0.15, -0.2, 0.05]], dtype=D))
    f, R_est = solver.focal_from_rotation_homography(camera.rotation_homography(K, R)[0].numpy() * 3.0,
                                                     np.array([159.5, 119.5]), 320)
    assert abs(f / 180.0 - 1) < 0.002 and np.allclose(R_est, R[0].numpy(), atol=2e-3)


def test_gric_prefers_the_simpler_model_when_both_fit():
    rng = np.random.default_rng(0)
    e2_f, e2_h = rng.chisquare(1, 200), rng.chisquare(2, 200)                    # both fit: noise only
    assert solver.gric(e2_h, 1.0, 2, 4) < solver.gric(e2_f, 1.0, 3, 6)
    assert solver.gric(e2_h + 50.0, 1.0, 2, 4) > solver.gric(e2_f, 1.0, 3, 6)     # parallax the H cannot fit


def test_bad_settings_and_priors_are_named():
    matches = synthetic_matches(n=40)
    with pytest.raises(ValueError, match=r"unknown \[solver\] key\(s\) 'los' \(did you mean 'loss'\?\)"):
        solver.solve(matches, config={"los": "huber"})
    with pytest.raises(ValueError, match=r"\[solver\] loss: must be one of cauchy, huber, got 'l1'"):
        solver.solve(matches, config={"loss": "l1"})
    with pytest.raises(ValueError, match=r"unknown prior key\(s\) 'focal'"):
        solver.solve(matches, prior={"focal": (200.0, 20.0)})
    with pytest.raises(ValueError, match="prior 'fx': need a finite mu and a sigma > 0"):
        solver.solve(matches, prior={"fx": (200.0, 0.0)})
    with pytest.raises(ValueError, match="reference_pixels must be finite"):
        solver.solve(matches, reference_pixels=[[np.nan, 3.0]])
    with pytest.raises(ValueError, match=r"unknown \[matching\] key\(s\) 'ratio_test'"):
        matching.make_config({"ratio_test": 0.7})


def test_bad_images_give_clear_errors_or_flagged_results():
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 1.5)
    with pytest.raises(ValueError, match="the images differ in size: left 320x240, right 160x240"):
        matching.match_pair(texture, texture[:, :160])
    with pytest.raises(ValueError, match="left image: expected an image array"):
        matching.match_pair(np.zeros(5), texture)
    blank = solver.solve(matching.match_pair(np.zeros((240, 320), np.uint8), texture))
    assert blank.model == "prior" and blank.flags["few_matches"]
    same = solver.solve(matching.match_pair(texture, texture.copy()))             # no parallax, no rotation
    assert same.model == "rotation" and same.flags["t_unobservable"] and same.flags["f_unobservable"]
    assert abs(same.params["pitch"]) < 1e-3 and same.params["fx"] == solver.generic_prior(320, 240)["fx"][0]


def test_rendered_pair_end_to_end(tmp_path):
    """A rendered CVGL rig (240 px) through SIFT matching and the solver, against its params.txt."""
    folder = cvgl.write_episode(tmp_path, "Town01", 0, 1, 240, seed=5, overrides={"right_pitch_deg": -12.0})
    left, right = (cv2.imread(str(folder / f"{side}RGB_000000.png")) for side in ("Left", "Right"))
    p = cvgl_source.parse_params(folder / "params.txt")
    t_true, pitch_true = camera.carla_to_world(torch.tensor([[p["x"], p["y"], p["z"]]], dtype=D), t64(p["pitch"]))
    f_true = float(camera.horizontal_fov_to_focal(t64(math.radians(p["fov"])), t64(240.0)))
    depth = np.load(folder / "RightDepth_000000.npy")
    ref = (71, 203)                                                               # a road pixel of the right image
    d_true = f_true * float(t_true.norm()) / float(depth[ref[1], ref[0]])
    matches = matching.match_pair(left, right)
    r = solver.solve(matches, reference_pixels=[ref])
    assert len(matches) > 60 and r.model == "general"
    assert abs(r.params["d"] / d_true - 1) < 0.03                                  # measured 0.6 %
    assert abs(r.params["fx"] / f_true - 1) < 0.03
    assert abs(math.degrees(r.params["pitch"] - float(pitch_true))) < 0.3
    assert direction_error_deg(r, t_true[0].numpy()) < 3.0


def test_a_wrong_side_fit_does_not_set_the_noise_of_the_stated_side_s_fit(tmp_path):
    """A 160 px render (34 matches, most on one plane, pitch 27 deg) whose free fit puts the right camera on the
    left: on main its residuals (1.4 px against the matches' own 0.4 px) set the noise under which the stated
    side's refit chose f 615 px for a true 127.5, sigma 49, unflagged (bench/reliability_calibrate.py's last
    silent wrong result). The side is now settled at the matches' noise: f 135 +- 21, the truth inside 1 sigma."""
    folder = cvgl.write_episode(tmp_path, "Town03", 2, 1, 160, seed=5)
    left, right = (cv2.imread(str(folder / f"{side}RGB_000000.png")) for side in ("Left", "Right"))
    p = cvgl_source.parse_params(folder / "params.txt")
    _, pitch_true = camera.carla_to_world(torch.tensor([[p["x"], p["y"], p["z"]]], dtype=D), t64(p["pitch"]))
    f_true = float(camera.horizontal_fov_to_focal(t64(math.radians(p["fov"])), t64(160.0)))
    r = solver.solve(matching.match_pair(left, right))
    assert r.model == "general" and abs(r.params["fx"] - f_true) < 1.5 * r.sigma["fx"], (r.params["fx"], r.sigma["fx"])
    assert abs(r.params["fx"] / f_true - 1) < 0.15 and abs(math.degrees(r.params["pitch"] - float(pitch_true))) < 3.0


def test_exact_correspondences_give_the_exact_rig():
    """No noise, no outliers: the fit lands on the truth (a half-pixel slip anywhere would show)."""
    r = solver.solve(synthetic_matches(f=210.0, pitch=-0.25, roll=0.02, yaw=0.04, t=(0.5, -0.4, 0.3), noise=0.0,
                                       outliers=0.0, seed=7))
    assert r.sampson_rms_px < 1e-3 and r.model == "general"
    assert abs(r.params["fx"] / 210.0 - 1) < 2e-4
    for value, truth in ((r.params["pitch"], -0.25), (r.roll, 0.02), (r.yaw, 0.04)):
        assert abs(value - truth) < 1e-4
    assert direction_error_deg(r, (0.5, -0.4, 0.3)) < 0.02


def test_repeated_keypoints_give_no_model_not_an_error():
    """A 48 px render's 13 matches, most of them one keypoint at several SIFT orientations: USAC asserts there.

    That is the pair's lack of a model (the solver flags few matches), not the end of `pipeline calibrate`'s run.
    """
    x1 = np.array([[12.58, 36.91], [14.34, 26.22], [20.0, 25.42], [29.53, 22.97], [35.38, 26.18], [43.41, 30.33],
                   [62.58, 28.25], [62.58, 28.25], [62.58, 28.25], [66.13, 39.7], [66.43, 21.22], [76.49, 21.33],
                   [76.49, 21.33]])
    x2 = np.array([[70.39, 42.74], [15.88, 18.0], [21.78, 18.77], [28.88, 15.72], [32.87, 17.96], [23.56, 30.49],
                   [61.72, 22.18], [61.72, 22.18], [61.72, 22.18], [63.53, 34.95], [65.73, 13.31], [75.76, 14.05],
                   [75.76, 14.05]])
    F, inliers_f, H, inliers_h = matching.robust_models(x1, x2, matching.make_config())
    assert F is None and not inliers_f.any() and inliers_f.shape == (13,)
    result = solver.solve(make_matches(x1, x2, (85, 48)))
    assert result.model == "prior" and result.flags["few_matches"]


def test_prior_only_result_has_one_baseline():
    """With nothing to fit the result is the prior; a network's b and t heads disagree (|t| != b), a calibration
    does not: t keeps the prior's direction at the prior's b, and calibration.json validates."""
    prior = {"b": (0.64, 0.05), "tx": (0.24, 0.1), "ty": (-0.5, 0.1), "tz": (0.1, 0.1)}
    result = solver.solve(make_matches(np.zeros((0, 2)), np.zeros((0, 2)), (48, 48)), prior)
    t = np.array([result.params[k] for k in ("tx", "ty", "tz")])
    assert result.model == "prior" and result.flags["few_matches"]
    assert np.linalg.norm(t) == pytest.approx(0.64, rel=1e-12)
    assert t / np.linalg.norm(t) == pytest.approx(np.array([0.24, -0.5, 0.1]) / np.linalg.norm([0.24, -0.5, 0.1]))
    assert result.T / np.linalg.norm(result.T) == pytest.approx(-result.R @ np.array(camera.FLU_TO_OPTICAL) @ t / 0.64)
    calibrate.to_calibration(result, (48, 48), [(10.0, 40.0)]).validate()


def test_an_essential_fit_that_opencv_refuses_costs_a_start_not_the_solve(monkeypatch):
    """USAC's assertion inside findEssentialMat (degenerate sets) drops that focal start; the solve goes on."""
    def refuse(*args, **kwargs):
        raise cv2.error("(-215:Assertion failed) !model.empty() in function 'setModelParameters'")

    monkeypatch.setattr(solver.starts.cv2, "findEssentialMat", refuse)
    result = solver.solve(synthetic_matches())
    assert result.model == "general" and abs(result.params["fx"] / 220.0 - 1) < 0.015


def test_swapped_images_keep_the_side_their_matches_show():
    """Images given RIGHT LEFT: the matches put the 'right' camera clearly on the left; the solver keeps that fit
    (Calibration.validate then reports the swap) rather than forcing the stated side onto it."""
    m = synthetic_matches()
    swapped = solver.solve(make_matches(m.x2, m.x1))
    assert swapped.params["ty"] > 0 and not swapped.flags["side_from_order"]
    assert not solver.solve(m).flags["side_from_order"]


def test_a_fit_the_matches_cannot_place_takes_the_stated_side():
    """A baseline almost along the optical axis, 0.7 deg onto the wrong side: the data cannot tell the sides apart
    (within side_evidence), so the order LEFT RIGHT decides and says so; without right_of_left the fit stays."""
    t = (0.6, 0.0075, 0.1)
    free = solver.solve(synthetic_matches(t=t), config={"right_of_left": False})
    assert free.params["ty"] > 0 and not free.flags["side_from_order"]
    sided = solver.solve(synthetic_matches(t=t))
    assert sided.flags["side_from_order"] and sided.params["ty"] < 0
    # the rest of the fit hardly moves: f and pitch within their sigma of the free fit's
    assert abs(sided.params["fx"] - free.params["fx"]) < free.sigma["fx"]
    assert abs(sided.params["pitch"] - free.params["pitch"]) < free.sigma["pitch"]


def _texture(seed=0, size=(240, 320)):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.integers(0, 255, size, dtype=np.uint8), (0, 0), 1.5)


def test_dense_matches_follow_a_known_homography():
    """The right image is the left one warped by H (right ~ H left); derotated by an H off by 2 px and 0.5 %,
    DIS's flow takes the rest: every dense match lands where H puts it (measured: 0.037 px RMS, 0.16 px at most)."""
    left = _texture()
    H = np.array([[1.02, 0.01, 6.0], [-0.005, 0.99, -4.0], [2e-5, -1e-5, 1.0]])
    right = cv2.warpPerspective(left, H, (320, 240), flags=cv2.INTER_LINEAR)
    near = np.diag([1.005, 1.0, 1.0]) @ H + np.array([[0, 0, 2.0], [0, 0, -2.0], [0, 0, 0]])
    x1, x2 = matching.dense_matches(left, right, near, matching.make_config())
    assert len(x1) > 600     # of a 40 x 30 grid, the 70 % most textured, less the border
    h = np.c_[x1, np.ones(len(x1))] @ H.T
    err = np.linalg.norm(x2 - h[:, :2] / h[:, 2:], axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.06 and np.max(err) < 0.3
    assert len(matching.dense_matches(np.zeros_like(left), right, near, matching.make_config())[0]) == 0


def test_dense_rows_come_only_with_a_derotation_after_sifts():
    left = _texture(1)
    right = cv2.warpAffine(left, np.float32([[1, 0, -5], [0, 1, 0]]), (320, 240))
    sift = matching.match_pair(left, right)
    assert sift.dense == 0
    both = matching.densify(left, right, sift, None, np.eye(3))
    assert both.dense > 300 and len(both) == len(sift) + both.dense
    assert np.array_equal(both.x1[:len(sift)], sift.x1) and np.array_equal(both.x2[:len(sift)], sift.x2)
    again = matching.densify(left, right, both, None, np.eye(3))      # dense rows replaced, not added
    assert len(again) == len(both)
    assert matching.densify(left, right, sift, {"dense_grid": 0}, np.eye(3)).dense == 0


def test_dense_rows_weigh_dense_weight_each():
    """The same matches marked dense: the data weigh dense_weight as much, so the posterior's sigma of f grows by
    1 / sqrt of it (the weak generic prior hardly counts)."""
    m = synthetic_matches(outliers=0.0)
    dense = matching.Matches(m.x1, m.x2, m.inliers_f, m.inliers_h, m.F, m.H, m.size, m.keypoints, len(m.x1))
    local = {"profile_offsets": ()}   # the posterior's sigma, which the weight scales (the profile's need not)
    sift, weighed = solver.solve(m, config=local), solver.solve(dense, config=local)
    assert abs(weighed.params["fx"] / sift.params["fx"] - 1) < 0.005                # measured 0.24 %
    expected = solver.DEFAULTS["dense_weight"] ** -0.5
    assert weighed.sigma["fx"] / sift.sigma["fx"] == pytest.approx(expected, rel=0.01)


def test_the_plane_share_is_judged_on_sifts_matches():
    """Road and walls from SIFT, many more road points from the dense grid: not plane-dominant (the grid covers
    the road in every street scene); the same rows all from SIFT: flagged."""
    f, pitch, t = 230.0, 0.12, (0.4, -0.5, 0.2)
    rng = np.random.default_rng(6)
    _, P_left, P_right = rig_projections(f, 0.0, pitch, 0.0, t)
    road, walls = street_points(rng, 1500)
    x1, x2 = seen_pixels(P_left, P_right, np.concatenate([road[:150], walls[:150]]), rng)
    d1, d2 = seen_pixels(P_left, P_right, road[150:], rng)
    m = make_matches(np.concatenate([x1, d1]), np.concatenate([x2, d2]))
    assert solver.solve(m).flags["plane_dominant"]
    marked = matching.Matches(m.x1, m.x2, m.inliers_f, m.inliers_h, m.F, m.H, m.size, m.keypoints, len(d1))
    assert not solver.solve(marked).flags["plane_dominant"]


def test_prior_rotation_homography_maps_the_far_scene_as_opencv_projects_it():
    """H of a prior (pitch, yaw, roll, fx != fy) against cv2.projectPoints of points 1e6 m away: the same pixels."""
    prior = {"fx": (250.0, 1.0), "fy": (260.0, 1.0), "px": (161.0, 1.0), "py": (118.0, 1.0), "pitch": (0.3, 0.1),
             "yaw": (-0.05, 0.1), "roll": (0.02, 0.1), "tx": (0.2, 0.1), "ty": (-0.5, 0.1), "tz": (0.1, 0.1)}
    H = solver.prior_rotation_homography(prior, *SIZE)
    K = np.array([[250.0, 0, 161.0], [0, 260.0, 118.0], [0, 0, 1]])
    R, T = camera.rig_to_stereo_extrinsics(t64(0.02), t64(0.3), t64(-0.05), torch.tensor([[0.2, -0.5, 0.1]], dtype=D))
    rays = np.random.default_rng(3).uniform([-0.5, -0.4, 1.0], [0.5, 0.4, 1.0], (50, 3))     # left optical frame
    x1 = cv2.projectPoints(rays * 1e6, np.zeros(3), np.zeros(3), K, None)[0].reshape(-1, 2)
    x2 = cv2.projectPoints(rays * 1e6, cv2.Rodrigues(R[0].numpy())[0], T[0].numpy(), K, None)[0].reshape(-1, 2)
    mapped = cv2.perspectiveTransform(x1.reshape(-1, 1, 2), H).reshape(-1, 2)
    assert np.abs(mapped - x2).max() < 1e-3      # the baseline at 1e6 m: 1e-4 px


def test_calibrate_derotates_the_dense_rows_by_the_networks_rotation(monkeypatch, tmp_path):
    """The prior's fit: dense rows derotated by the network prior's K R K^-1; the geometry-only fit: SIFT's alone."""
    left = _texture(2)
    right = cv2.warpAffine(left, np.float32([[1, 0, -6], [0, 1, 2]]), (320, 240))
    paths = []
    for name, image in (("left.png", left), ("right.png", right)):
        cv2.imwrite(str(tmp_path / name), image)
        paths.append(tmp_path / name)
    network = {**solver.generic_prior(*SIZE), "pitch": (0.1, 0.05)}
    seen = []
    real = matching.densify
    monkeypatch.setattr(matching, "densify", lambda *a: seen.append(a[4]) or real(*a))
    solved = []
    real_solve = solver.solve
    monkeypatch.setattr(solver, "solve", lambda m, p, *a: solved.append((m.dense, p is None)) or real_solve(m, p, *a))
    pair = calibrate.Pair("p", paths[0], paths[1])
    calibrate.calibrate_pair(pair, lambda l, r: network, calibrate.make_config({}), tmp_path / "out")
    assert len(seen) == 1 and np.allclose(seen[0], solver.prior_rotation_homography(network, *SIZE))
    assert solved[0] == (0, True) and solved[1][0] > 0 and not solved[1][1]


def _quadrants(x):
    """The four blocks of the jackknife, computed here: halves at the median u, each at its median v."""
    left = x[:, 0] <= np.median(x[:, 0])
    return [half & (x[:, 1] <= np.median(x[half, 1])) for half in (left, ~left)] + \
           [half & (x[:, 1] > np.median(x[half, 1])) for half in (left, ~left)]


def test_spatial_blocks_are_the_quadrants_at_the_medians():
    u, v = np.meshgrid(np.arange(20.0), np.arange(16.0))
    x = np.stack([u.ravel() * 16 + 0.1 * v.ravel(), v.ravel() * 15 + 0.1 * u.ravel()], -1)   # no ties
    blocks = solver._spatial_blocks(x, 4)
    assert sorted(np.concatenate(blocks).tolist()) == list(range(len(x))) and {len(b) for b in blocks} == {80}
    assert sorted(sorted(b.tolist()) for b in blocks) == sorted(sorted(np.flatnonzero(q).tolist()) for q in _quadrants(x))
    assert len(solver._spatial_blocks(x, 8)) == 8 and len(solver._spatial_blocks(x, 1)) == 1
    with pytest.raises(ValueError, match="jackknife_blocks: must be 0, 1 or a power of two, got 3"):
        solver.make_config({"jackknife_blocks": 3})


@pytest.mark.parametrize("seed", [0, 3])
def test_sigma_is_at_least_the_delete_a_block_jackknifes(seed):
    """One quarter of the image matched 2 px worse than the rest (blur, fog): the noise estimate and the
    posterior follow the good three quarters; leaving each quarter out in turn (solve on the rest, here) shows
    how far the fit moves. sigma = max(posterior's, jackknife's); measured within 2-4 % of these re-solves (the
    solver continues its own fit instead of starting afresh)."""
    clean = synthetic_matches(n=120, noise=0.3, outliers=0.0, seed=seed)
    rng = np.random.default_rng(10 + seed)
    worse = _quadrants(clean.x1)[0]
    x2 = clean.x2.copy()
    x2[worse] += rng.normal(0.0, 2.0, (int(worse.sum()), 2))
    m = replace(make_matches(clean.x1, x2), inliers_f=np.ones(len(x2), bool))   # all fitted: blocks over all
    config = {"noise_px": 0.3}
    posterior = solver.solve(m, config={**config, "jackknife_blocks": 0})
    reported = solver.solve(m, config=config)
    rest = [solver.solve(replace(m, x1=m.x1[~q], x2=m.x2[~q], inliers_f=m.inliers_f[~q], inliers_h=m.inliers_h[~q]),
                         config={**config, "jackknife_blocks": 0}) for q in _quadrants(m.x1)]
    for name in ("fx", "pitch"):
        v = np.array([r.params[name] for r in rest])
        jackknife = math.sqrt(3 / 4 * ((v - v.mean()) ** 2).sum())
        assert name != "fx" or jackknife > 1.15 * posterior.sigma[name]
        assert reported.sigma[name] == pytest.approx(max(jackknife, posterior.sigma[name]), rel=0.05)
    # the same fit; d alone moves (by 0.2 % at seed 3): it is fused with its prior by its variance, widened here
    assert {k: v for k, v in reported.params.items() if k != "d"} == {k: v for k, v in posterior.params.items()
                                                                      if k != "d"}
    assert reported.params["d"] == pytest.approx(posterior.params["d"], rel=0.01)


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (703 s at 1b3bf77); run by hand (make test-slow)
def test_a_fit_far_outside_the_priors_f_takes_the_priors_f_and_its_sigma():
    """Matches that fix f = 220 against a prior of 110 +- 11 (6.9 sigma in log f): prior_conflict. f is the
    prior's; R, t are fitted at it, and f's sigma carried into them, as solves with f pinned at 110 and at
    110 e^(+-0.1) give them."""
    m = synthetic_matches(noise=0.3, outliers=0.0, seed=6)
    config = {"jackknife_blocks": 0, "noise_px": 0.3}   # one whitening for all the solves compared
    free = solver.solve(m, prior={"fx": (110.0, 11.0)}, config={**config, "prior_conflict": 1e9})
    assert not free.flags["prior_conflict"] and abs(free.params["fx"] / 220.0 - 1) < 0.05
    r = solver.solve(m, prior={"fx": (110.0, 11.0)}, config=config)
    assert r.flags["prior_conflict"] and r.flags["f_unobservable"] and r.sources["fx"] == "prior"
    assert (r.params["fx"], r.sigma["fx"]) == (110.0, 11.0)
    pinned = {k: solver.solve(m, prior={"fx": (110.0 * k, 1e-4 * 110.0 * k)}, config=config)
              for k in (1.0, math.exp(0.1), math.exp(-0.1))}
    # measured: pitch 5.5e-5 rad apart (0.06 of the pinned fit's sigma), sigma 1.7 % apart
    assert r.params["pitch"] == pytest.approx(pinned[1.0].params["pitch"], abs=1e-4)
    spread = (pinned[math.exp(0.1)].params["pitch"] - pinned[math.exp(-0.1)].params["pitch"]) / 2
    assert abs(spread) > 5 * pinned[1.0].sigma["pitch"]
    assert r.sigma["pitch"] == pytest.approx(math.hypot(pinned[1.0].sigma["pitch"], spread), rel=0.03)


LENSES = {"left": -0.2, "right": -0.1}   # OpenCV k1 of each camera (k2 = 0): different, so a swap shows


def distorted_matches(f=400.0, pitch=0.2, t=(0.3, -0.5, 0.1), n=400, noise=0.3, outliers=0.2, seed=1, size=SIZE):
    """synthetic_matches' rig with OpenCV's radial distortion x_d = x (1 + k1 r^2) (LENSES) applied to each
    camera's pixels (normalised by its K), the scene spread beyond the image so that the barrel lens fills it."""
    rng = np.random.default_rng(seed)
    K, P_left, P_right = rig_projections(f, 0.0, pitch, 0.0, t, size)
    w, h = size
    uv = torch.tensor(rng.uniform((-0.3 * w, -0.3 * h), (1.3 * w, 1.3 * h), (1, 8 * n, 2)), dtype=D)
    depth = torch.tensor(rng.uniform(4.0, 40.0, (1, 8 * n)), dtype=D)
    X = camera.disparity_to_points(uv, f / depth, K, t64(1.0), t64(0.0), torch.zeros(1, 3, dtype=D))
    centre, focal = K[0, :2, 2].numpy(), np.diag(K[0].numpy())[:2]

    def distorted(P, k1):
        x, z = camera.project_points(P, X)
        xn = (x[0].numpy() - centre) / focal
        return centre + focal * xn * (1.0 + k1 * (xn ** 2).sum(-1, keepdims=True)), z[0].numpy()

    (x1, z1), (x2, z2) = distorted(P_left, LENSES["left"]), distorted(P_right, LENSES["right"])
    inside = lambda x: (x >= 0).all(1) & (x <= np.array(size) - 1).all(1)
    keep = (z1 > 0) & (z2 > 0) & inside(x1) & inside(x2)
    x1, x2 = x1[keep][:n], x2[keep][:n]
    x1, x2 = x1 + rng.normal(0, noise, x1.shape), x2 + rng.normal(0, noise, x2.shape)
    bad = rng.random(len(x1)) < outliers
    x2[bad] = rng.uniform(0, size, (int(bad.sum()), 2))
    return make_matches(x1, x2, size)


def test_fitted_distortion_reaches_the_result_in_opencvs_model():
    """k1 of a distorted rig (f = 400 px: the corner at normalised radius 0.5, 10 px of distortion there): the
    fitted one-term division lens read as OpenCV's (k1, k2) at the corner's radius. Measured over seeds 0-5: k1
    within 0.027 of the truth (the one-term division curve itself reads ~0.014 more negative at this field of
    view), sigma_k1 0.011-0.015; OpenCV's curve with the fitted (k1, k2) within 0.7 px of the truth's to the
    corner (0.24 / 0.41 px here; without the conversion, (l1, 0), 1.2 px on the left)."""
    matches = distorted_matches()
    r = solver.solve(matches, config={"distortion": "k1", "profile_offsets": (), "jackknife_blocks": 0})
    d = r.distortion
    assert d["fitted"] and r.flags["distortion_fixed"] is False and r.model == "general"
    radius = np.linspace(0.0, 200.0 / 400.0, 50)                  # to the corner, normalised by the true f
    for eye, k1 in LENSES.items():
        assert abs(d[eye][0] - k1) < 0.035, (eye, d[eye])         # measured 0.023 (left), 0.014 (right)
        assert 0.0 < d[f"sigma_{eye}"][0] < 0.03 and abs(d[eye][0] - k1) < 3 * d[f"sigma_{eye}"][0]
        fitted = cv2.projectPoints(np.c_[radius, np.zeros(50), np.ones(50)], np.zeros(3), np.zeros(3),
                                   np.diag([400.0, 400.0, 1.0]), np.array([*d[eye], 0.0, 0.0, 0.0]))[0][:, 0, 0]
        assert np.abs(fitted - 400.0 * radius * (1.0 + k1 * radius ** 2)).max() < 0.6, eye
    # calibration.json's distortion: cv2's 5-vectors, p1 = p2 = k3 = 0
    cal = calibrate.to_calibration(r, SIZE, [(10.0, 40.0)])
    assert cal.distortion["left"] == [*d["left"], 0.0, 0.0, 0.0] and cal.flags["distortion_fixed"] is False
    assert cal.distortion["sigma_right"][:2] == d["sigma_right"]


def test_distortion_held_at_zero_is_flagged(general):
    for r in (general, solver.prior_result(solver.generic_prior(*SIZE), *SIZE)):
        assert r.flags["distortion_fixed"] is True and r.distortion["fitted"] is False
        assert r.distortion["left"] == r.distortion["right"] == [0.0, 0.0]
        assert calibrate.to_calibration(r, SIZE, [(10.0, 40.0)]).distortion is None


@pytest.mark.slow   # the suite's 10 minutes on 2 cores (703 s at 1b3bf77); run by hand (make test-slow)
def test_auto_distortion_fits_a_wide_barrel_lens_and_leaves_a_pinhole_alone():
    """auto: a wide rig (f = 220 px, FoV 72 deg) with k1 -0.2 / -0.1 gets both lenses (measured fx 0.8 % off, k1
    within 0.015; held at 0: fx 26 % off); an undistorted rig's fit is exactly the one without a lens model (BIC's
    price not paid)."""
    fast = {"distortion": "auto", "profile_offsets": (), "jackknife_blocks": 0}
    r = solver.solve(distorted_matches(f=220.0, seed=1), config=fast)
    assert not r.flags["distortion_fixed"] and abs(r.params["fx"] / 220.0 - 1) < 0.02
    for eye, k1 in LENSES.items():
        assert abs(r.distortion[eye][0] - k1) < 0.025, (eye, r.distortion[eye])
    plain = solver.solve(synthetic_matches(seed=1), config=fast)
    held = solver.solve(synthetic_matches(seed=1), config={**fast, "distortion": "off"})
    assert plain.flags["distortion_fixed"] and plain.params["fx"] == held.params["fx"]


def _opencv_matches(d1: np.ndarray, d2: np.ndarray, ratio: float) -> set:
    """The oracle: cv2.BFMatcher's two nearest neighbours, Lowe's ratio test and the mutual check."""
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = [(m.queryIdx, m.trainIdx) for m, n in matcher.knnMatch(d1, d2, k=2) if m.distance < ratio * n.distance]
    backward = {m[0].queryIdx: m[0].trainIdx for m in matcher.knnMatch(d2, d1, k=1)}
    return {(i, j) for i, j in pairs if backward[j] == i}


def test_descriptor_matches_are_opencvs_brute_force_ones(monkeypatch):
    skimage = pytest.importorskip("skimage.data")
    left, right, _ = skimage.stereo_motorcycle()
    features = [matching.sift_features(matching.to_gray(image[:, :, ::-1], "image"), matching.DEFAULTS)[1]
                for image in (left, right)]
    monkeypatch.setattr(matching, "MATCH_BLOCK", 700)   # several blocks of rows, the last a short one
    ours = {tuple(p) for p in matching.match_descriptors(*features, 0.8, True).tolist()}
    assert len(features[0]) > 2000 and len(ours) > 500
    assert ours == _opencv_matches(*features, 0.8)


def test_each_camera_its_own_focal_length():
    """A nearly parallel rig whose right camera's f is 3 % longer: per_camera_focal fits the ratio within 2 sigma
    of 1.03 (measured 1.0302 +- 0.0011) and f within 2 sigma of the truth; one f for both cameras (the default)
    misfits the vertical disparity's gradient and takes f beyond the generic band's top (1222 px for 220, the band
    ends at 1215), where the matches' cost is still falling: flagged f_unobservable, f the prior's, not a
    measurement. Twin cameras get a ratio of 1 within its sigma; a stated ratio (--focal-ratio) turns it on by
    itself."""
    rig = dict(n=400, noise=0.3, seed=2, pitch=0.01, roll=0.005, yaw=0.01, t=(0.01, -0.3, 0.01))
    per_camera = {"per_camera_focal": True, "focal_ratio_sigma": 0.1}
    r = solver.solve(synthetic_matches(ratio=1.03, **rig), config=per_camera)
    right = r.right_focal
    assert abs(right["ratio"] - 1.03) < 2 * right["sigma_ratio"] and right["sigma_ratio"] < 0.005
    assert abs(r.params["fx"] - 220.0) < 2 * r.sigma["fx"]
    assert right["fx"] == pytest.approx(right["ratio"] * r.params["fx"]) and right["sigma_fx"] > 0
    shared = solver.solve(synthetic_matches(ratio=1.03, **rig))   # the default: one f
    assert shared.right_focal is None and shared.flags["f_unobservable"] and shared.sources["fx"] == "prior"
    twin = solver.solve(synthetic_matches(**rig), config=per_camera).right_focal
    assert abs(twin["ratio"] - 1.0) < 2 * twin["sigma_ratio"]
    stated = solver.solve(synthetic_matches(ratio=1.03, **rig), {"focal_ratio": (1.03, 1e-4)}).right_focal
    assert stated["ratio"] == pytest.approx(1.03, abs=3e-4)


def test_a_rendered_pure_rotation_gets_the_rotation_model():
    """Two views from one centre, 40 deg apart, FoV 64 deg (bench/rotation.py's seed 3003): GRIC alone preferred F
    (by 0.14 per inlier: F = [e]x H takes up SIFT's systematic errors along its epipolar lines) and gave f 70 % off;
    with one homography fitting the matches the rotation model wins within ROTATION_TIE: f within 1 % (measured
    0.1 %), t unobservable."""
    from pipeline.synth import render
    from pipeline.synth import scene as sc
    f, (w, h) = 257.3704623, SIZE
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    scene = sc.build_scene("Town02", 1261388842, x_range=(-20.0, 200.0))
    centre = np.array([10.0, sc.rig_lateral(scene), 1.5])
    c, s = math.cos(0.0577988), math.sin(0.0577988)
    tilt = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    turn = camera.axis_angle_to_rotation(camera.as_float64([[0.0347664, 0.0875940, 0.6918295]]))[0].numpy()
    left, _ = render.render_view(scene, K, tilt, centre, h, w, 2)
    right, _ = render.render_view(scene, K, tilt @ turn, centre, h, w, 2)
    bgr = lambda image: cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    r = solver.solve(matching.match_pair(bgr(left), bgr(right)))
    assert r.model == "rotation" and r.flags["t_unobservable"]
    assert abs(r.params["fx"] / f - 1) < 0.01
