"""What `pipeline calibrate` prints of a result: one short block per pair or rig (result_block) and, for a folder,
a table of every pair (summary_table). Both read a Calibration, i.e. what calibration.json says.

Convention: angles in degrees (the files hold radians), the t direction as the unit (tx, ty, tz) in the left
camera's FLU frame (x forward, y left, z up) with its 1-sigma angular radius, sigma after each value."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pipeline.calibration import COVARIANCE_NAMES, KEPT_WARN, Calibration, rectification_summary
from pipeline.progress import plural_count

# Every flag a calibration carries, in words for the terminal (docs/calibration-outputs.md#calibrationjson).
FLAG_WORDS = {
    "few_matches": "too few matches for a fit",
    "f_unobservable": "the images cannot show f: it is the prior's",
    "f_weak": "f is hardly constrained: its 68 % interval is wider than +-10 %",
    "t_unobservable": "no translation seen: the t direction is the prior's",
    "d_from_prior": "no matches near the reference pixel: d is the prior's",
    "b_from_prior": "the images have no scale: b is not measured (set on every calibration)",
    "b_placeholder": "b is a placeholder: give --baseline M",
    "plane_dominant": "most matches lie on one plane: f and t may be off by more than sigma",
    "side_from_order": "the order given decided which camera is the right one",
    "prior_conflict": "the fit's f was a wrong basin: f is the prior's",
    "prior_only": "no geometric fit: every value is the prior's",
    "network_conflict": "the matches contradicted the network's prior: those parameters left out",
    "distortion_fixed": "lens distortion held at 0",
}
QUIET_FLAGS = ("b_from_prior", "b_placeholder", "distortion_fixed")   # said elsewhere in the block, or routine


def direction_sigma_deg(cal: Calibration) -> float | None:
    """The 1-sigma angular radius (deg) of the t direction: t's covariance across its direction, over b."""
    if cal.covariance is None:
        return None
    idx = [COVARIANCE_NAMES.index(n) for n in ("tx", "ty", "tz")]
    C = np.asarray(cal.covariance)[np.ix_(idx, idx)]
    t = np.array([cal.params[n] for n in ("tx", "ty", "tz")])
    u = t / np.linalg.norm(t)
    across = max(float(np.trace(C) - u @ C @ u), 0.0)
    return math.degrees(math.sqrt(across) / np.linalg.norm(t))


def _raised(cal: Calibration) -> list[str]:
    """The flags set on the calibration that the block and the table name (QUIET_FLAGS left out)."""
    return [k for k, v in cal.flags.items() if v and k not in QUIET_FLAGS]


def result_block(cal: Calibration, name: str, out: Path, files: int | None = None) -> str:
    """The block printed after a pair (or a rig) is calibrated: model and fit, fx +- sigma (and its interval where
    f is weak), fy, the three angles +- sigma, the t direction, b and where it came from, flags in words, the files."""
    p, s = cal.params, cal.sigma
    deg = math.degrees
    fit = "no geometric fit" if cal.model == "prior" else (
        f"{cal.inliers} inliers, Sampson RMS {cal.sampson_rms_px:.2f} px" if cal.sampson_rms_px is not None
        else f"{cal.inliers} inliers")
    interval = f", 68 % interval {cal.f_interval[0]:.0f}-{cal.f_interval[1]:.0f} px" if cal.f_interval else ""
    source = lambda name: cal.sources.get(name, "")
    t = np.array([p["tx"], p["ty"], p["tz"]]) / p["b"]
    spread = direction_sigma_deg(cal)
    direction = f"({t[0]:+.3f}, {t[1]:+.3f}, {t[2]:+.3f})" + (f" +- {spread:.2f} deg" if spread is not None else "")
    baseline = (f"b {p['b']:.4g} m: a placeholder, give --baseline M" if cal.flags.get("b_placeholder")
                else f"b {p['b']:.4g} m (fixed)" if source("b") == "fixed"
                else f"b {p['b']:.4g} +- {s['b']:.2g} m ({source('b') or 'prior'})")
    flags = [f"{k}: {FLAG_WORDS.get(k, k)}" for k in _raised(cal)]
    lens = "none fitted" if cal.distortion is None else ", ".join(
        f"{eye} k1 {cal.distortion[eye][0]:+.3f} k2 {cal.distortion[eye][1]:+.3f}" for eye in ("left", "right"))
    lines = [f"{name}: {cal.model} model, {fit}",
             f"  fx {p['fx']:.1f} +- {s['fx']:.1f} px [{source('fx')}]{interval}; fy {p['fy']:.1f} px; "
             f"principal point ({p['px']:.1f}, {p['py']:.1f}) px; lens distortion {lens}",
             f"  pitch {deg(p['pitch']):+.3f} +- {deg(s['pitch']):.3f} deg, yaw {deg(cal.yaw):+.3f} +- "
             f"{deg(cal.sigma_yaw):.3f} deg, roll {deg(cal.roll):+.3f} +- {deg(cal.sigma_roll):.3f} deg",
             f"  t direction {direction} (left camera: x forward, y left, z up)",
             f"  {baseline}",
             f"  {_rectified(cal)}",
             "  flags: " + ("\n         ".join(flags) if flags else "none"),
             f"  files: {out}" + (f" ({plural_count(files, 'file')})" if files else "")]
    return "\n".join(lines)


def _rectified(cal: Calibration) -> str:
    summary = rectification_summary(cal)
    if summary is None:
        return "rectified pair: none"
    return (f"rectified pair ({summary['method']}, by {summary['axis']}): keeps {100 * summary['kept_share']:.0f} % "
            f"of the left image, focal length {summary['focal_px']:.1f} px ({summary['focal_scale']:.2f} x)"
            + (", less than half: see the note" if min(summary["kept_share"], summary["focal_scale"]) < KEPT_WARN
               else ""))


def summary_table(rows: list[tuple[str, Calibration]], rejects: list[dict]) -> str:
    """A folder's table: one line per calibrated pair (name, model, fx +- sigma, the angles, flags), then the
    rejects with their reasons."""
    header = f"{'pair':<28} {'model':<8} {'fx [px]':>16} {'pitch':>8} {'yaw':>8} {'roll':>8}  flags"
    lines = [header, "-" * len(header)]
    for name, cal in rows:
        flags = ",".join(_raised(cal)) or "-"
        lines.append(f"{name[:28]:<28} {cal.model:<8} {cal.params['fx']:>8.1f} +- {cal.sigma['fx']:<5.1f} "
                     f"{math.degrees(cal.params['pitch']):>+8.3f} {math.degrees(cal.yaw):>+8.3f} "
                     f"{math.degrees(cal.roll):>+8.3f}  {flags}")
    lines += [f"{r['pair'][:28]:<28} rejected: {r['reason']}" for r in rejects]
    return "\n".join(lines) + "\n(angles in degrees)"
