"""model/camera.py: known values, batch shapes, round trips, gradcheck, OpenCV as oracle."""

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from model import camera as cam


def random_cameras(B, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g, dtype=dtype)
    K = cam.intrinsics_matrix(r(100, 400), r(100, 400), r(60, 90), r(60, 90))
    pitch = r(-0.5, 0.5)
    t = torch.stack([r(-1, 1), r(-1, 1), r(0, 2)], -1)
    return K, pitch, t


def points_in_front(K, pitch, t, N, seed=1):
    """World points that lie in front of each camera, in its field of view."""
    B = K.shape[0]
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(B, N, 2, generator=g, dtype=K.dtype) * 150
    disp = 2 + 30 * torch.rand(B, N, generator=g, dtype=K.dtype)
    return cam.disparity_to_points(uv, disp, K, torch.full((B,), 0.5, dtype=K.dtype), pitch, t), uv, disp


# --- known values -----------------------------------------------------------

def test_intrinsics_and_pitch_known_values():
    K = cam.intrinsics_matrix(*(torch.tensor([v]) for v in (100.0, 90.0, 70.0, 60.0)))
    assert torch.equal(K[0], torch.tensor([[100.0, 0, 70], [0, 90, 60], [0, 0, 1]]))
    R = cam.pitch_to_rotation(torch.tensor([math.pi / 2]))
    # positive pitch looks down: the camera's forward axis maps to world -z
    assert torch.allclose(R[0] @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 0, -1]), atol=1e-7)


def test_world_to_optical_axes():
    R = cam.world_to_optical_rotation(cam.pitch_to_rotation(torch.zeros(1)))[0]
    # world forward -> optical z, world left -> optical -x, world up -> optical -y
    assert torch.equal(R @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 0, 1]))
    assert torch.equal(R @ torch.tensor([0.0, 1, 0]), torch.tensor([-1.0, 0, 0]))
    assert torch.equal(R @ torch.tensor([0.0, 0, 1]), torch.tensor([0.0, -1, 0]))


def test_euler_reduces_to_pitch_and_yaw_turns_left():
    p = torch.tensor([0.3, -0.2])
    z = torch.zeros(2)
    assert torch.allclose(cam.euler_to_rotation(z, p, z), cam.pitch_to_rotation(p))
    R = cam.euler_to_rotation(torch.zeros(1), torch.zeros(1), torch.tensor([math.pi / 2]))[0]
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-7)


def test_point_ahead_projects_to_principal_point_and_left_goes_left():
    K = cam.intrinsics_matrix(*(torch.tensor([v]) for v in (100.0, 100.0, 74.5, 74.5)))
    P = cam.camera_projection_matrix(K, torch.zeros(1), torch.zeros(1, 3))
    uv, depth = cam.project_points(P, torch.tensor([[[10.0, 0, 0], [10.0, 1, 1]]]))
    assert torch.allclose(uv[0, 0], torch.tensor([74.5, 74.5]))
    assert uv[0, 1, 0] < 74.5 and uv[0, 1, 1] < 74.5  # left and up
    assert torch.allclose(depth, torch.tensor([[10.0, 10.0]]))


def test_vanishing_points_finite_at_zero_pitch_and_known():
    K = cam.intrinsics_matrix(*(torch.full((2,), v) for v in (100.0, 100.0, 70.0, 60.0)))
    P = cam.camera_projection_matrix(K, torch.tensor([0.0, 0.2]), torch.tensor([[0.0, 0, 1.5], [1, 2, 3]]))
    V = cam.vanishing_points(P)
    assert torch.isfinite(V).all()
    assert torch.allclose(V.norm(dim=1), torch.ones(2, 3))
    # V_y is at infinity (w = 0) and points along -u: world left is image left
    assert torch.allclose(V[:, :, 1], torch.tensor([[-1.0, 0, 0], [-1.0, 0, 0]]), atol=1e-6)
    # V_x at pitch 0 is the principal point
    vx = V[0, :, 0]
    assert torch.allclose(vx[:2] / vx[2], torch.tensor([70.0, 60.0]))
    # scaling P by a negative number is the same camera: same vanishing points
    assert torch.allclose(cam.vanishing_points(-3 * P), V, atol=1e-6)
    assert torch.allclose(cam.world_origin_image(-3 * P), cam.world_origin_image(P), atol=1e-6)


def test_vanishing_point_continuous_through_zero_pitch():
    # V_z has w = -sin(pitch): aligning on w would flip it at pitch 0
    K = cam.intrinsics_matrix(*(torch.full((3,), v) for v in (100.0, 100.0, 70.0, 60.0)))
    P = cam.camera_projection_matrix(K, torch.tensor([-1e-4, 0.0, 1e-4]), torch.zeros(3, 3))
    vz = cam.vanishing_points(P)[:, :, 2]
    assert (vz[1:] - vz[:-1]).abs().max() < 1e-3


def test_world_origin_image_known_and_zero_at_origin():
    K = cam.intrinsics_matrix(*(torch.full((2,), v) for v in (100.0, 100.0, 70.0, 60.0)))
    P = cam.camera_projection_matrix(K, torch.zeros(2), torch.tensor([[-10.0, 0, 0], [0, 0, 0]]))
    wc = cam.world_origin_image(P)
    assert torch.allclose(wc[0, :2] / wc[0, 2], torch.tensor([70.0, 60.0]))
    assert torch.equal(wc[1], torch.zeros(3))


def test_rescale_intrinsics_matches_cv2_resize_convention():
    K = cam.intrinsics_matrix(*(torch.tensor([v]) for v in (1000.0, 1000.0, 1023.5, 511.5)))
    K2 = cam.rescale_intrinsics(K, torch.tensor([150 / 2048]), torch.tensor([150 / 1024]))
    fx, fy, px, py = cam.matrix_to_intrinsics(K2)
    assert torch.allclose(torch.stack([px, py]), torch.tensor([[74.5], [74.5]]))  # centre stays centre
    assert torch.allclose(fx, torch.tensor([1000 * 150 / 2048])) and torch.allclose(fy, torch.tensor([1000 * 150 / 1024]))
    # the centroid of a smooth blob at (px, py) lands where the formula says after cv2.resize
    # (the naive px * s would be off by 0.25 px here)
    yy, xx = np.mgrid[0:40, 0:60].astype(np.float64)
    img = np.exp(-((xx - 30.0) ** 2 + (yy - 18.0) ** 2) / (2 * 3.0 ** 2))
    small = cv2.resize(img, (30, 20), interpolation=cv2.INTER_AREA)
    sy, sx = np.mgrid[0:20, 0:30]
    K = cam.intrinsics_matrix(*(torch.tensor([v], dtype=torch.float64) for v in (1.0, 1.0, 30.0, 18.0)))
    half = torch.tensor([0.5], dtype=torch.float64)
    _, _, px, py = cam.matrix_to_intrinsics(cam.rescale_intrinsics(K, half, half))
    assert abs((sx * small).sum() / small.sum() - px.item()) < 0.02
    assert abs((sy * small).sum() / small.sum() - py.item()) < 0.02


def test_horizontal_fov_and_carla_conversion():
    f = cam.horizontal_fov_to_focal(torch.tensor([math.pi / 2]), torch.tensor([150.0]))
    assert torch.allclose(f, torch.tensor([75.0]))
    t, pitch = cam.carla_to_world(torch.tensor([[0.5, 0.3, 0.2]]), torch.tensor([10.0]))
    assert torch.allclose(t, torch.tensor([[0.5, -0.3, 0.2]]))
    assert torch.allclose(pitch, torch.tensor([-math.radians(10.0)]))  # CARLA nose-up is our negative pitch


# --- batch shapes and shape checks --------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes_and_dtypes(dtype):
    B, N = 4, 7
    K, pitch, t = random_cameras(B, dtype)
    P = cam.camera_projection_matrix(K, pitch, t)
    assert P.shape == (B, 3, 4) and P.dtype == dtype
    X, _, _ = points_in_front(K, pitch, t, N)
    uv, depth = cam.project_points(P, X)
    assert uv.shape == (B, N, 2) and depth.shape == (B, N) and uv.dtype == dtype
    assert cam.vanishing_points(P).shape == (B, 3, 3) and cam.world_origin_image(P).shape == (B, 3)
    pts, valid = cam.disparity_map_to_points(torch.rand(B, 5, 6, dtype=dtype) + 0.1, K, torch.ones(B, dtype=dtype),
                                             pitch, t)
    assert pts.shape == (B, 5, 6, 3) and valid.shape == (B, 5, 6) and valid.all()


@pytest.mark.parametrize("call", [
    lambda: cam.intrinsics_matrix(torch.ones(2, 1), torch.ones(2, 1), torch.ones(2, 1), torch.ones(2, 1)),
    lambda: cam.pitch_to_rotation(torch.ones(2, 2)),
    lambda: cam.projection_matrix(torch.eye(3).expand(2, 3, 3), torch.eye(3).expand(2, 3, 3), torch.zeros(2, 4)),
    lambda: cam.project_points(torch.zeros(2, 3, 4), torch.zeros(2, 5, 2)),
    lambda: cam.disparity_to_points(torch.zeros(1, 5, 2), torch.ones(1, 4), torch.eye(3)[None], torch.ones(1),
                                    torch.zeros(1), torch.zeros(1, 3)),
    lambda: cam.vanishing_points(torch.zeros(2, 3, 3)),
    lambda: cam.disparity_map_to_points(torch.ones(5, 6), torch.eye(3)[None], torch.ones(1), torch.zeros(1),
                                        torch.zeros(1, 3)),
    lambda: cam.carla_to_world(torch.zeros(3), torch.zeros(1)),
])
def test_shape_checks_fire_and_print_the_shape(call):
    with pytest.raises(ValueError, match=r"got shape \("):
        call()


# --- round trips ----------------------------------------------------------------

def test_back_projection_round_trip():
    K, pitch, t = random_cameras(5)
    X, uv, disp = points_in_front(K, pitch, t, 50)
    uv2, disp2 = cam.points_to_disparity(X, K, torch.full((5,), 0.5, dtype=K.dtype), pitch, t)
    assert torch.allclose(uv2, uv, atol=1e-9) and torch.allclose(disp2, disp, atol=1e-9)


def test_dense_back_projection_matches_pointwise_and_marks_invalid():
    K, pitch, t = random_cameras(2)
    b = torch.tensor([0.2, 0.6], dtype=K.dtype)
    disp = 1 + 20 * torch.rand(2, 4, 5, dtype=K.dtype)
    disp[0, 1, 2] = 0
    disp[1, 3, 4] = float("nan")
    pts, valid = cam.disparity_map_to_points(disp, K, b, pitch, t)
    assert valid.sum() == 2 * 4 * 5 - 2 and torch.isnan(pts[0, 1, 2]).all() and torch.isnan(pts[1, 3, 4]).all()
    u, v = 3, 2
    one = cam.disparity_to_points(torch.tensor([[[u, v]], [[u, v]]], dtype=K.dtype), disp[:, v, u].unsqueeze(1), K,
                                  b, pitch, t)
    assert torch.allclose(one[:, 0], pts[:, v, u])


def test_cv2_decompose_projection_matrix_recovers_K_R_centre():
    K, pitch, t = random_cameras(3)
    P = cam.camera_projection_matrix(K, pitch, t)
    R = cam.world_to_optical_rotation(cam.pitch_to_rotation(pitch))
    for i in range(3):
        K_cv, R_cv, c_h = cv2.decomposeProjectionMatrix(P[i].numpy())[:3]
        np.testing.assert_allclose(K_cv / K_cv[2, 2], K[i].numpy(), atol=1e-8)
        np.testing.assert_allclose(R_cv, R[i].numpy(), atol=1e-10)
        np.testing.assert_allclose((c_h[:3] / c_h[3]).ravel(), t[i].numpy(), atol=1e-8)


def test_cv2_project_points_agrees():
    K, pitch, t = random_cameras(3)
    X, _, _ = points_in_front(K, pitch, t, 40)
    uv, _ = cam.project_points(cam.camera_projection_matrix(K, pitch, t), X)
    R = cam.world_to_optical_rotation(cam.pitch_to_rotation(pitch))
    for i in range(3):
        rvec, _ = cv2.Rodrigues(R[i].numpy())
        tvec = -(R[i] @ t[i]).numpy()
        ref, _ = cv2.projectPoints(X[i].numpy(), rvec, tvec, K[i].numpy(), None)
        np.testing.assert_allclose(ref.reshape(-1, 2), uv[i].numpy(), atol=1e-7)


def test_cv2_reproject_image_to_3d_with_rectified_q():
    """Dense paper back-projection vs OpenCV's reprojectImageTo3D for a rectified rig (pitch 0, t 0)."""
    f, cx, cy, b = 120.0, 40.5, 30.25, 0.3
    H, W = 48, 64
    disp = (1.0 + 15.0 * np.random.default_rng(0).random((H, W))).astype(np.float32)
    Q = np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, 1 / b, 0]], np.float64)
    ref = cv2.reprojectImageTo3D(disp, Q)  # optical frame: x right, y down, z forward
    K = cam.intrinsics_matrix(*(torch.tensor([v], dtype=torch.float64) for v in (f, f, cx, cy)))
    pts, _ = cam.disparity_map_to_points(torch.from_numpy(disp).double()[None], K, torch.tensor([b], dtype=torch.float64),
                                         torch.zeros(1, dtype=torch.float64), torch.zeros(1, 3, dtype=torch.float64))
    flu = np.stack([ref[..., 2], -ref[..., 0], -ref[..., 1]], -1)
    np.testing.assert_allclose(pts[0].numpy(), flu, rtol=1e-5, atol=1e-5)


def test_vanishing_points_are_images_of_far_points():
    K, pitch, t = random_cameras(4)
    P = cam.camera_projection_matrix(K, pitch, t)
    V = cam.vanishing_points(P)
    for axis in (0, 2):  # x and z have finite vanishing points for |pitch| < 90 deg
        d = torch.zeros(4, 1, 3, dtype=K.dtype)
        d[..., axis] = 1e9
        uv, _ = cam.project_points(P, d + t.unsqueeze(1))
        v = V[:, :, axis]
        assert torch.allclose(v[:, :2] / v[:, 2:], uv[:, 0], rtol=1e-5)


# --- gradients ------------------------------------------------------------------

def test_gradcheck_back_projection_and_projection():
    K, pitch, t = random_cameras(2)
    uv = torch.tensor([[[30.0, 120.0]], [[100.0, 110.0]]], dtype=torch.float64)
    params = [c.clone().requires_grad_() for c in cam.matrix_to_intrinsics(K)]
    b = torch.tensor([0.4, 0.7], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([[5.0], [12.0]], dtype=torch.float64, requires_grad=True)
    p = pitch.clone().requires_grad_()
    tt = t.clone().requires_grad_()

    def back(fx, fy, px, py, b, d, p, tt):
        return cam.disparity_to_points(uv, d, cam.intrinsics_matrix(fx, fy, px, py), b, p, tt)

    assert torch.autograd.gradcheck(back, (*params, b, d, p, tt))

    def proxies(fx, fy, px, py, p, tt):
        P = cam.camera_projection_matrix(cam.intrinsics_matrix(fx, fy, px, py), p, tt)
        return cam.vanishing_points(P), cam.world_origin_image(P), cam.project_points(P, back(fx, fy, px, py, b, d, p, tt))[0]

    assert torch.autograd.gradcheck(proxies, (*params, p, tt))


def test_gradient_of_vanishing_points_at_zero_pitch_is_finite():
    K = cam.intrinsics_matrix(*(torch.full((1,), v, dtype=torch.float64) for v in (100.0, 100.0, 70.0, 60.0)))
    pitch = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    V = cam.vanishing_points(cam.camera_projection_matrix(K, pitch, torch.zeros(1, 3, dtype=torch.float64)))
    V.sum().backward()
    assert torch.isfinite(pitch.grad).all() and pitch.grad.abs().item() > 0


def test_rescale_with_padding_offset_matches_a_padded_image():
    """Pad after resize: a point projects where the padded image shows it."""
    K = cam.intrinsics_matrix(*(torch.tensor([v], dtype=torch.float64) for v in (500.0, 500.0, 319.5, 239.5)))
    s = torch.tensor([0.25], dtype=torch.float64)
    K2 = cam.rescale_intrinsics(K, s, s, torch.tensor([0.0], dtype=torch.float64),
                                torch.tensor([20.0], dtype=torch.float64))
    _, _, px, py = cam.matrix_to_intrinsics(K2)
    assert px.item() == pytest.approx(79.5) and py.item() == pytest.approx(59.5 + 20.0)
    assert torch.equal(cam.rescale_intrinsics(K, s, s), cam.rescale_intrinsics(K, s, s, torch.zeros(1, dtype=torch.float64),
                                                                                torch.zeros(1, dtype=torch.float64)))


def test_rotation_to_quaternion_matches_cv2_rodrigues():
    g = torch.Generator().manual_seed(3)
    R = cam.euler_to_rotation(*(torch.rand(6, generator=g, dtype=torch.float64) * 6 - 3 for _ in range(3)))
    R = torch.cat([R, torch.diag(torch.tensor([1.0, -1, -1], dtype=torch.float64))[None]])   # 180 deg about x
    q = cam.rotation_to_quaternion(R)
    assert torch.allclose(q.norm(dim=-1), torch.ones(7, dtype=torch.float64))
    for i in range(7):
        rvec, _ = cv2.Rodrigues(R[i].numpy())
        angle = np.linalg.norm(rvec)
        axis = rvec.ravel() / angle
        expected = np.r_[axis * np.sin(angle / 2), np.cos(angle / 2)]
        np.testing.assert_allclose(np.abs(q[i].numpy() @ expected), 1.0, atol=1e-9)   # same rotation (q ~ -q)


def test_rectified_partner_and_optical_axes():
    pitch = torch.tensor([0.0, 0.3], dtype=torch.float64)
    t = torch.tensor([[1.0, 0.2, 1.2], [0.0, 0.0, 0.0]], dtype=torch.float64)
    c = cam.rectified_partner_centre(pitch, t, torch.tensor([0.2, 0.5], dtype=torch.float64))
    assert torch.allclose(c[0], torch.tensor([1.0, 0.0, 1.2], dtype=torch.float64))   # 0.2 m to the right
    assert torch.allclose(c[1], torch.tensor([0.0, -0.5, 0.0], dtype=torch.float64))  # pitch keeps y
    W = cam.optical_to_world_rotation(cam.pitch_to_rotation(torch.zeros(1)))[0]
    assert torch.equal(W @ torch.tensor([0.0, 0, 1]), torch.tensor([1.0, 0, 0]))       # optical z is forward


def test_rescale_pixels_moves_points_like_the_principal_point():
    uv = torch.tensor([[[0.0, 0.0], [1023.5, 511.5]]], dtype=torch.float64)
    s = torch.tensor([150 / 2048], dtype=torch.float64), torch.tensor([150 / 1024], dtype=torch.float64)
    out = cam.rescale_pixels(uv, *s, None, torch.tensor([3.0], dtype=torch.float64))
    assert torch.allclose(out[0, 1], torch.tensor([74.5, 77.5], dtype=torch.float64))   # centre stays centre, + pad
    assert torch.allclose(out[0, 0], torch.tensor([0.5 * 150 / 2048 - 0.5, 0.5 * 150 / 1024 - 0.5 + 3.0],
                                                  dtype=torch.float64))
    with pytest.raises(ValueError, match="got shape"):
        cam.rescale_pixels(torch.zeros(2, 2), *s)


@settings(max_examples=200, deadline=None)
@given(size0=st.integers(8, 600), size1=st.integers(8, 600), f=st.floats(20.0, 2000.0),
       c=st.floats(-50.0, 650.0), axis=st.sampled_from([0, 1]))
def test_rescaled_intrinsics_describe_what_cv2_resize_makes(size0, size1, f, c, axis):
    """Property, against OpenCV: resize a ramp of raw coordinates with cv2.resize (bilinear: exact on a ramp
    away from the border); each stored pixel then holds the raw coordinate its content comes from, and the
    rescaled K must put it on the same ray as the raw K: (raw - c) / f == (stored - c') / f'. Measured error
    <= 3.4e-5 px over 3000 random cases (the float32 ramp); the naive c' = c s is 0.5 |1 - s| px off."""
    ramp = np.arange(size0, dtype=np.float32)
    image = ramp[None] if axis == 0 else ramp[:, None]
    stored = cv2.resize(image, (size1, 1) if axis == 0 else (1, size1),
                        interpolation=cv2.INTER_LINEAR).ravel().astype(np.float64)
    s = torch.tensor([size1 / size0], dtype=torch.float64)
    one = torch.ones(1, dtype=torch.float64)
    K = cam.intrinsics_matrix(*(torch.tensor([v], dtype=torch.float64) for v in (f, f, c, c)))
    fx1, fy1, px1, py1 = (v.item() for v in cam.matrix_to_intrinsics(
        cam.rescale_intrinsics(K, *((s, one) if axis == 0 else (one, s)))))
    f1, c1 = (fx1, px1) if axis == 0 else (fy1, py1)
    u1 = np.arange(size1)
    inside = (stored > 0) & (stored < size0 - 1)           # not clamped at the border
    predicted = (stored[inside] - c) / f * f1 + c1          # where the rescaled K puts each raw coordinate
    assert np.abs(predicted - u1[inside]).max(initial=0.0) <= 1e-3


# --- derotation (the parallax branch) ---------------------------------------------


def test_rotation_homography_maps_a_pixel_to_the_rotated_camera():
    """Same centre, camera 2 pitched: H x_1 lands where project_points puts the point in camera 2."""
    K, pitch, _ = random_cameras(4)
    centre = torch.zeros(4, 3, dtype=K.dtype)
    points, uv, _ = points_in_front(K, torch.zeros(4, dtype=K.dtype), centre, 20)
    uv2, depth2 = cam.project_points(cam.camera_projection_matrix(K, pitch, centre), points)
    H = cam.rotation_homography(K, cam.relative_optical_rotation(pitch))
    mapped = torch.cat([uv, torch.ones_like(uv[..., :1])], -1) @ H.transpose(-1, -2)
    assert (depth2 > 0).all()
    torch.testing.assert_close(mapped[..., :2] / mapped[..., 2:], uv2, atol=1e-8, rtol=0)
    # inverse round trip, and a pitch of 0 is the identity
    back = mapped @ torch.linalg.inv(H).transpose(-1, -2)
    torch.testing.assert_close(back[..., :2] / back[..., 2:], uv, atol=1e-8, rtol=0)
    torch.testing.assert_close(cam.rotation_homography(K, cam.relative_optical_rotation(torch.zeros(4, dtype=K.dtype))),
                               torch.eye(3, dtype=K.dtype).expand(4, 3, 3))
    # a second camera with its own K (4 % longer focal length): OpenCV projects the points there
    K2 = K.clone()
    K2[:, 0, 0] *= 1.04
    K2[:, 1, 1] *= 1.04
    R = cam.relative_optical_rotation(pitch)
    H2 = cam.rotation_homography(K, R, K2)
    for b in range(4):
        rays = torch.cat([uv[b], torch.ones_like(uv[b, :, :1])], -1) @ torch.linalg.inv(K[b]).T   # depth-1 points
        expected = cv2.projectPoints(rays.numpy(), cv2.Rodrigues(R[b].numpy())[0], np.zeros(3), K2[b].numpy(),
                                     None)[0][:, 0]
        got = torch.cat([uv[b], torch.ones_like(uv[b, :, :1])], -1) @ H2[b].T
        np.testing.assert_allclose((got[:, :2] / got[:, 2:]).numpy(), expected, atol=1e-8)


def test_relative_rotation_matches_cv2_rodrigues():
    """A camera pitched down by p sees reference-frame vectors rotated by +p about the optical x axis (the scene
    moves up in its image): Rodrigues of (p, 0, 0)."""
    pitch = torch.tensor([0.3, -0.2], dtype=torch.float64)
    R = cam.relative_optical_rotation(pitch)
    for i, p in enumerate(pitch.tolist()):
        expected, _ = cv2.Rodrigues(np.array([p, 0.0, 0.0]))
        np.testing.assert_allclose(R[i].numpy(), expected, atol=1e-12)


def test_stereo_extrinsics_map_left_optical_to_right_optical():
    """R, T of OpenCV's stereo convention: projecting X_left_opt with (rvec(R), T) by cv2.projectPoints lands
    where our right camera's P projects the world point."""
    rng = np.random.default_rng(5)
    pitch = torch.tensor([0.25, -0.4], dtype=torch.float64)
    t = torch.tensor([[0.3, -0.8, 0.2], [-0.5, 1.1, -0.3]], dtype=torch.float64)
    K = cam.intrinsics_matrix(*(torch.tensor([v, v], dtype=torch.float64) for v in (80.0, 82.0, 40.0, 35.0)))
    R, T = cam.stereo_extrinsics(pitch, t)
    A = np.array(cam.FLU_TO_OPTICAL)
    for i in range(2):
        world = np.c_[rng.uniform(8, 20, 30), rng.uniform(-4, 4, 30), rng.uniform(-2, 2, 30)]
        ours, _ = cam.project_points(cam.camera_projection_matrix(K[i:i + 1], pitch[i:i + 1], t[i:i + 1]),
                                     torch.from_numpy(world)[None])
        rvec, _ = cv2.Rodrigues(R[i].numpy())
        theirs, _ = cv2.projectPoints(world @ A.T, rvec, T[i].numpy(), K[i].numpy(), None)
        np.testing.assert_allclose(ours[0].numpy(), theirs[:, 0], atol=1e-9)


def test_warp_by_homography_matches_cv2_warp_perspective():
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.uniform(0, 1, (40, 50)).astype(np.float32), (5, 5), 1.5)
    K = cam.intrinsics_matrix(*(torch.tensor([v], dtype=torch.float64) for v in (45.0, 45.0, 24.5, 19.5)))
    H = cam.rotation_homography(K, cam.relative_optical_rotation(torch.tensor([0.08], dtype=torch.float64)))
    warped, valid = cam.warp_by_homography(torch.from_numpy(image)[None, None], H)
    ours = warped[0, 0].numpy()
    expected = cv2.warpPerspective(image, H[0].numpy(), (50, 40), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = valid[0, 0].numpy() > 0
    # away from the border (where bilinear taps straddle it) the two resamplers agree
    core = cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert 0.5 < core.mean() < 1.0                          # part of the view rotates out of the image
    np.testing.assert_allclose(ours[core], expected[core], atol=2e-3)
    far_outside = ~cv2.dilate(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert far_outside.any() and (ours[far_outside] == 0).all()


def test_gradcheck_rotation_homography():
    K, pitch, _ = random_cameras(2)
    K.requires_grad_(True)
    pitch.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda k, p: cam.rotation_homography(k, cam.relative_optical_rotation(p)),
                                    (K, pitch))


@pytest.mark.parametrize("call", [
    lambda: cam.relative_optical_rotation(torch.zeros(2, 1)),
    lambda: cam.rotation_homography(torch.eye(3)[None], torch.eye(3)),
    lambda: cam.warp_by_homography(torch.zeros(1, 8, 8), torch.eye(3)[None]),
])
def test_derotation_shape_checks(call):
    with pytest.raises(ValueError, match=r"got shape \("):
        call()


def _rectified_rig(pitch: float, t: list, size=(120, 90)):
    K = np.array([[95.0, 0, 59.5], [0, 95.0, 44.5], [0, 0, 1]])
    R, T = cam.stereo_extrinsics(torch.tensor([pitch], dtype=torch.float64), torch.tensor([t], dtype=torch.float64))
    R, T = R[0].numpy(), T[0].numpy()
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), size, R, T.reshape(3, 1))
    return K, R, T, R1, R2, P1, P2, Q


def _depth(uv, d, K, R_rect, fb):
    f = lambda a: torch.as_tensor(np.asarray(a, np.float64))
    return cam.rectified_disparity_to_depth(f(uv)[None], f(d)[None], f(K)[None], f(R_rect)[None], f([fb]))[0].numpy()


def test_rectified_disparity_to_depth_matches_cv2_reproject_image_to_3d():
    """Left camera of a pitched rig: OpenCV's Q turns the rectified view's disparity into rectified 3D points; moved
    back by R1 and projected by K they give the original pixel and the depth our formula must return."""
    K, _, _, R1, _, P1, P2, Q = _rectified_rig(0.2, [0.15, -0.5, 0.1])
    assert P2[1, 3] == 0 and P2[0, 3] < 0                                   # horizontal, right camera on the right
    v, u = np.mgrid[0:90, 0:120]
    disp = (4.0 + 3.0 * np.sin(u / 17.0) + 2.0 * np.cos(v / 11.0)).astype(np.float32)
    rect_points = cv2.reprojectImageTo3D(disp, Q).reshape(-1, 3).astype(np.float64)
    original = rect_points @ R1                                               # R1^T x_rect, row vectors
    uv = (original @ K.T)[:, :2] / original[:, 2:]
    ours = _depth(uv, disp.reshape(-1), K, R1, abs(P2[0, 3]))
    np.testing.assert_allclose(ours, original[:, 2], rtol=1e-5)


@pytest.mark.parametrize("pitch,t", [(-0.3, [0.2, -0.6, 0.15]), (0.15, [0.05, -0.2, 0.7])])
def test_rectified_disparity_to_depth_of_the_right_camera_matches_cv2_project_points(pitch, t):
    """Right camera (R2), horizontal and vertical rectification: world points projected by OpenCV into the original
    right image (cv2.projectPoints with stereo_extrinsics' R, T) and into both rectified views (P1, P2)."""
    K, R, T, R1, R2, P1, P2, _ = _rectified_rig(pitch, t)
    axis = 0 if P2[0, 3] != 0 else 1
    assert axis == (0 if abs(t[1]) > abs(t[2]) else 1)
    rng = np.random.default_rng(4)
    left = np.c_[rng.uniform(-3, 3, 40), rng.uniform(-2, 2, 40), rng.uniform(5, 30, 40)]   # left optical frame
    uv, _ = cv2.projectPoints(left, cv2.Rodrigues(R)[0], T, K, None)
    rect1 = (np.c_[left @ R1.T, np.ones(40)] @ P1.T)
    rect2 = (np.c_[left @ R1.T, np.ones(40)] @ P2.T)
    rect1, rect2 = rect1[:, :2] / rect1[:, 2:], rect2[:, :2] / rect2[:, 2:]
    np.testing.assert_allclose(rect1[:, 1 - axis], rect2[:, 1 - axis], atol=1e-9)     # rectified: same row (column)
    # the original right pixel lands where undistortPoints (the ingest's mapping) says
    np.testing.assert_allclose(cv2.undistortPoints(uv, K, None, R=R2, P=P2)[:, 0], rect2, atol=1e-6)
    disparity = np.abs(rect1[:, axis] - rect2[:, axis])
    truth = (left @ R.T + T)[:, 2]
    np.testing.assert_allclose(_depth(uv[:, 0], disparity, K, R2, abs(P2[axis, 3])), truth, rtol=1e-7)


def test_world_to_optical_points_agree_with_cv2_project_points():
    K, pitch, t = random_cameras(3)
    X, _, _ = points_in_front(K, pitch, t, 20)
    R = cam.world_to_optical_rotation(cam.pitch_to_rotation(pitch))
    p_opt = cam.world_to_optical_points(X, R, t)
    assert (p_opt[..., 2] > 0).all()
    for i in range(3):
        rvec, _ = cv2.Rodrigues(R[i].numpy())
        tvec = -R[i].numpy() @ t[i].numpy()
        expected, _ = cv2.projectPoints(X[i].numpy(), rvec, tvec, K[i].numpy(), None)
        uv = (p_opt[i] @ K[i].T)[:, :2] / p_opt[i][:, 2:]
        np.testing.assert_allclose(uv.numpy(), expected[:, 0], atol=1e-8)


def test_depth_to_disparity_inverts_the_back_projection_and_keeps_the_dtype():
    K, pitch, t = random_cameras(2)
    X, uv, disp = points_in_front(K, pitch, t, 10)
    R = cam.world_to_optical_rotation(cam.pitch_to_rotation(pitch))
    depth = cam.world_to_optical_points(X, R, t)[..., 2]
    d = cam.depth_to_disparity(depth, K[:, 0, 0], torch.full((2,), 0.5, dtype=torch.float64))
    torch.testing.assert_close(d, disp, rtol=1e-12, atol=1e-12)
    assert cam.depth_to_disparity(depth.float(), K[:, 0, 0], torch.full((2,), 0.5)).dtype == torch.float32
    with pytest.raises(ValueError, match=r"got shape \(2, 10\)"):
        cam.depth_to_disparity(depth, K[:1, 0, 0], torch.full((1,), 0.5))
