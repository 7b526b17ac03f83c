"""The review in rerun (.rrd, saved without a viewer): `rerun REVIEW/review.rrd`.

world (vehicle / left-camera FLU frame, ViewCoordinates.FLU)
  world/cameras/<eye>_<gt|pred>   Transform3D (camera centre, world_from_optical) + Pinhole (K, RDF);
                                  the images under the ground-truth cameras
  world/points/gt, world/points/pred   clouds back-projected from the disparity map (siblings of the pinholes),
                                       coloured from the labelled camera's image
  world/ref/gt, world/ref/pred          the reference 3D point
errors/<param>   Scalars (pred - gt) on the `sample` timeline, the unit in the series name: px, m, and the pitch
                 in degrees ("pitch (deg)")
table            TextDocument: the sample's row of the predictions table, with a unit per row (pitch in deg)
run              TextDocument (JSON): checkpoint, epoch, datasets, caveat and the review's recording_id
The recording id is fresh per review (review.json has it too), so two reviews open side by side in one viewer.
RerunCalibration writes `pipeline calibrate`'s calibration.rrd (its layout in its docstring).
"""

from __future__ import annotations

import json
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from model.parameters import DISPLAY_UNITS as UNITS, PARAMS, to_display   # UNITS: what people read
from pipeline.shards.writer import commit_temp, temp_path

COLORS = {"gt": (40, 200, 80), "pred": (230, 60, 60)}
CALIBRATION_COLORS = {"left": (60, 140, 230), "right": (230, 150, 40)}


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="3D"),
        rrb.Vertical(rrb.Spatial2DView(origin="world/cameras/left_gt", name="left"),
                     rrb.Spatial2DView(origin="world/cameras/right_gt", name="right")),
        rrb.Vertical(rrb.TimeSeriesView(origin="errors", name="errors (pred - gt)"),
                     rrb.TextDocumentView(origin="table", name="sample")),
        column_shares=[3, 2, 2]))


def log_pinhole(rec: rr.RecordingStream, path: str, pose: tuple, size: tuple[int, int], color) -> None:
    """A camera at its pose in W: pose = (K (3,3), world_from_optical (3,3), centre (3,)), size = (width, height)."""
    K, world_from_optical, centre = pose
    rec.log(path, rr.Transform3D(translation=centre, mat3x3=world_from_optical))
    rec.log(path, rr.Pinhole(image_from_camera=K, resolution=list(size), camera_xyz=rr.ViewCoordinates.RDF,
                             color=color))


class RerunReview:
    def __init__(self, path: Path, meta: dict, recording_id: str):
        self.path = Path(path)
        self.rec = rr.RecordingStream("stereocal_review", recording_id=recording_id)
        self.tmp = temp_path(self.path)   # renamed to path by close()
        self.rec.save(str(self.tmp), default_blueprint=blueprint())
        self.rec.log("world", rr.ViewCoordinates.FLU, static=True)
        run = {k: meta[k] for k in ("checkpoint", "checkpoint_sha256", "epoch", "dataset", "trained_on", "caveat")}
        self.rec.log("run", rr.TextDocument(json.dumps(dict(run, recording_id=recording_id), indent=1),
                                            media_type="text/plain"), static=True)
        for p in PARAMS:
            self.rec.log(f"errors/{p}", rr.SeriesLines(names=f"{p} ({UNITS[p]})"), static=True)

    def write(self, s: dict) -> None:
        rec = self.rec
        rec.set_time("sample", sequence=s["index"])
        width, height = s["size"]
        for name, pose in s["cameras"].items():
            log_pinhole(rec, f"world/cameras/{name}", pose, (width, height), COLORS[name.rsplit("_", 1)[1]])
        rec.log("world/cameras/left_gt", rr.EncodedImage(contents=s["left_png"], media_type="image/png"))
        rec.log("world/cameras/right_gt", rr.EncodedImage(contents=s["right_png"], media_type="image/png"))
        for who in ("gt", "pred"):
            points = s[f"points_{who}"]
            if points is not None:   # coloured from the labelled camera's image; plain gt / pred colour without
                colors = s["colors"] if s.get("colors") is not None else COLORS[who]
                rec.log(f"world/points/{who}", rr.Points3D(points, colors=colors, radii=0.02))
            else:
                rec.log(f"world/points/{who}", rr.Clear(recursive=False))
            rec.log(f"world/ref/{who}", rr.Points3D(s[f"ref_{who}"][None], colors=COLORS[who], radii=0.08))
        for p in PARAMS:
            rec.log(f"errors/{p}", rr.Scalars(s["errors"][p]))
        row = s["row"]
        lines = [f"### {s['key']}", "", "| parameter | unit | ground truth | predicted | error |",
                 "|---|---|---|---|---|"]
        # s["errors"] is already in UNITS (review_samples); the row holds the stored SI values
        lines += [f"| {p} | {UNITS[p]} | {to_display(p, row[f'gt_{p}']):.5g} | {to_display(p, row[f'pred_{p}']):.5g} | "
                  f"{s['errors'][p]:.4g} |" for p in PARAMS]
        lines += ["", f"valid disparity pixels: {s['valid_pixels']}"]
        rec.log("table", rr.TextDocument("\n".join(lines), media_type="text/markdown"))

    def close(self, commit: bool = True) -> None:
        """Flush the recording and (commit) put it under its name; commit False (a failed or stopped run): remove
        it."""
        self.rec.flush()
        self.rec.disconnect()
        if commit:
            commit_temp(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


class RerunCalibration:
    """calibration.rrd of `pipeline calibrate` (one pair): `rerun calibration.rrd`.

    world (the left camera's FLU frame, ViewCoordinates.FLU)
      world/cameras/left, world/cameras/right   Transform3D (centre, world_from_optical) + Pinhole (K, RDF), with the
                                                user's (unrectified) image under each
      world/points                              Points3D: the block-matching cloud in W, coloured from the left image
    calibration                                 TextDocument: calibration.json
    """

    def __init__(self, path: Path, recording_id: str):
        self.path = Path(path)
        self.rec = rr.RecordingStream("stereocal_calibration", recording_id=recording_id)
        self.tmp = temp_path(self.path)   # renamed to path by close()
        self.rec.save(str(self.tmp), default_blueprint=rrb.Blueprint(rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D"),
            rrb.Vertical(rrb.Spatial2DView(origin="world/cameras/left", name="left"),
                         rrb.Spatial2DView(origin="world/cameras/right", name="right")),
            rrb.TextDocumentView(origin="calibration", name="calibration.json"), column_shares=[3, 2, 2])))
        self.rec.log("world", rr.ViewCoordinates.FLU, static=True)

    def write(self, rig: dict) -> None:
        """rig: "size" (width, height), "cameras" {"left", "right": (K, world_from_optical, centre)}, "images"
        {"left", "right": PNG bytes}, "points" (N,3) in W, "colors" (N,3) uint8 RGB, "text" (calibration.json)."""
        for eye, pose in rig["cameras"].items():
            log_pinhole(self.rec, f"world/cameras/{eye}", pose, rig["size"], CALIBRATION_COLORS[eye])
            self.rec.log(f"world/cameras/{eye}", rr.EncodedImage(contents=rig["images"][eye], media_type="image/png"),
                         static=True)
        self.rec.log("world/points", rr.Points3D(rig["points"], colors=rig["colors"], radii=0.02), static=True)
        self.rec.log("calibration", rr.TextDocument(rig["text"], media_type="text/plain"), static=True)

    def close(self, commit: bool = True) -> None:
        """Flush the recording and (commit) put it under its name; commit False (a failed or stopped run): remove
        it."""
        self.rec.flush()
        self.rec.disconnect()
        if commit:
            commit_temp(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
