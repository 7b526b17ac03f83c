"""The geometric calibration solver: matches in, MAP calibration + covariance out (docs/calibrate.md).

Unknowns (the left camera is the reference, W its FLU frame): a shared focal length f (log f; fx = fy unless
`shared_focal` is off), the right camera's rotation relative to the left (three angles, updated on SO(3)), the
direction of its centre t (two degrees of freedom on the sphere) and, when asked, the principal point. The
residuals are a robust (Cauchy or Huber) Sampson distance of the inlier matches, whitened by the matching noise,
plus one row (theta - mu) / sigma per prior; a match that triangulates behind a camera counts as an outlier.
Levenberg-Marquardt runs batched over several starts (the prior, PoseLib's shared-focal relative pose, OpenCV's
essential matrix at the prior's f and at multiples of it) with forward-difference Jacobians (core._jacobian: why);
the rotation-only model (x2 ~ K R K^-1 x1, no t) is fitted alike and GRIC chooses between the two. The posterior covariance is the inverse Gauss-Newton Hessian of the whitened residuals (prior rows
included). What two views cannot give (b = |t|, metric scale; f of a pair without relative rotation; t of a pure
rotation) is the prior's, with its sigma, and flagged. d = fx b / depth of the reference pixel(s) along the right
camera's optical axis comes from the triangulated inliers around it (scale-free: depth / |t| is observable).

Pixels are those of the images the matches were made on (the original images): the caller's priors must be too.
All formulas are model/camera.py's; this package holds the optimisation and the bookkeeping, each module importing
only those above it here (priors names core's _Model for type checkers alone):

- config: DEFAULTS (the settings, one comment per key), make_config, the constants, SolveResult
- priors: generic_prior, merge_prior, focal_band (f's flat band), the prior's pose, the prior rows of a fit,
  prior_conflicts (where a caller's prior contradicts a geometric result)
- core: _Model, the residuals, robust cost and Jacobians, levenberg_marquardt, _covariance, triangulated depths
- starts: the starts (prior, PoseLib, essential matrix, homography), _multistart, _fit_general (and the stated
  side), _fit_rotation
- disparity: d at the reference pixels (a robust local plane of triangulated inliers)
- profile: focal_profile, the profile's interval of f and a lower basin it finds
- uncertainty: the outputs' covariance, the spatial (or frame) jackknife, f's interval, the spread of a held f
- result: _result (a fit's SolveResult: flags, sources, distortion), prior_result
- select: solve and the problem its fits share (_Problem, the noise per match; rig mode's frames: _framed), the
  lens's distortion (_general), GRIC's model choice, f pinned where it is unobservable (_observed)
- motion: focal_from_motion (rig mode: f from the rig's own motion between frames)

Matching is pipeline/matching.py's, the user's priors pipeline/user_priors.py's, rig mode's frames pipeline/rig.py's.
"""

from __future__ import annotations

from model.solver import config, core, disparity, motion, priors, profile, result, select, starts, uncertainty
from model.solver.config import (BAND_REGULARISER, BAND_SHARE_68, BAND_SOFT, COVARIANCE_NAMES, DEFAULTS,
                                 DISTORTION_COLUMNS, DISTORTION_MODES, DISTORTION_NAMES, DISTORTION_SIGMA,
                                 DISTORTION_STARTS, DTYPE, FIT_SETS, FOV_RANGE_DEG, JACKKNIFE_FRAMES, LOSSES,
                                 OUTER_RADIUS, PIN_SIGMA, PRIOR_NAMES, PROFILE_INNER, SIDE_SIGMA, SolveResult,
                                 make_config)
from model.solver.core import levenberg_marquardt
from model.solver.disparity import _other_disparity  # noqa: F401 (tests reach it; they patch it on its module)
from model.solver.motion import MOTION_MATCHES, MOTION_PRIOR, focal_from_motion
from model.solver.priors import (CONFLICT_GROUPS, focal_band, generic_prior, merge_prior, prior_conflicts,
                                 prior_rotation_homography)
from model.solver.profile import focal_profile
from model.solver.result import prior_result
from model.solver.select import DEFAULT_REFERENCE, gric, solve
from model.solver.starts import focal_from_rotation_homography
from model.solver.uncertainty import _jackknife_variance, _spatial_blocks  # noqa: F401 (tests reach them)

__all__ = ["DEFAULTS", "PRIOR_NAMES", "SolveResult", "make_config", "generic_prior", "merge_prior", "solve",
           "focal_from_motion", "focal_profile", "focal_band", "prior_conflicts", "CONFLICT_GROUPS",
           "prior_result", "prior_rotation_homography", "focal_from_rotation_homography", "gric",
           "levenberg_marquardt", "COVARIANCE_NAMES", "DEFAULT_REFERENCE", "MOTION_PRIOR", "MOTION_MATCHES",
           "LOSSES", "FIT_SETS", "FOV_RANGE_DEG", "BAND_SHARE_68", "BAND_SOFT", "BAND_REGULARISER", "DTYPE",
           "DISTORTION_NAMES", "DISTORTION_COLUMNS", "DISTORTION_SIGMA", "DISTORTION_MODES", "DISTORTION_STARTS",
           "OUTER_RADIUS", "PROFILE_INNER", "JACKKNIFE_FRAMES", "PIN_SIGMA", "SIDE_SIGMA",
           "config", "priors", "core", "starts", "disparity", "profile", "uncertainty", "result", "select", "motion"]
