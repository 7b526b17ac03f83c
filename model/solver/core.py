"""The model and its least squares: the local parameters (_Model) and their updates, the residuals (Sampson's or
a rotation's transfer error, undistorted, whitened) and the prior rows, the robust cost with its cheirality cap,
finite-difference Jacobians, Levenberg-Marquardt batched over starts, the posterior covariance, triangulated depths."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model import camera
from model.solver.config import DISTORTION_COLUMNS, DISTORTION_NAMES, DTYPE, SIDE_SIGMA
from model.solver.priors import _band_row, _prior_rows

JACOBIAN_STEP = 1e-7   # the finite differences' step in every local parameter (log f, rad, px, l1): errors of ~1e-7
                       # of a derivative (curvature x step; rounding 1e-16 / step), far below what LM and the
                       # covariance notice


@dataclass
class _Model:
    """Which local parameters a model has: log f (unless held: a focal profile), rotation increment (3), t on the
    sphere (2), pp (2), aspect, the right camera's focal ratio."""
    translation: bool
    principal_point: bool
    aspect: bool
    focal: bool = True
    distortion: int = 0     # radial division terms fitted per camera: 0, 1 (l1) or 2 (l1, l2)
    ratio: bool = False     # log(f_right / f_left) fitted (a prior "focal_ratio"): each camera its own f

    @property
    def names(self) -> tuple:
        names = (("log_f",) if self.focal else ()) + ("w1", "w2", "w3") + (("t1", "t2") if self.translation else ())
        names += (("px", "py") if self.principal_point else ()) + (("log_aspect",) if self.aspect else ())
        return names + (("log_ratio",) if self.ratio else ()) + DISTORTION_NAMES[self.distortion]

    def index(self, name: str) -> int:
        return self.names.index(name)


def _tangent_basis(T: torch.Tensor) -> torch.Tensor:
    """(B,3,2) two unit vectors orthogonal to each unit T (B,3): the sphere's local coordinates at T."""
    axis = torch.zeros_like(T)
    axis[torch.arange(T.shape[0]), T.abs().argmin(-1)] = 1.0          # the axis least aligned with T
    e1 = torch.nn.functional.normalize(torch.linalg.cross(T, axis), dim=-1)
    return torch.stack([e1, torch.linalg.cross(T, e1)], -1)


def _apply(state: dict, delta: torch.Tensor, model: _Model) -> dict:
    """The state moved by local increments delta (B,p): f and pp additively, R on SO(3), T on the sphere."""
    out = dict(state)
    at = lambda name, n=1: delta[:, model.index(name):model.index(name) + n]
    if model.focal:
        out["log_f"] = state["log_f"] + at("log_f")[:, 0]
    out["R"] = camera.axis_angle_to_rotation(at("w1", 3)) @ state["R"]
    if model.translation:
        moved = state["T"] + (state["basis"] @ at("t1", 2).unsqueeze(-1)).squeeze(-1)
        out["T"] = moved / moved.norm(dim=-1, keepdim=True)
    if model.principal_point:
        out["pp"] = state["pp"] + at("px", 2)
    if model.aspect:
        out["log_aspect"] = state["log_aspect"] + at("log_aspect")[:, 0]
    if model.ratio:
        out["log_ratio"] = state["log_ratio"] + at("log_ratio")[:, 0]
    if model.distortion:
        columns = [DISTORTION_COLUMNS[name] for name in DISTORTION_NAMES[model.distortion]]
        step = torch.zeros_like(state["dist"])
        step[:, columns] = at(DISTORTION_NAMES[model.distortion][0], len(columns))
        out["dist"] = state["dist"] + step
    return out


def _intrinsics(state: dict) -> torch.Tensor:
    """(B,3,3) K of the left camera (of both where the state has no focal ratio)."""
    f = torch.exp(state["log_f"])
    return camera.intrinsics_matrix(f, f * torch.exp(state["log_aspect"]), state["pp"][:, 0], state["pp"][:, 1])


def _both_intrinsics(state: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, K2) of the left and the right camera, K2 the same tensor as K where the state has no focal ratio (built
    once: the solver asks for both in every residual)."""
    K = _intrinsics(state)
    return K, (K if "log_ratio" not in state else _intrinsics_right(state))


def _intrinsics_right(state: dict) -> torch.Tensor:
    """(B,3,3) K of the right camera: the left one's with both focal lengths times exp(log_ratio) (same pixel
    aspect and principal point: two views cannot tell the principal points apart from the rotation)."""
    if "log_ratio" not in state:
        return _intrinsics(state)
    f = torch.exp(state["log_f"] + state["log_ratio"])
    return camera.intrinsics_matrix(f, f * torch.exp(state["log_aspect"]), state["pp"][:, 0], state["pp"][:, 1])


def _undistorted(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,N,2) both images' matches undistorted by each camera's division terms (state "dist": l1, l2 of the
    left camera, then the right's; none: the matches as they are)."""
    B = state["R"].shape[0]
    x1, x2 = x1.expand(B, -1, -1), x2.expand(B, -1, -1)
    if "dist" not in state:
        return x1, x2
    K, K2 = _both_intrinsics(state)
    return (camera.undistort_division(x1, K, state["dist"][:, :2]),
            camera.undistort_division(x2, K2, state["dist"][:, 2:]))


def _data_residuals(state: dict, x1: torch.Tensor, x2: torch.Tensor, model: _Model) -> torch.Tensor:
    """(B,N,c) pixel residuals of the undistorted matches: the signed Sampson distance (c = 1) or, for a rotation,
    half the transfer errors both ways (c = 4), whose squared norm approximates the 4D geometric error as
    Sampson's does."""
    K, K2 = _both_intrinsics(state)
    u1, u2 = _undistorted(state, x1, x2)
    if model.translation:
        F = camera.fundamental_from_pose(K, K2, state["R"], state["T"])
        rows = camera.sampson_distance(F, u1, u2).unsqueeze(-1)
    else:
        H = camera.rotation_homography(K, state["R"], K2)
        rows = 0.5 * torch.cat([u2 - camera.homography_transfer(H, u1),
                                u1 - camera.homography_transfer(torch.linalg.inv(H), u2)], -1)
    return rows * _magnification(state, x1, x2, u1, u2) if "dist" in state else rows


def _magnification(state: dict, x1: torch.Tensor, x2: torch.Tensor, u1: torch.Tensor,
                   u2: torch.Tensor) -> torch.Tensor:
    """(B,N,1) how much a residual in undistorted pixels grows back in the distorted image where the matches were
    measured (to first order the radial scale |x_d - pp| / |x_u - pp|, both images' mean): without it an
    undistortion that shrinks the image towards the principal point would shrink every residual and win."""
    pp = state["pp"].unsqueeze(1)
    ratio = lambda x, u: ((x - pp).norm(dim=-1) + 1.0) / ((u - pp).norm(dim=-1) + 1.0)   # +1 px: the centre
    return (0.5 * (ratio(x1.expand_as(u1), u1) + ratio(x2.expand_as(u2), u2))).unsqueeze(-1)


def _reported(state: dict) -> dict:
    """What the priors and the result speak of, as (B,) tensors: log fx, log fy, px, py, angles, t direction."""
    R = state["R"]
    T = state.get("T", torch.zeros(R.shape[0], 3, dtype=R.dtype))    # a rotation has no t: u comes out 0
    roll, pitch, yaw, u = camera.stereo_extrinsics_to_rig(R, T)
    return {"log_fx": state["log_f"], "log_fy": state["log_f"] + state["log_aspect"], "px": state["pp"][:, 0],
            "py": state["pp"][:, 1], "pitch": pitch, "yaw": yaw, "roll": roll, "ux": u[:, 0], "uy": u[:, 1],
            "uz": u[:, 2], "log_aspect": state["log_aspect"],
            **({"log_ratio": state["log_ratio"]} if "log_ratio" in state else {}),
            **({name: state["dist"][:, i] for name, i in DISTORTION_COLUMNS.items()} if "dist" in state else {})}


def _residuals(state: dict, delta: torch.Tensor, data: dict, model: _Model) -> tuple[torch.Tensor, torch.Tensor]:
    """Whitened data residuals (B,N,c) (pixels / noise) and prior rows (B,P) at state + delta."""
    moved = _apply(state, delta, model)
    data_rows = _data_residuals(moved, data["x1"], data["x2"], model) / data["noise"].unsqueeze(-1)
    reported = _reported(moved)
    values = torch.stack([reported[name] for name, _, _ in data["prior_rows"]], -1)
    prior_rows = (values - data["prior_mu"]) / data["prior_sigma"]
    if data.get("side"):   # one-sided: zero (no cost, no gradient) while the right camera is SIDE_SIGMA right
        prior_rows = torch.cat([prior_rows, torch.relu(reported["uy"] / SIDE_SIGMA + 1.0).unsqueeze(-1)], -1)
    if data.get("band") is not None and model.focal:   # flat inside the band, walls outside
        prior_rows = torch.cat([prior_rows, _band_row(reported["log_fx"], data["band"]).unsqueeze(-1)], -1)
    return data_rows, prior_rows


def _robust(s: torch.Tensor, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Robust loss rho(s) of squared whitened residuals s and its IRLS weight rho'(s)."""
    c2 = config["loss_scale"] ** 2
    if config["loss"] == "cauchy":
        return c2 * torch.log1p(s / c2), 1.0 / (1.0 + s / c2)
    root = torch.sqrt(s)
    inside = root <= config["loss_scale"]
    return (torch.where(inside, s, 2.0 * config["loss_scale"] * root - c2),
            torch.where(inside, torch.ones_like(s), config["loss_scale"] / root.clamp_min(1e-12)))


def _behind(state: dict, data: dict, model: _Model) -> torch.Tensor:
    """(B,N) matches that triangulate clearly behind either camera (rays apart by more than 3 noise / f).

    Sampson's error cannot see the side of the cameras on which a match lands; a wrong (R, t) that fits the
    inliers of a mostly planar scene plus a few mismatches puts some of them behind, the true one none. Rays
    closer than the noise (points near infinity, or near the epipole) can land on either side: they are not judged.
    """
    if not model.translation:
        return torch.zeros(data["x1"].shape[:2], dtype=torch.bool).expand(state["R"].shape[0], -1)
    with torch.no_grad():
        z1, z2, angle = camera.midpoint_triangulation(*_both_intrinsics(state), state["R"], state["T"],
                                                      *_undistorted(state, data["x1"], data["x2"]))
        apart = angle > 3.0 * data["noise"] / torch.exp(state["log_f"]).unsqueeze(-1)
        return ((z1 <= 0) | (z2 <= 0)) & apart


def _behind_mask(state: dict, data: dict, model: _Model) -> torch.Tensor:
    """_behind, or the mask the data hold ("behind": a profile judges every f with the fit's behind matches, so
    that one match changing side, a jump of one cap, does not read as information about f)."""
    held = data.get("behind")
    return _behind(state, data, model) if held is None else held.expand(state["R"].shape[0], -1)


def _cost(state: dict, data: dict, model: _Model, config: dict) -> torch.Tensor:
    """(B,) robust cost: sum of rho over matches (a match behind a camera costs what one 5 sigma off does) plus
    the squared prior rows."""
    return _cost_and_behind(state, data, model, config)[0]


def _cost_and_behind(state: dict, data: dict, model: _Model, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(_cost (B,), the behind mask (B,N) it used): LM hands the mask on to the normal equations at that state."""
    zero = torch.zeros(state["R"].shape[0], len(model.names), dtype=DTYPE)
    rows, prior = _residuals(state, zero, data, model)
    rho = _robust((rows ** 2).sum(-1), config)[0]
    cap = _robust(torch.tensor(25.0 * config["loss_scale"] ** 2, dtype=DTYPE), config)[0]
    behind = _behind_mask(state, data, model)
    return (torch.where(behind, cap, rho) * data["weight"]).sum(-1) + (prior ** 2).sum(-1), behind


def _jacobian(state: dict, data: dict, model: _Model) -> tuple:
    """Residuals and their Jacobians w.r.t. the local parameters, (B,N,c), (B,P), (B,N,c,p), (B,P,p).

    Forward differences in one batch: every start is repeated p times and copy k moves by JACOBIAN_STEP along
    parameter k's tangent. Forward-mode autograd (torch.func.jvp) gives the same columns but, with torch 2.13 on
    the CPU, every product of a dual tensor with a plain one (each constant, each datum) goes through a Python
    decomposition (~0.5 ms an operation): that made the Jacobians 70 % of a solve's time.
    """
    B, p = state["R"].shape[0], len(model.names)
    rows, prior = _residuals(state, torch.zeros(B, p, dtype=DTYPE), data, model)
    repeated = {k: v.repeat_interleave(p, 0) for k, v in state.items()}
    moved_rows, moved_prior = _residuals(repeated, JACOBIAN_STEP * torch.eye(p, dtype=DTYPE).repeat(B, 1), data, model)
    n, c = rows.shape[1:]
    j_rows = (moved_rows.view(B, p, n, c) - rows.unsqueeze(1)) / JACOBIAN_STEP
    j_prior = (moved_prior.view(B, p, -1) - prior.unsqueeze(1)) / JACOBIAN_STEP
    return rows, prior, j_rows.permute(0, 2, 3, 1), j_prior.transpose(-1, -2)


def central_jacobian(fn, z0: torch.Tensor) -> torch.Tensor:
    """(m,k) Jacobian of fn: (k,) -> (m,) at z0 by central differences (see _jacobian: why not torch.func.jacfwd;
    its first mixed operation also imports torch._dynamo, 3 s of a calibrate)."""
    columns = []
    for k in range(z0.shape[0]):
        step = torch.zeros_like(z0)
        step[k] = 1e-6
        columns.append((fn(z0 + step) - fn(z0 - step)) / 2e-6)
    return torch.stack(columns, -1)


def _normal_equations(state: dict, data: dict, model: _Model, config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Gauss-Newton Hessian (B,p,p) and gradient (B,p) of the IRLS-weighted whitened residuals at the state."""
    B, p = state["R"].shape[0], len(model.names)
    rows, prior, j_rows, j_prior = _jacobian(state, data, model)
    weight = torch.where(_behind_mask(state, data, model), 0.0, _robust((rows ** 2).sum(-1), config)[1]) * data["weight"]
    root_w = torch.sqrt(weight)[..., None]
    J = torch.cat([(root_w[..., None] * j_rows).reshape(B, -1, p), j_prior], 1)
    r = torch.cat([(root_w * rows).reshape(B, -1), prior], 1)
    return J.transpose(-1, -2) @ J, (J.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)


def _select(accept: torch.Tensor, new: dict, old: dict) -> dict:
    out = {}
    for key, value in old.items():
        mask = accept.view(-1, *([1] * (value.dim() - 1)))
        out[key] = torch.where(mask, new[key], value)
    return out


def levenberg_marquardt(state: dict, data: dict, model: _Model, config: dict) -> tuple[dict, torch.Tensor]:
    """Minimise the robust cost from every start at once; returns the states and their costs (B,).

    Marquardt's damping (H + lambda diag H), lambda per start; a step is kept only if it lowers the true robust
    cost (the IRLS weights are refreshed every iteration); a start stops when its cost no longer moves.
    """
    B = state["R"].shape[0]
    lam = torch.full((B,), 1e-3, dtype=DTYPE)
    cost, behind = _cost_and_behind(state, data, model, config)
    done = torch.zeros(B, dtype=torch.bool)
    snapshot = cost
    for iteration in range(config["max_iterations"]):
        # the state's behind mask is its cost's: cheirality takes a third of a cost, and this halves its count
        H, g = _normal_equations(state, {**data, "behind": behind}, model, config)
        diag = torch.diagonal(H, dim1=-2, dim2=-1).clamp_min(1e-12)
        step = -torch.linalg.solve(H + lam.view(-1, 1, 1) * torch.diag_embed(diag), g.unsqueeze(-1)).squeeze(-1)
        step = torch.where(done.unsqueeze(-1) | ~torch.isfinite(step), torch.zeros_like(step), step)
        trial = _apply(state, step, model)
        if model.translation:
            trial["basis"] = _tangent_basis(trial["T"])
        new_cost, new_behind = _cost_and_behind(trial, data, model, config)
        accept = torch.isfinite(new_cost) & (new_cost < cost) & ~done
        decrease = torch.where(accept, cost - new_cost, torch.zeros_like(cost))
        state = _select(accept, trial, state)
        behind = torch.where(accept.unsqueeze(-1), new_behind, behind)
        cost = torch.where(accept, new_cost, cost)
        lam = torch.where(accept, lam / 10.0, lam * 10.0).clamp(1e-10, 1e10)
        # converged: a step gains (or the quadratic model promises) less than `tolerance` of the cost, or no step
        # is kept even with heavy damping (the cheirality test makes the cost jump where a point changes side)
        promised = -2.0 * (g * step).sum(-1) - (step.unsqueeze(-2) @ H @ step.unsqueeze(-1))[:, 0, 0]
        small = config["tolerance"]
        done |= (accept & (decrease <= small)) | (promised.abs() <= small) | (lam >= 1e6)
        if iteration % 5 == 4:   # IRLS crawls along flat valleys: stop where five steps gained < 10 x tolerance;
            done |= (snapshot - cost < 10.0 * small) | (cost > 2.0 * cost.min())   # a start at 2x the best won't win
            snapshot = cost
        if bool(done.all()):
            break
    return state, cost


def _covariance(state: dict, data: dict, model: _Model, config: dict) -> torch.Tensor:
    """(B,p,p) posterior covariance of the local parameters: the inverse Gauss-Newton Hessian (prior rows in)."""
    H, _ = _normal_equations(state, data, model, config)
    return torch.linalg.pinv(H, hermitian=True)


def _projections(state: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """P1 = K [I | 0], P2 = K2 [R | T] (|T| = 1) of each start, left optical frame."""
    K = _intrinsics(state)
    B = K.shape[0]
    eye = torch.eye(3, dtype=DTYPE).expand(B, 3, 3)
    zero = torch.zeros(B, 3, 1, dtype=DTYPE)
    right = torch.cat([state["R"], state["T"].unsqueeze(-1)], -1)
    return K @ torch.cat([eye, zero], -1), _intrinsics_right(state) @ right


def _depths(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Depths (B,N) of the triangulated matches along the left and the right optical axis, in units of |t|."""
    P1, P2 = _projections(state)
    X = camera.triangulate_points(P1, P2, *_undistorted(state, x1, x2))
    right = (X @ state["R"].transpose(-1, -2) + state["T"].unsqueeze(1))[..., 2]
    return X[..., 2], right


def _midpoint_depths(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return camera.midpoint_depths(*_both_intrinsics(state), state["R"], state["T"],
                                  *_undistorted(state, x1, x2))


def _in_front(state: dict, x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """(B,) fraction of matches triangulated in front of both cameras (the sign of T that the data choose)."""
    z1, z2 = _midpoint_depths(state, x1, x2)
    return ((z1 > 0) & (z2 > 0)).to(DTYPE).mean(-1)


def _noise_rows(noise, n: int) -> torch.Tensor:
    """(1,N) matching noise per match (px) of a scalar or an (N,) array (rig mode: each frame its own)."""
    return camera.as_float64(np.broadcast_to(np.asarray(noise, np.float64), (n,)).copy()).unsqueeze(0)


def _data(x1: np.ndarray, x2: np.ndarray, noise, prior: dict, model: _Model, weight: np.ndarray) -> dict:
    return _with_prior({"x1": camera.as_float64(x1).unsqueeze(0), "x2": camera.as_float64(x2).unsqueeze(0),
                        "noise": _noise_rows(noise, len(x1)), "weight": camera.as_float64(weight).unsqueeze(0)},
                       prior, model)


def _with_prior(data: dict, prior: dict, model: _Model) -> dict:
    """data with the prior rows of `prior`."""
    rows = _prior_rows(prior, model)
    return {**data, "prior_rows": rows, "prior_mu": camera.as_float64([mu for _, mu, _ in rows]),
            "prior_sigma": camera.as_float64([sigma for _, _, sigma in rows]), "band": prior.get("fx_band")}


def _squared_errors(fit: dict, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N,) squared first-order geometric errors (px^2) of matches under a fitted model."""
    rows = _data_residuals(fit["state"], camera.as_float64(x1).unsqueeze(0), camera.as_float64(x2).unsqueeze(0), fit["model"])
    return (rows ** 2).sum(-1)[0].numpy()
