"""Cityscapes' camera JSON (camera.json): the rectified rig as `pipeline ingest daimler` reads it."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.calibration import Calibration, rectification, require_horizontal
from pipeline.shards.writer import write_atomic


def write_cityscapes_json(cal: Calibration, path: Path) -> Path:
    """The rectified rig as a Cityscapes camera JSON: intrinsic fx, fy, u0, v0 of the rectified images, extrinsic
    baseline, the left rectified camera at the origin with no rotation (no vehicle frame is known)."""
    rect = rectification(cal)
    require_horizontal(rect, "a Cityscapes camera JSON")
    P1 = rect.P1
    data = {"extrinsic": {"baseline": rect.baseline, "pitch": 0.0, "roll": 0.0, "yaw": 0.0, "x": 0.0, "y": 0.0,
                          "z": 0.0},
            "intrinsic": {"fx": float(P1[0, 0]), "fy": float(P1[1, 1]), "u0": float(P1[0, 2]), "v0": float(P1[1, 2])}}
    write_atomic(Path(path), (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())
    return Path(path)
