"""Camera geometry of stereocal: the only place where frames, K, R, P and the
paper's back-projection are written down (docs/conventions.md).

Convention (every function below):
- world / vehicle frame W: x forward, y left, z up, metres, right-handed;
- camera FLU frame: the same axes attached to the camera;
- optical frame (OpenCV): x right, y down, z forward, p_opt = A p_flu with
  A = [[0,-1,0],[0,0,-1],[1,0,0]];
- pitch: rotation about the camera's y (left) axis, positive looks down,
  world_from_flu = R_y(pitch) = [[c,0,s],[0,1,0],[-s,0,c]];
- K = [[fx,0,px],[0,fy,py],[0,0,1]] in pixels, pixel centres at integer
  coordinates (OpenCV);
- P = K [R | -R t] with R = A R_wc^T the world-to-optical rotation and t the
  camera centre in W.

All functions are pure torch, batch-first, and work in float32 and float64 (as_float64 is the one numpy
way in, for numpy callers).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "FLU_TO_OPTICAL",
    "intrinsics_matrix",
    "matrix_to_intrinsics",
    "pitch_to_rotation",
    "euler_to_rotation",
    "world_to_optical_rotation",
    "projection_matrix",
    "camera_projection_matrix",
    "project_points",
    "world_to_optical_points",
    "disparity_to_points",
    "points_to_disparity",
    "disparity_map_to_points",
    "vanishing_points",
    "world_origin_image",
    "rescale_pixels",
    "rescale_intrinsics",
    "horizontal_fov_to_focal",
    "carla_to_world",
    "rectified_partner_centre",
    "optical_to_world_rotation",
    "rotation_to_quaternion",
    "relative_optical_rotation",
    "rotation_homography",
    "warp_by_homography",
    "stereo_extrinsics",
    "rig_stereo_extrinsics",
    "rectified_points_to_world",
    "rectified_disparity_to_depth",
    "depth_to_disparity",
    "as_float64",
    "skew",
    "axis_angle_to_rotation",
    "rotation_to_axis_angle",
    "rotation_to_euler",
    "rig_to_stereo_extrinsics",
    "stereo_extrinsics_to_rig",
    "fundamental_from_pose",
    "sampson_distance",
    "homography_transfer",
    "triangulate_points",
    "midpoint_depths",
    "midpoint_triangulation",
    "undistort_division",
    "division_to_opencv",
]

FLU_TO_OPTICAL = ((0.0, -1.0, 0.0), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0))


def _flu_to_optical(like: Tensor) -> Tensor:
    return torch.tensor(FLU_TO_OPTICAL, dtype=like.dtype, device=like.device)


def _require(ok: bool, what: str, tensor: Tensor) -> None:
    if not ok:
        raise ValueError(f"{what}, got shape {tuple(tensor.shape)}")


def as_float64(values) -> Tensor:
    """Numpy arrays, lists (of arrays) or numbers as a float64 tensor: how numpy callers (ingest, renderer,
    review, the solver) come in."""
    return torch.as_tensor(np.asarray(values, dtype=np.float64))


def intrinsics_matrix(fx: Tensor, fy: Tensor, px: Tensor, py: Tensor) -> Tensor:
    """Pinhole intrinsics from the four parameters.

    Args:
        fx, fy: (B,) focal lengths in pixels.
        px, py: (B,) principal point in pixels (pixel centres at integers).
    Returns:
        K: (B,3,3).
    """
    _require(fx.dim() == 1 and fx.shape == fy.shape == px.shape == py.shape, "fx, fy, px, py must be (B,)", fx)
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [torch.stack([fx, zero, px], -1), torch.stack([zero, fy, py], -1), torch.stack([zero, zero, one], -1)]
    return torch.stack(rows, -2)


def matrix_to_intrinsics(K: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(fx, fy, px, py), each (B,), of K: (B,3,3) (inverse of intrinsics_matrix)."""
    _require(K.dim() == 3 and K.shape[-2:] == (3, 3), "K must be (B,3,3)", K)
    return K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]


def pitch_to_rotation(pitch: Tensor) -> Tensor:
    """world_from_flu rotation R_y(pitch) of a camera that is only pitched.

    Args:
        pitch: (B,) radians, positive looks down.
    Returns:
        R_y: (B,3,3) = [[c,0,s],[0,1,0],[-s,0,c]], maps FLU camera axes to W.
    """
    _require(pitch.dim() == 1, "pitch must be (B,)", pitch)
    c, s = torch.cos(pitch), torch.sin(pitch)
    zero, one = torch.zeros_like(pitch), torch.ones_like(pitch)
    rows = [torch.stack([c, zero, s], -1), torch.stack([zero, one, zero], -1), torch.stack([-s, zero, c], -1)]
    return torch.stack(rows, -2)


def euler_to_rotation(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """world_from_flu rotation R_z(yaw) R_y(pitch) R_x(roll).

    Args:
        roll: (B,) radians about x (forward), positive tilts the left side up.
        pitch: (B,) radians about y (left), positive looks down.
        yaw: (B,) radians about z (up), positive turns left.
    Returns:
        (B,3,3), maps FLU camera axes to W.
    """
    _require(roll.dim() == 1 and roll.shape == pitch.shape == yaw.shape, "roll, pitch, yaw must be (B,)", roll)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    cz, sz = torch.cos(yaw), torch.sin(yaw)
    cx, sx = torch.cos(roll), torch.sin(roll)
    r_z = torch.stack([torch.stack([cz, -sz, zero], -1), torch.stack([sz, cz, zero], -1),
                       torch.stack([zero, zero, one], -1)], -2)
    r_x = torch.stack([torch.stack([one, zero, zero], -1), torch.stack([zero, cx, -sx], -1),
                       torch.stack([zero, sx, cx], -1)], -2)
    return r_z @ pitch_to_rotation(pitch) @ r_x


def world_to_optical_rotation(world_from_flu: Tensor) -> Tensor:
    """R = A R_wc^T: rotates world vectors into the camera's optical frame.

    Args:
        world_from_flu: (B,3,3) camera orientation (e.g. pitch_to_rotation(pitch)).
    Returns:
        R: (B,3,3).
    """
    _require(world_from_flu.dim() == 3 and world_from_flu.shape[-2:] == (3, 3), "world_from_flu must be (B,3,3)",
             world_from_flu)
    return _flu_to_optical(world_from_flu) @ world_from_flu.transpose(-1, -2)


def projection_matrix(K: Tensor, R: Tensor, t: Tensor) -> Tensor:
    """P = K [R | -R t].

    Args:
        K: (B,3,3) intrinsics; R: (B,3,3) world-to-optical rotation; t: (B,3) camera centre in W.
    Returns:
        P: (B,3,4).
    """
    _require(K.dim() == 3 and K.shape[-2:] == (3, 3) and R.shape == K.shape and t.shape == (K.shape[0], 3),
             f"K, R must be (B,3,3) and t (B,3); R {tuple(R.shape)}, t {tuple(t.shape)}", K)
    return K @ torch.cat([R, -(R @ t.unsqueeze(-1))], -1)


def camera_projection_matrix(K: Tensor, pitch: Tensor, t: Tensor) -> Tensor:
    """P of a camera with intrinsics K (B,3,3), pitch (B,) rad and centre t (B,3) in W: (B,3,4)."""
    return projection_matrix(K, world_to_optical_rotation(pitch_to_rotation(pitch)), t)


def world_to_optical_points(points: Tensor, R: Tensor, centre: Tensor) -> Tensor:
    """Points of W in a camera's optical frame: p_opt = R (X - t).

    Args:
        points: (B,N,3) in W; R: (B,3,3) world-to-optical rotation; centre: (B,3) the camera centre t in W.
    Returns:
        (B,N,3) optical coordinates (x right, y down, z forward), metres.
    """
    _require(points.dim() == 3 and points.shape[-1] == 3 and R.shape == (points.shape[0], 3, 3)
             and centre.shape == (points.shape[0], 3), "points must be (B,N,3), R (B,3,3) and centre (B,3)", points)
    return (points - centre.unsqueeze(1)) @ R.transpose(-1, -2)


def project_points(P: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Project world points.

    Args:
        P: (B,3,4) projection matrix.
        points: (B,N,3) points in W.
    Returns:
        uv: (B,N,2) pixels (pixel centres at integers); depth: (B,N) the third
        homogeneous coordinate, which is the depth along the optical axis when
        P = K [R | -R t] with K[2] = (0,0,1). Points with depth <= 0 are behind
        the camera: their uv is returned as computed, callers mask them.
    """
    _require(P.dim() == 3 and P.shape[-2:] == (3, 4) and points.dim() == 3 and points.shape[0] == P.shape[0]
             and points.shape[-1] == 3, f"P must be (B,3,4) and points (B,N,3); points {tuple(points.shape)}", P)
    homog = points @ P[:, :, :3].transpose(-1, -2) + P[:, :, 3].unsqueeze(1)
    depth = homog[..., 2]
    return homog[..., :2] / depth.unsqueeze(-1), depth


def disparity_to_points(uv: Tensor, disparity: Tensor, K: Tensor, baseline: Tensor, pitch: Tensor,
                        t: Tensor) -> Tensor:
    """The paper's back-projection (Cityscapes image_to_world) of pixels with disparity.

    xCam = fx b / d, yCam = -(u - px) xCam / fx, zCam = (py - v) xCam / fy,
    X = R_y(pitch) (xCam, yCam, zCam) + t.
    Exact for a rectified pair, and for any pair when d := fx b / depth of the
    pixel along the optical axis of the camera posed by (pitch, t).

    Args:
        uv: (B,N,2) pixels of that camera's image; disparity: (B,N) in pixels (> 0).
        K: (B,3,3); baseline: (B,) metres; pitch: (B,) rad; t: (B,3) camera centre in W.
    Returns:
        points: (B,N,3) in W.
    """
    B = K.shape[0]
    _require(uv.dim() == 3 and uv.shape[0] == B and uv.shape[-1] == 2 and disparity.shape == uv.shape[:2]
             and baseline.shape == (B,) and pitch.shape == (B,) and t.shape == (B, 3),
             f"uv must be (B,N,2), disparity (B,N), baseline and pitch (B,), t (B,3) with B={B}; "
             f"disparity {tuple(disparity.shape)}", uv)
    fx, fy, px, py = (c.unsqueeze(-1) for c in matrix_to_intrinsics(K))
    x_cam = fx * baseline.unsqueeze(-1) / disparity
    y_cam = -(uv[..., 0] - px) * x_cam / fx
    z_cam = (py - uv[..., 1]) * x_cam / fy
    cam = torch.stack([x_cam, y_cam, z_cam], -1)
    return cam @ pitch_to_rotation(pitch).transpose(-1, -2) + t.unsqueeze(1)


def points_to_disparity(points: Tensor, K: Tensor, baseline: Tensor, pitch: Tensor,
                        t: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of disparity_to_points: world points to (uv, d) with d = fx b / depth.

    Args:
        points: (B,N,3) in W; K: (B,3,3); baseline, pitch: (B,); t: (B,3).
    Returns:
        uv: (B,N,2) pixels; disparity: (B,N) pixels.
    """
    uv, depth = project_points(camera_projection_matrix(K, pitch, t), points)
    return uv, K[:, 0, 0].unsqueeze(-1) * baseline.unsqueeze(-1) / depth


def disparity_map_to_points(disparity: Tensor, K: Tensor, baseline: Tensor, pitch: Tensor,
                            t: Tensor) -> tuple[Tensor, Tensor]:
    """Dense back-projection of a whole disparity map (the paper's formula per pixel).

    Args:
        disparity: (B,H,W) pixels; values <= 0 or non-finite are invalid.
        K: (B,3,3); baseline, pitch: (B,); t: (B,3).
    Returns:
        points: (B,H,W,3) in W (NaN where invalid); valid: (B,H,W) bool.
    """
    _require(disparity.dim() == 3 and disparity.shape[0] == K.shape[0], "disparity must be (B,H,W)", disparity)
    B, H, W = disparity.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=disparity.dtype, device=disparity.device),
                          torch.arange(W, dtype=disparity.dtype, device=disparity.device), indexing="ij")
    uv = torch.stack([u, v], -1).reshape(1, H * W, 2).expand(B, -1, -1)
    valid = torch.isfinite(disparity) & (disparity > 0)
    safe = torch.where(valid, disparity, torch.ones_like(disparity))
    points = disparity_to_points(uv, safe.reshape(B, H * W), K, baseline, pitch, t).reshape(B, H, W, 3)
    return torch.where(valid.unsqueeze(-1), points, torch.full_like(points, float("nan"))), valid


def _sign_aligned(P: Tensor) -> Tensor:
    # P and -P are the same camera; fix the sign so that det(P[:, :3]) > 0
    # (points in front have positive depth). This is continuous in the
    # parameters, unlike aligning on the sign of w, which flips at pitch 0.
    sign = torch.sign(torch.linalg.det(P[:, :, :3]))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    return P * sign.view(-1, 1, 1)


def _unit(v: Tensor, dim: int, eps: float) -> Tensor:
    return v / v.norm(dim=dim, keepdim=True).clamp_min(eps)


def vanishing_points(P: Tensor, eps: float = 1e-12) -> Tensor:
    """Homogeneous unit vanishing points of the world axes x, y, z.

    Args:
        P: (B,3,4).
    Returns:
        V: (B,3,3), column k the unit 3-vector of P's column k (P e_k), sign
        aligned so that det(P[:, :3]) > 0. Finite when w = 0 (V_y always has
        w = 0 for a pitch-only camera: world y is parallel to the image plane).
    """
    _require(P.dim() == 3 and P.shape[-2:] == (3, 4), "P must be (B,3,4)", P)
    return _unit(_sign_aligned(P)[:, :, :3], dim=-2, eps=eps)


def world_origin_image(P: Tensor, eps: float = 1e-12) -> Tensor:
    """Homogeneous unit image of the world origin (P's column 4), sign aligned as vanishing_points.

    Args:
        P: (B,3,4).
    Returns:
        Wc: (B,3); the zero vector when the camera sits at the origin.
    """
    _require(P.dim() == 3 and P.shape[-2:] == (3, 4), "P must be (B,3,4)", P)
    return _unit(_sign_aligned(P)[:, :, 3], dim=-1, eps=eps)


def rescale_pixels(uv: Tensor, scale_x: Tensor, scale_y: Tensor, offset_x: Tensor | None = None,
                   offset_y: Tensor | None = None) -> Tensor:
    """Pixel coordinates after a resize by (scale_x, scale_y) = (W'/W, H'/H), then a pad (offset > 0) or crop.

    With pixel centres at integers, a resize maps u' = (u + 0.5) s - 0.5 (the convention of cv2.resize).

    Args:
        uv: (B,N,2) pixels; scale_x, scale_y: (B,); offset_x, offset_y: (B,) pixels, default 0.
    Returns:
        (B,N,2).
    """
    _require(uv.dim() == 3 and uv.shape[-1] == 2 and scale_x.shape == scale_y.shape == uv.shape[:1],
             "uv must be (B,N,2) and the scales (B,)", uv)
    scale = torch.stack([scale_x, scale_y], -1).unsqueeze(1)
    offset = torch.stack([torch.zeros_like(scale_x) if offset_x is None else offset_x,
                          torch.zeros_like(scale_y) if offset_y is None else offset_y], -1).unsqueeze(1)
    return (uv + 0.5) * scale - 0.5 + offset


def rescale_intrinsics(K: Tensor, scale_x: Tensor, scale_y: Tensor, offset_x: Tensor | None = None,
                       offset_y: Tensor | None = None) -> Tensor:
    """Intrinsics of an image resized by (scale_x, scale_y) = (W'/W, H'/H), then padded or cropped.

    The principal point moves like any pixel (rescale_pixels): px' = (px + 0.5) sx - 0.5 + ox; fx' = fx sx.

    Args:
        K: (B,3,3); scale_x, scale_y: (B,); offset_x, offset_y: (B,) pixels, default 0.
    Returns:
        K': (B,3,3).
    """
    _require(K.dim() == 3 and K.shape[-2:] == (3, 3) and scale_x.shape == scale_y.shape == K.shape[:1],
             "K must be (B,3,3) and the scales (B,)", K)
    fx, fy, px, py = matrix_to_intrinsics(K)
    principal = rescale_pixels(torch.stack([px, py], -1).unsqueeze(1), scale_x, scale_y, offset_x, offset_y)[:, 0]
    return intrinsics_matrix(fx * scale_x, fy * scale_y, principal[:, 0], principal[:, 1])


def horizontal_fov_to_focal(fov: Tensor, width: Tensor) -> Tensor:
    """Focal length in pixels, fx = W / (2 tan(fov / 2)), for a horizontal FoV (B,) in radians and width (B,)."""
    _require(fov.dim() == 1 and width.shape == fov.shape, "fov and width must be (B,)", fov)
    return width / (2.0 * torch.tan(fov / 2.0))


def carla_to_world(position: Tensor, pitch_deg: Tensor) -> tuple[Tensor, Tensor]:
    """CARLA's left-handed pose (x forward, y right, z up; pitch in degrees, positive nose-up) to W.

    Args:
        position: (B,3) metres in CARLA axes; pitch_deg: (B,) degrees.
    Returns:
        t: (B,3) in W (y = -y_carla); pitch: (B,) radians, positive looks down.
    """
    _require(position.dim() == 2 and position.shape[-1] == 3 and pitch_deg.shape == position.shape[:1],
             "position must be (B,3) and pitch_deg (B,)", position)
    flip = torch.tensor([1.0, -1.0, 1.0], dtype=position.dtype, device=position.device)
    return position * flip, -pitch_deg * (math.pi / 180.0)


def rectified_partner_centre(pitch: Tensor, t: Tensor, baseline: Tensor) -> Tensor:
    """Centre (B,3) in W of the right camera of a rectified rig whose left camera has (pitch (B,), t (B,3)):
    b metres along the left camera's -y (FLU: to its right). baseline: (B,)."""
    _require(t.dim() == 2 and t.shape[-1] == 3 and pitch.shape == baseline.shape == t.shape[:1],
             "t must be (B,3), pitch and baseline (B,)", t)
    right = torch.stack([torch.zeros_like(baseline), -baseline, torch.zeros_like(baseline)], -1)
    return t + (pitch_to_rotation(pitch) @ right.unsqueeze(-1)).squeeze(-1)


def optical_to_world_rotation(world_from_flu: Tensor) -> Tensor:
    """world_from_optical = R_wc A^T (B,3,3): the camera's optical axes (x right, y down, z forward) in W."""
    return world_to_optical_rotation(world_from_flu).transpose(-1, -2)


def rotation_to_quaternion(R: Tensor) -> Tensor:
    """Unit quaternions (B,4) as (x, y, z, w), w >= 0, of rotation matrices R (B,3,3) (Shepperd's method)."""
    _require(R.dim() == 3 and R.shape[-2:] == (3, 3), "R must be (B,3,3)", R)
    m = R
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    candidates = torch.stack([
        torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1], 1 + trace], -1),
        torch.stack([1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0],
                     m[:, 2, 1] - m[:, 1, 2]], -1),
        torch.stack([m[:, 0, 1] + m[:, 1, 0], 1 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2], m[:, 1, 2] + m[:, 2, 1],
                     m[:, 0, 2] - m[:, 2, 0]], -1),
        torch.stack([m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1],
                     m[:, 1, 0] - m[:, 0, 1]], -1)], 1)                      # (B,4,4), each proportional to q
    diag = torch.stack([trace, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    q = candidates[torch.arange(R.shape[0]), diag.argmax(-1)]               # the best conditioned one
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[:, 3:] < 0, -q, q)


def relative_optical_rotation(pitch: Tensor) -> Tensor:
    """Rotation from the reference camera's optical frame to that of a camera pitched by `pitch` relative to it.

    Convention: the reference camera's FLU frame is W (CVGL: the left camera); the other camera's
    world_from_flu is R_y(pitch), positive looks down. R_rel = A R_y(pitch)^T A^T, so that
    p_opt_other = R_rel p_opt_ref for a pure rotation.

    Args:
        pitch: (B,) radians.
    Returns:
        R_rel: (B,3,3).
    """
    _require(pitch.dim() == 1, "pitch must be (B,)", pitch)
    return world_to_optical_rotation(pitch_to_rotation(pitch)) @ _flu_to_optical(pitch).T


def stereo_extrinsics(pitch: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV's stereo extrinsics (stereoCalibrate / stereoRectify's R, T) of a rig whose left camera is W.

    Convention: W is the left camera's FLU frame (CVGL); the right camera has world_from_flu = R_y(pitch)
    and centre t in W. Then x_right_opt = R x_left_opt + T with R = A R_y(pitch)^T A^T and T = -R A t.

    Args:
        pitch: (B,) radians; t: (B,3) metres.
    Returns:
        R: (B,3,3); T: (B,3) metres.
    """
    _require(t.dim() == 2 and t.shape[-1] == 3 and pitch.shape == t.shape[:1], "t must be (B,3) and pitch (B,)", t)
    return rig_stereo_extrinsics(pitch_to_rotation(pitch), t)


def rig_stereo_extrinsics(world_from_flu: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV's stereo extrinsics (R, T) of a rig whose left camera is W and whose right camera has any orientation.

    Convention: W is the left camera's FLU frame; the right camera has world_from_flu (e.g. euler_to_rotation(roll,
    pitch, yaw), or pitch_to_rotation(pitch) as in stereo_extrinsics) and centre t in W. Then x_right_opt =
    R x_left_opt + T with R = A world_from_flu^T A^T and T = -R A t (stereoCalibrate's R, T).

    Args:
        world_from_flu: (B,3,3) the right camera's orientation in W; t: (B,3) its centre in W, metres.
    Returns:
        R: (B,3,3); T: (B,3) metres.
    """
    _require(world_from_flu.dim() == 3 and world_from_flu.shape[-2:] == (3, 3)
             and t.shape == (world_from_flu.shape[0], 3),
             f"world_from_flu must be (B,3,3) and t (B,3); t {tuple(t.shape)}", world_from_flu)
    A = _flu_to_optical(t)
    R = world_to_optical_rotation(world_from_flu) @ A.T
    T = -(R @ (A @ t.unsqueeze(-1))).squeeze(-1)
    return R, T


def depth_to_disparity(depth: Tensor, fx: Tensor, baseline: Tensor) -> Tensor:
    """d = fx b / depth: the disparity of pixels of a camera at the given depth along its optical axis.

    For a rectified pair this is the ordinary disparity; for any rig it is the d of the paper's back-projection
    (disparity_to_points returns the true point for it).

    Args:
        depth: (B,...) metres (inf: nothing there); fx: (B,) px; baseline: (B,) metres.
    Returns:
        d: (B,...) px in depth's dtype (fx b rounded to it first); depth 0 gives inf and inf gives 0, for the
        caller to mask.
    """
    _require(depth.dim() >= 1 and fx.shape == baseline.shape == depth.shape[:1], "depth must be (B,...), fx and "
             "baseline (B,)", depth)
    focal_baseline = (fx * baseline).to(depth.dtype).reshape(-1, *([1] * (depth.dim() - 1)))
    return focal_baseline / depth


def rectified_points_to_world(points: Tensor, R_rect: Tensor, world_from_flu: Tensor, centre: Tensor) -> Tensor:
    """Points given in a camera's rectified frame (e.g. cv2.reprojectImageTo3D with stereoRectify's Q) to W.

    Convention: R_rect is cv2.stereoRectify's R1 (or R2) of the camera, x_rect = R_rect x_opt about the same centre;
    the camera has world_from_flu and centre in W, so X = world_from_flu A^T R_rect^T x_rect + centre.

    Args:
        points: (B,N,3) in the rectified optical frame (x right, y down, z forward), metres.
        R_rect: (B,3,3); world_from_flu: (B,3,3) the camera's orientation in W; centre: (B,3) its centre in W.
    Returns:
        (B,N,3) in W.
    """
    B = R_rect.shape[0]
    _require(points.dim() == 3 and points.shape[0] == B and points.shape[-1] == 3 and R_rect.shape == (B, 3, 3)
             and world_from_flu.shape == (B, 3, 3) and centre.shape == (B, 3),
             f"points must be (B,N,3), R_rect and world_from_flu (B,3,3), centre (B,3) with B={B}; "
             f"world_from_flu {tuple(world_from_flu.shape)}, centre {tuple(centre.shape)}", points)
    world_from_rect = optical_to_world_rotation(world_from_flu) @ R_rect.transpose(-1, -2)
    return points @ world_from_rect.transpose(-1, -2) + centre.unsqueeze(1)


def rectified_disparity_to_depth(uv: Tensor, disparity: Tensor, K: Tensor, R_rect: Tensor,
                                 focal_baseline: Tensor) -> Tensor:
    """Depth along a camera's own optical axis of its pixels, from the disparity its rectified view has there.

    Convention: R_rect is cv2.stereoRectify's R1 or R2 for this camera, x_rect = R_rect x_opt (same centre);
    the rectified pair shares a focal length f' and a baseline B', so a pixel of the rectified view with
    disparity d sees depth Z' = f' B' / d along the rectified axis (focal_baseline = f' B' = |P2[0,3]|, or
    |P2[1,3]| for a vertical pair). The ray r = K^-1 (u, v, 1) of pixel uv has depth 1 in the camera's frame and
    (R_rect r)_z in the rectified one, so the point is r Z' / (R_rect r)_z and its depth Z' / (R_rect r)_z.

    Args:
        uv: (B,N,2) pixels of the original (unrectified) image.
        disparity: (B,N) the rectified view's disparity at the rectified position of each pixel, > 0.
        K: (B,3,3) original intrinsics; R_rect: (B,3,3); focal_baseline: (B,) pixels x metres.
    Returns:
        depth: (B,N) metres along the original optical axis.
    """
    B = K.shape[0]
    _require(uv.dim() == 3 and uv.shape[0] == B and uv.shape[-1] == 2 and disparity.shape == uv.shape[:2]
             and R_rect.shape == K.shape == (B, 3, 3) and focal_baseline.shape == (B,),
             f"uv must be (B,N,2), disparity (B,N), K and R_rect (B,3,3), focal_baseline (B,) with B={B}; "
             f"disparity {tuple(disparity.shape)}", uv)
    rays = torch.cat([uv, torch.ones_like(uv[..., :1])], -1) @ torch.linalg.inv(K).transpose(-1, -2)
    rect_z = rays @ R_rect[:, 2].unsqueeze(-1)
    return focal_baseline.unsqueeze(-1) / disparity / rect_z.squeeze(-1)


def rotation_homography(K: Tensor, R: Tensor, K2: Tensor | None = None) -> Tensor:
    """G = K2 R K^-1: where a pixel of one camera lands in a camera rotated by R about the same centre.

    Args:
        K: (B,3,3) intrinsics of the first camera (and of the second unless K2); R: (B,3,3) optical-to-optical
        rotation (relative_optical_rotation); K2: (B,3,3) the second camera's, or None (K).
    Returns:
        G: (B,3,3) acting on homogeneous pixels (pixel centres at integers).
    """
    K2 = K if K2 is None else K2
    _require(K.dim() == 3 and K.shape[-2:] == (3, 3) and R.shape == K.shape == K2.shape,
             "K, R (and K2) must all be (B,3,3)", R)
    return K2 @ R @ torch.linalg.inv(K)


def homography_grid(homography: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """grid_sample's sampling grid of a homography: where each output pixel x reads the input, G x.

    Args:
        homography: (B,3,3) from output pixels to input pixels (pixel centres at integers); height, width: of
        both images.
    Returns:
        grid: (B,H,W,2) in grid_sample's normalised coordinates (align_corners=False), -2 (outside) where G x
        falls behind the camera; valid: (B,1,H,W) 1 where G x falls inside the input image.
    """
    G = homography
    _require(G.dim() == 3 and G.shape[-2:] == (3, 3), "homography must be (B,3,3)", G)
    v, u = torch.meshgrid(torch.arange(height, dtype=G.dtype, device=G.device),
                          torch.arange(width, dtype=G.dtype, device=G.device), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, -1, 3)
    mapped = pixels @ G.transpose(-1, -2)
    z = mapped[..., 2:]
    front = z > 1e-9
    uv = mapped[..., :2] / torch.where(front, z, torch.ones_like(z))
    # grid_sample's normalised coordinates with align_corners=False: pixel centre i at (2i + 1) / n - 1
    grid = torch.stack([(2 * uv[..., 0] + 1) / width - 1, (2 * uv[..., 1] + 1) / height - 1], -1)
    grid = torch.where(front, grid, torch.full_like(grid, -2.0)).reshape(-1, height, width, 2)
    valid = (grid.abs() <= 1).all(-1, keepdim=True).permute(0, 3, 1, 2)
    return grid, valid


def warp_by_homography(image: Tensor, homography: Tensor) -> tuple[Tensor, Tensor]:
    """Resample `image` at G x for every pixel x of the output (bilinear), G the homography, e.g. to undo a
    rotation between views.

    Args:
        image: (B,C,H,W); homography: (B,3,3) from output pixels to input pixels (pixel centres at integers).
    Returns:
        warped: (B,C,H,W), zero where H x falls outside the image or behind the camera;
        valid: (B,1,H,W) 1 where it falls inside.
    """
    G = homography
    _require(image.dim() == 4 and G.shape == (image.shape[0], 3, 3), "image must be (B,C,H,W), homography (B,3,3)", G)
    grid, valid = homography_grid(G, *image.shape[-2:])
    warped = torch.nn.functional.grid_sample(image, grid.to(image.dtype), mode="bilinear", padding_mode="zeros",
                                             align_corners=False)
    return warped, valid.to(image.dtype)


# --- two-view geometry (the calibration solver, model/solver/) -------------------------------------------------


def skew(v: Tensor) -> Tensor:
    """Cross-product matrices [v]x, so that [v]x w = v x w.

    Args:
        v: (B,3).
    Returns:
        (B,3,3) = [[0,-z,y],[z,0,-x],[-y,x,0]].
    """
    _require(v.dim() == 2 and v.shape[-1] == 3, "v must be (B,3)", v)
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1),
                        torch.stack([-y, x, zero], -1)], -2)


def axis_angle_to_rotation(w: Tensor) -> Tensor:
    """Rotation matrices exp([w]x) of rotation vectors (axis times angle, radians; cv2.Rodrigues' convention).

    Rodrigues' formula R = I + A [w]x + B [w]x^2 (A = sin t / t, B = (1 - cos t) / t^2, t = |w|), with their
    Taylor series below t = 1e-4 so that the value and both autograd modes are exact and finite at w = 0.
    torch.linalg.matrix_exp gives the same but its first call imports torch._dynamo (3 s of every calibrate).

    Args:
        w: (B,3) rotation vectors.
    Returns:
        R: (B,3,3).
    """
    _require(w.dim() == 2 and w.shape[-1] == 3, "w must be (B,3)", w)
    t2 = (w * w).sum(-1)
    small = t2 < 1e-8
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))       # no sqrt(0): its derivative is infinite
    A = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(t) / t)
    B = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(t)) / (t * t))
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + A[:, None, None] * K + B[:, None, None] * (K @ K)


def rotation_to_axis_angle(R: Tensor) -> Tensor:
    """Rotation vectors (B,3), angle in [0, pi], of rotation matrices R (B,3,3) (inverse of axis_angle_to_rotation)."""
    q = rotation_to_quaternion(R)                                        # (x, y, z, w), w >= 0
    v, w = q[:, :3], q[:, 3]
    s = v.norm(dim=-1)
    # 2 atan2(s, w) / s tends to 2 / w as the angle goes to 0
    scale = torch.where(s > 1e-12, 2.0 * torch.atan2(s, w) / s.clamp_min(1e-12), 2.0 / w.clamp_min(1e-12))
    return v * scale.unsqueeze(-1)


def rotation_to_euler(world_from_flu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(roll, pitch, yaw), each (B,) radians, of R = R_z(yaw) R_y(pitch) R_x(roll) (inverse of euler_to_rotation).

    Convention: as euler_to_rotation (pitch positive looks down, yaw positive turns left, roll positive tilts the
    left side up); pitch in [-pi/2, pi/2], gimbal lock at |pitch| = pi/2.

    Args:
        world_from_flu: (B,3,3).
    Returns:
        roll, pitch, yaw: (B,) each.
    """
    _require(world_from_flu.dim() == 3 and world_from_flu.shape[-2:] == (3, 3), "world_from_flu must be (B,3,3)",
             world_from_flu)
    m = world_from_flu
    # row 2 is (-sin p, cos p sin r, cos p cos r), column 0 is cos p (cos y, sin y, .)
    pitch = torch.atan2(-m[:, 2, 0], torch.sqrt(m[:, 0, 0] ** 2 + m[:, 1, 0] ** 2))
    return torch.atan2(m[:, 2, 1], m[:, 2, 2]), pitch, torch.atan2(m[:, 1, 0], m[:, 0, 0])


def rig_to_stereo_extrinsics(roll: Tensor, pitch: Tensor, yaw: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV's stereo extrinsics of a rig whose right camera is rotated by (roll, pitch, yaw) and centred at t.

    Convention: W is the left camera's FLU frame; the right camera has world_from_flu = euler_to_rotation(roll,
    pitch, yaw) and centre t in W. x_right_opt = R x_left_opt + T with R = A E^T A^T, T = -R A t (stereo_extrinsics
    for pitch only).

    Args:
        roll, pitch, yaw: (B,) radians; t: (B,3) metres (or any unit: T scales with it).
    Returns:
        R: (B,3,3); T: (B,3).
    """
    _require(t.dim() == 2 and t.shape[-1] == 3 and roll.shape == pitch.shape == yaw.shape == t.shape[:1],
             "t must be (B,3) and roll, pitch, yaw (B,)", t)
    return rig_stereo_extrinsics(euler_to_rotation(roll, pitch, yaw), t)


def stereo_extrinsics_to_rig(R: Tensor, T: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The right camera's (roll, pitch, yaw, centre t in W) from OpenCV's stereo extrinsics (inverse of
    rig_to_stereo_extrinsics).

    Convention: x_right_opt = R x_left_opt + T; W is the left camera's FLU frame, so world_from_flu = A^T R^T A
    and t = -A^T R^T T (a unit T gives the unit direction of t).

    Args:
        R: (B,3,3); T: (B,3).
    Returns:
        roll, pitch, yaw: (B,) radians; t: (B,3) in T's unit.
    """
    _require(R.dim() == 3 and R.shape[-2:] == (3, 3) and T.shape == (R.shape[0], 3), "R must be (B,3,3) and T (B,3)",
             T)
    A = _flu_to_optical(R)
    Rt = R.transpose(-1, -2)
    roll, pitch, yaw = rotation_to_euler(A.T @ Rt @ A)
    return roll, pitch, yaw, -(A.T @ (Rt @ T.unsqueeze(-1))).squeeze(-1)


def fundamental_from_pose(K1: Tensor, K2: Tensor, R: Tensor, T: Tensor) -> Tensor:
    """Fundamental matrix F = K2^-T [T]x R K1^-1 of a camera pair, so that x2^T F x1 = 0 for homogeneous pixels.

    Convention: x_2_opt = R x_1_opt + T (OpenCV's stereo extrinsics, camera 1 = left); pixels with centres at
    integers. F is defined up to scale; this one keeps T's scale.

    Args:
        K1, K2: (B,3,3); R: (B,3,3); T: (B,3).
    Returns:
        F: (B,3,3).
    """
    _require(K1.dim() == 3 and K1.shape[-2:] == (3, 3) and K2.shape == R.shape == K1.shape
             and T.shape == (K1.shape[0], 3), f"K1, K2, R must be (B,3,3) and T (B,3); T {tuple(T.shape)}", K1)
    K1_inv = torch.linalg.inv(K1)
    K2_inv = K1_inv if K2 is K1 else torch.linalg.inv(K2)   # one camera's K twice: inverted once
    return K2_inv.transpose(-1, -2) @ skew(T) @ R @ K1_inv


def _homogeneous(uv: Tensor) -> Tensor:
    return torch.cat([uv, torch.ones_like(uv[..., :1])], -1)


def sampson_distance(F: Tensor, x1: Tensor, x2: Tensor, eps: float = 1e-18) -> Tensor:
    """Signed Sampson distance of correspondences to the epipolar geometry F, in pixels.

    The first-order distance of (x1, x2) from the variety x2^T F x1 = 0 in the joint 4D pixel space:
    e = x2^T F x1 / sqrt((F x1)_0^2 + (F x1)_1^2 + (F^T x2)_0^2 + (F^T x2)_1^2). e^2 is cv2.sampsonDistance;
    the sign (that of x2^T F x1) makes e a smooth least-squares residual. Invariant to the scale of F.

    Args:
        F: (B,3,3); x1: (B,N,2) pixels of image 1; x2: (B,N,2) pixels of image 2.
    Returns:
        e: (B,N) pixels.
    """
    _require(F.dim() == 3 and F.shape[-2:] == (3, 3) and x1.dim() == 3 and x1.shape == x2.shape
             and x1.shape[0] == F.shape[0] and x1.shape[-1] == 2,
             f"F must be (B,3,3) and x1, x2 (B,N,2); x2 {tuple(x2.shape)}", x1)
    # F [x1; 1] and F^T [x2; 1] without building the homogeneous points (a third of the time in the solver's batches)
    f_x1 = x1 @ F[..., :2].transpose(-1, -2) + F[..., 2].unsqueeze(-2)  # epipolar lines in image 2
    ft_x2 = x2 @ F[:, :2, :] + F[:, 2, :].unsqueeze(-2)                # epipolar lines in image 1
    numerator = (x2 * f_x1[..., :2]).sum(-1) + f_x1[..., 2]
    denominator = f_x1[..., 0] ** 2 + f_x1[..., 1] ** 2 + ft_x2[..., 0] ** 2 + ft_x2[..., 1] ** 2
    return numerator / torch.sqrt(denominator.clamp_min(eps))


def homography_transfer(H: Tensor, uv: Tensor) -> Tensor:
    """Pixels mapped by homographies: the dehomogenised H (u, v, 1).

    Args:
        H: (B,3,3); uv: (B,N,2) pixels (centres at integers).
    Returns:
        (B,N,2); points mapped to infinity come back non-finite.
    """
    _require(H.dim() == 3 and H.shape[-2:] == (3, 3) and uv.dim() == 3 and uv.shape[0] == H.shape[0]
             and uv.shape[-1] == 2, f"H must be (B,3,3) and uv (B,N,2); uv {tuple(uv.shape)}", H)
    mapped = _homogeneous(uv) @ H.transpose(-1, -2)
    return mapped[..., :2] / mapped[..., 2:]


def triangulate_points(P1: Tensor, P2: Tensor, x1: Tensor, x2: Tensor) -> Tensor:
    """Points seen at x1 by camera P1 and at x2 by P2, by the homogeneous linear (DLT) method of
    cv2.triangulatePoints: the right singular vector of the smallest singular value of the 4x4 system
    [u1 P1_2 - P1_0; v1 P1_2 - P1_1; u2 P2_2 - P2_0; v2 P2_2 - P2_1]. Differentiable (distinct singular values).

    Args:
        P1, P2: (B,3,4); x1, x2: (B,N,2) pixels.
    Returns:
        points: (B,N,3) in the frame of the P's; non-finite for points at infinity.
    """
    _require(P1.dim() == 3 and P1.shape[-2:] == (3, 4) and P2.shape == P1.shape and x1.dim() == 3
             and x1.shape == x2.shape and x1.shape[0] == P1.shape[0] and x1.shape[-1] == 2,
             f"P1, P2 must be (B,3,4) and x1, x2 (B,N,2); x1 {tuple(x1.shape)}", P1)

    def rows(P: Tensor, uv: Tensor) -> Tensor:
        P = P.unsqueeze(1)                                               # (B,1,3,4)
        return torch.stack([uv[..., 0:1] * P[:, :, 2] - P[:, :, 0], uv[..., 1:2] * P[:, :, 2] - P[:, :, 1]], -2)

    system = torch.cat([rows(P1, x1), rows(P2, x2)], -2)                  # (B,N,4,4)
    homog = torch.linalg.svd(system).Vh[..., -1, :]
    return homog[..., :3] / homog[..., 3:]


def midpoint_depths(K1: Tensor, K2: Tensor, R: Tensor, T: Tensor, x1: Tensor, x2: Tensor) -> tuple[Tensor, Tensor]:
    """Depths of matched pixels along both cameras' optical axes by the midpoint method (closed form, cheap).

    Convention: x_2_opt = R x_1_opt + T (OpenCV's stereo extrinsics). The rays r1 = K1^-1 x1 (depth 1 in camera 1)
    and r2 = K2^-1 x2 (depth 1 in camera 2, R^T r2 in camera 1's frame from its centre c = -R^T T) come closest
    at r1 z1 and c + R^T r2 z2: the 2x2 normal equations of min |r1 z1 - c - R^T r2 z2|^2. A negative depth puts
    the point behind that camera (cheirality); parallel rays give non-finite depths.

    Args:
        K1, K2, R: (B,3,3); T: (B,3); x1, x2: (B,N,2) pixels.
    Returns:
        z1, z2: (B,N) depths along camera 1's and camera 2's optical axes, in T's unit.
    """
    return midpoint_triangulation(K1, K2, R, T, x1, x2)[:2]


def midpoint_triangulation(K1: Tensor, K2: Tensor, R: Tensor, T: Tensor, x1: Tensor,
                           x2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """midpoint_depths' z1, z2 and the angle between the two rays (rad, in [0, pi]): the parallax that tells
    whether a match can be placed at all (rays closer than the noise can land on either side of a camera).

    Args:
        K1, K2, R: (B,3,3); T: (B,3); x1, x2: (B,N,2) pixels.
    Returns:
        z1, z2, angle: (B,N) each.
    """
    _require(K1.dim() == 3 and K1.shape[-2:] == (3, 3) and K2.shape == R.shape == K1.shape
             and T.shape == (K1.shape[0], 3) and x1.dim() == 3 and x1.shape == x2.shape
             and x1.shape[0] == K1.shape[0] and x1.shape[-1] == 2,
             f"K1, K2, R must be (B,3,3), T (B,3) and x1, x2 (B,N,2); x1 {tuple(x1.shape)}", K1)
    K1_inv = torch.linalg.inv(K1)
    K2_inv = K1_inv if K2 is K1 else torch.linalg.inv(K2)
    r1 = _homogeneous(x1) @ K1_inv.transpose(-1, -2)
    r2 = _homogeneous(x2) @ K2_inv.transpose(-1, -2) @ R                          # (R^T r2) as rows
    c = -(R.transpose(-1, -2) @ T.unsqueeze(-1)).squeeze(-1).unsqueeze(1)          # (B,1,3)
    a, b, e = (r1 * r1).sum(-1), -(r1 * r2).sum(-1), (r2 * r2).sum(-1)
    g1, g2 = (r1 * c).sum(-1), -(r2 * c).sum(-1)
    det = a * e - b * b
    angle = torch.acos((-b / torch.sqrt(a * e)).clamp(-1.0, 1.0))
    return (e * g1 - b * g2) / det, (a * g2 - b * g1) / det, angle


def undistort_division(uv: Tensor, K: Tensor, coeffs: Tensor) -> Tensor:
    """Undistorted pixels of distorted ones under the radial division model (Fitzgibbon's, two terms):
    x_u = x_d / (1 + l1 r^2 + l2 r^4), x in normalised coordinates K^-1 (u, v, 1) (r^2 = x^2 + y^2 of the distorted
    point), so l1, l2 are dimensionless like OpenCV's k1, k2 (l1 ~ k1 for small distortion; division_to_opencv
    converts). Closed form both ways of the solver's use: the residual needs the undistorted point of a match.

    Args:
        uv: (B,N,2) distorted pixels; K: (B,3,3); coeffs: (B,2) (l1, l2).
    Returns:
        (B,N,2) undistorted pixels of the same K.
    """
    _require(uv.dim() == 3 and uv.shape[-1] == 2 and K.shape == (uv.shape[0], 3, 3) and coeffs.shape == (uv.shape[0], 2),
             f"uv must be (B,N,2), K (B,3,3), coeffs (B,2); coeffs {tuple(coeffs.shape)}", uv)
    fx, fy, px, py = (v.unsqueeze(-1) for v in matrix_to_intrinsics(K))
    x, y = (uv[..., 0] - px) / fx, (uv[..., 1] - py) / fy
    r2 = x * x + y * y
    scale = 1.0 / (1.0 + coeffs[:, :1] * r2 + coeffs[:, 1:] * r2 * r2)
    return torch.stack([px + fx * x * scale, py + fy * y * scale], -1)


def division_to_opencv(coeffs: Tensor, r_max: Tensor, samples: int = 64) -> Tensor:
    """OpenCV's (k1, k2) (x_d = x_u (1 + k1 r_u^2 + k2 r_u^4)) nearest to division coefficients (l1, l2) over
    distorted normalised radii 0..r_max: linear least squares on r_d / r_u - 1 = k1 r_u^2 + k2 r_u^4 at `samples`
    radii (the two models differ beyond second order, so the fit is exact only near the centre).

    Args:
        coeffs: (B,2) (l1, l2); r_max: (B,) the largest distorted normalised radius (the image corner).
    Returns:
        (B,2) (k1, k2).
    """
    _require(coeffs.dim() == 2 and coeffs.shape[-1] == 2 and r_max.shape == coeffs.shape[:1],
             f"coeffs must be (B,2) and r_max (B,); r_max {tuple(r_max.shape)}", coeffs)
    r_d = r_max.unsqueeze(-1) * torch.linspace(0.05, 1.0, samples, dtype=coeffs.dtype)
    r_u = r_d / (1.0 + coeffs[:, :1] * r_d ** 2 + coeffs[:, 1:] * r_d ** 4)
    A = torch.stack([r_u ** 2, r_u ** 4], -1)
    b = (r_d / r_u - 1.0).unsqueeze(-1)
    return torch.linalg.lstsq(A, b).solution.squeeze(-1)
