"""model/camera.py's two-view formulas (the calibration solver's): OpenCV as the oracle, round trips, gradcheck."""

import math

import cv2
import numpy as np
import pytest
import torch

from model import camera as cam

D = torch.float64


def random_rigs(B, seed=0):
    """Shared K, right-camera angles (roll, pitch, yaw) and centres t in W of B general rigs."""
    g = torch.Generator().manual_seed(seed)
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g, dtype=D)
    f = r(150, 400)
    K = cam.intrinsics_matrix(f, f * r(0.95, 1.05), r(140, 160), r(110, 130))
    angles = (r(-0.2, 0.2), r(-0.5, 0.5), r(-0.2, 0.2))
    t = torch.stack([r(-0.3, 0.8), r(-0.7, -0.2), r(-0.2, 0.5)], -1)
    return K, angles, t


def points_seen_by_both(K, angles, t, N, seed=1):
    """World points (B,N,3) in front of both cameras, their left and right pixels."""
    B = K.shape[0]
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(B, N, 2, generator=g, dtype=D) * torch.tensor([300.0, 240.0], dtype=D)
    depth = 4 + 30 * torch.rand(B, N, generator=g, dtype=D)
    zero = torch.zeros(B, dtype=D)
    X = cam.disparity_to_points(uv, K[:, 0, 0].unsqueeze(-1) / depth, K, torch.ones(B, dtype=D), zero,
                                torch.zeros(B, 3, dtype=D))
    x1, _ = cam.project_points(cam.camera_projection_matrix(K, zero, torch.zeros(B, 3, dtype=D)), X)
    P2 = cam.projection_matrix(K, cam.world_to_optical_rotation(cam.euler_to_rotation(*angles)), t)
    x2, depth2 = cam.project_points(P2, X)
    assert (depth2 > 0).all()
    return X, x1, x2


def test_skew_is_the_cross_product():
    v, w = torch.randn(5, 3, dtype=D), torch.randn(5, 3, dtype=D)
    assert torch.allclose((cam.skew(v) @ w.unsqueeze(-1)).squeeze(-1), torch.linalg.cross(v, w))
    with pytest.raises(ValueError, match=r"v must be \(B,3\), got shape \(3,\)"):
        cam.skew(torch.zeros(3))


def test_axis_angle_matches_rodrigues_and_round_trips():
    axes = torch.nn.functional.normalize(torch.randn(20, 3, dtype=D), dim=-1)
    w = axes * torch.linspace(0, 3.0, 20, dtype=D).unsqueeze(-1)                      # angles 0..3 rad, w = 0 too
    R = cam.axis_angle_to_rotation(w)
    for wi, Ri in zip(w, R):
        np.testing.assert_allclose(Ri.numpy(), cv2.Rodrigues(wi.numpy())[0], atol=1e-12)
    assert torch.allclose(cam.rotation_to_axis_angle(R), w, atol=1e-9)
    assert torch.autograd.gradcheck(cam.axis_angle_to_rotation,
                                    (torch.tensor([[0.0, 0, 0], [0.3, -0.2, 0.1]], dtype=D, requires_grad=True),))


def test_euler_round_trip_and_pitch_only():
    g = torch.Generator().manual_seed(3)
    roll, pitch, yaw = ((torch.rand(50, generator=g, dtype=D) - 0.5) * s for s in (2.0, 2.5, 5.0))
    back = cam.rotation_to_euler(cam.euler_to_rotation(roll, pitch, yaw))
    for a, b in zip(back, (roll, pitch, yaw)):
        assert torch.allclose(a, b, atol=1e-12)
    zero = torch.zeros(50, dtype=D)
    r, p, y = cam.rotation_to_euler(cam.pitch_to_rotation(pitch))
    assert torch.allclose(p, pitch, atol=1e-12) and r.abs().max() < 1e-12 and y.abs().max() < 1e-12
    assert torch.autograd.gradcheck(lambda m: cam.rotation_to_euler(m)[1],
                                    (cam.euler_to_rotation(roll[:3], pitch[:3], yaw[:3]).requires_grad_(),))
    del zero


def test_rig_extrinsics_match_opencv_projection_and_invert():
    K, angles, t = random_rigs(6)
    R, T = cam.rig_to_stereo_extrinsics(*angles, t)
    X, x1, x2 = points_seen_by_both(K, angles, t, 30)
    left_opt = X @ torch.tensor(cam.FLU_TO_OPTICAL, dtype=D).T                        # W is the left camera's FLU
    for b in range(6):                                                               # OpenCV's x_r = R x_l + T
        uv, _ = cv2.projectPoints(left_opt[b].numpy(), cv2.Rodrigues(R[b].numpy())[0], T[b].numpy(), K[b].numpy(),
                                  None)
        np.testing.assert_allclose(uv[:, 0], x2[b].numpy(), atol=1e-8)
    *back, t_back = cam.stereo_extrinsics_to_rig(R, T)
    for a, b in zip(back, angles):
        assert torch.allclose(a, b, atol=1e-12)
    assert torch.allclose(t_back, t, atol=1e-12)
    zero = torch.zeros_like(angles[1])
    R0, T0 = cam.rig_to_stereo_extrinsics(zero, angles[1], zero, t)                   # pitch only: the old formula
    R1, T1 = cam.stereo_extrinsics(angles[1], t)
    assert torch.allclose(R0, R1) and torch.allclose(T0, T1)


def test_rig_extrinsics_rectify_with_opencv():
    """cv2.stereoRectify reads (R, T) as we write them: the rectified rows of true correspondences agree."""
    K, angles, t = random_rigs(3, seed=5)
    R, T = cam.rig_to_stereo_extrinsics(*angles, t)
    _, x1, x2 = points_seen_by_both(K, angles, t, 40)
    for b in range(3):
        Kb, zero5 = K[b].numpy(), np.zeros(5)
        R1, R2, P1, P2, *_ = cv2.stereoRectify(Kb, zero5, Kb, zero5, (300, 240), R[b].numpy(),
                                                T[b].numpy().reshape(3, 1), alpha=0)
        r1 = cv2.undistortPoints(x1[b].numpy()[:, None], Kb, zero5, R=R1, P=P1)[:, 0]
        r2 = cv2.undistortPoints(x2[b].numpy()[:, None], Kb, zero5, R=R2, P=P2)[:, 0]
        vertical = abs(P2[1, 3]) > abs(P2[0, 3])
        np.testing.assert_allclose(r1[:, 0 if vertical else 1], r2[:, 0 if vertical else 1], atol=1e-6)


def test_fundamental_from_pose_matches_opencv_eight_point():
    K, angles, t = random_rigs(4, seed=2)
    R, T = cam.rig_to_stereo_extrinsics(*angles, t)
    F = cam.fundamental_from_pose(K, K, R, T)
    _, x1, x2 = points_seen_by_both(K, angles, t, 60)
    for b in range(4):
        F_cv, _ = cv2.findFundamentalMat(x1[b].numpy(), x2[b].numpy(), cv2.FM_8POINT)
        ours = F[b].numpy() / np.linalg.norm(F[b].numpy())
        F_cv = F_cv / np.linalg.norm(F_cv)
        ours *= np.sign((ours * F_cv).sum())
        np.testing.assert_allclose(ours, F_cv, atol=1e-7)
    assert cam.sampson_distance(F, x1, x2).abs().max() < 1e-9


def test_sampson_distance_squared_is_opencvs():
    K, angles, t = random_rigs(2, seed=4)
    F = cam.fundamental_from_pose(K, K, *cam.rig_to_stereo_extrinsics(*angles, t))
    _, x1, x2 = points_seen_by_both(K, angles, t, 25)
    g = torch.Generator().manual_seed(9)
    x1, x2 = x1 + torch.randn(x1.shape, generator=g, dtype=D), x2 + torch.randn(x2.shape, generator=g, dtype=D)
    e = cam.sampson_distance(F, x1, x2)
    h = lambda uv: np.array([uv[0], uv[1], 1.0])
    for b in range(2):
        cv = [cv2.sampsonDistance(h(p), h(q), F[b].numpy()) for p, q in zip(x1[b].numpy(), x2[b].numpy())]
        np.testing.assert_allclose(e[b].numpy() ** 2, cv, rtol=1e-9)
    assert torch.allclose(cam.sampson_distance(F * 7.0, x1, x2), e)                    # scale-free
    unit = F[:1] / F[:1].norm()                        # entries of order 1, so that gradcheck's steps are small
    assert torch.autograd.gradcheck(cam.sampson_distance, (unit.clone().requires_grad_(), x1[:1, :4].clone(),
                                                           x2[:1, :4].clone().requires_grad_()))
    with pytest.raises(ValueError, match=r"x2 \(1, 3, 2\)"):
        cam.sampson_distance(F, x1, x2[:1, :3])


def test_homography_transfer_matches_opencv():
    H = torch.tensor([[[1.1, 0.02, 3.0], [-0.01, 0.95, -2.0], [1e-4, -2e-4, 1.0]]], dtype=D)
    uv = torch.rand(1, 10, 2, dtype=D) * 300
    ours = cam.homography_transfer(H, uv)
    np.testing.assert_allclose(ours[0].numpy(), cv2.perspectiveTransform(uv[0].numpy()[:, None], H[0].numpy())[:, 0],
                               atol=1e-10)
    R = cam.axis_angle_to_rotation(torch.tensor([[0.01, 0.2, -0.03]], dtype=D))
    K = cam.intrinsics_matrix(*(torch.tensor([v], dtype=D) for v in (200.0, 200.0, 150.0, 120.0)))
    X = torch.tensor([[[0.3, -0.1, 5.0], [-1.0, 0.5, 9.0]]], dtype=D)                # optical frame of camera 1
    dehom = lambda h: h[..., :2] / h[..., 2:]
    x1, x2 = dehom(X @ K.transpose(-1, -2)), dehom(X @ (K @ R).transpose(-1, -2))   # camera 2 rotated by R
    assert torch.allclose(cam.homography_transfer(cam.rotation_homography(K, R), x1), x2)


def test_triangulation_matches_opencv():
    K, angles, t = random_rigs(3, seed=6)
    R, T = cam.rig_to_stereo_extrinsics(*angles, t)
    X, x1, x2 = points_seen_by_both(K, angles, t, 20)
    eye = torch.eye(3, dtype=D).expand(3, 3, 3)
    P1 = K @ torch.cat([eye, torch.zeros(3, 3, 1, dtype=D)], -1)
    P2 = K @ torch.cat([R, T.unsqueeze(-1)], -1)
    left_opt = X @ torch.tensor(cam.FLU_TO_OPTICAL, dtype=D).T
    assert torch.allclose(cam.triangulate_points(P1, P2, x1, x2), left_opt, atol=1e-7)
    g = torch.Generator().manual_seed(2)
    n1, n2 = x1 + torch.randn(x1.shape, generator=g, dtype=D), x2 + torch.randn(x2.shape, generator=g, dtype=D)
    ours = cam.triangulate_points(P1, P2, n1, n2)
    for b in range(3):
        h = cv2.triangulatePoints(P1[b].numpy(), P2[b].numpy(), n1[b].numpy().T, n2[b].numpy().T)
        np.testing.assert_allclose(ours[b].numpy(), (h[:3] / h[3]).T, rtol=1e-6)
    assert torch.autograd.gradcheck(lambda p: cam.triangulate_points(P1[:1], p, x1[:1, :3], n2[:1, :3]),
                                    (P2[:1].clone().requires_grad_(),))


def test_twoview_formulas_keep_dtype_and_batch():
    K, angles, t = random_rigs(2)
    R, T = cam.rig_to_stereo_extrinsics(*(a.float() for a in angles), t.float())
    F = cam.fundamental_from_pose(K.float(), K.float(), R, T)
    assert F.dtype == torch.float32 and F.shape == (2, 3, 3)
    assert math.isfinite(cam.sampson_distance(F, torch.zeros(2, 1, 2), torch.ones(2, 1, 2)).sum().item())


def test_midpoint_depths_are_the_true_depths_and_their_signs():
    K, angles, t = random_rigs(3, seed=8)
    R, T = cam.rig_to_stereo_extrinsics(*angles, t)
    X, x1, x2 = points_seen_by_both(K, angles, t, 25)
    left_opt = X @ torch.tensor(cam.FLU_TO_OPTICAL, dtype=D).T
    z1, z2 = cam.midpoint_depths(K, K, R, T, x1, x2)
    assert torch.allclose(z1, left_opt[..., 2], rtol=1e-9)
    assert torch.allclose(z2, (left_opt @ R.transpose(-1, -2) + T.unsqueeze(1))[..., 2], rtol=1e-9)
    flipped = cam.midpoint_depths(K, K, R, -T, x1, x2)                               # the mirrored rig: behind
    assert (flipped[0] < 0).all() and (flipped[1] < 0).all()
    _, _, angle = cam.midpoint_triangulation(K, K, R, T, x1, x2)   # the parallax: the angle at X of both centres
    centre = -(R.transpose(-1, -2) @ T.unsqueeze(-1)).transpose(-1, -2)
    to_right = left_opt - centre
    cos = (left_opt * to_right).sum(-1) / (left_opt.norm(dim=-1) * to_right.norm(dim=-1))
    assert torch.allclose(angle, torch.acos(cos), atol=1e-9)
