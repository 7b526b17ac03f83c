"""The review in MCAP for Foxglove (protobuf foxglove schemas, the conventions of nuscenes2mcap).

/tf                      FrameTransform base_link -> cam_left_gt, cam_left_pred, cam_right_gt, cam_right_pred
                         (camera frames are optical: x right, y down, z forward)
/cam_left/image_compressed, /cam_right/image_compressed    CompressedImage in the ground-truth camera frames
/cam_<eye>_<gt|pred>/camera_info                             CameraCalibration per camera
/points/gt, /points/pred                                     PointCloud in the labelled camera's gt / pred frame,
                                                             x y z float32 + red green blue alpha uint8 (its image)
/ref_point/gt, /ref_point/pred                               the reference 3D point, same frames
/errors                  JSON, schema stereocal.SampleErrors: per-parameter errors (θp in degrees)
metadata "run"           checkpoint, epoch, datasets, caveat
log_time: one sample per 100 ms from a fixed start, so samples play in order.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from model import camera
from model.network import PARAMS

START_NS = 1_700_000_000 * 10**9
STEP_NS = 100_000_000
ERRORS_SCHEMA = {"title": "stereocal.SampleErrors", "type": "object",
                 "properties": {"key": {"type": "string"}, "index": {"type": "integer"},
                                "errors": {"type": "object", "properties": {p: {"type": "number"} for p in PARAMS}},
                                "units": {"type": "object"}, "valid_pixels": {"type": "integer"}}}
POINT_RGBA = np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)])   # 16 bytes per coloured point
UNITS = {"fx": "px", "fy": "px", "px": "px", "py": "px", "b": "m", "d": "px", "tx": "m", "ty": "m", "tz": "m",
         "pitch": "deg"}


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)


class McapReview:
    def __init__(self, path: Path, meta: dict):
        self.path = Path(path)
        self.file = open(self.path, "wb")
        self.writer = Writer(self.file, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="stereocal")
        self.channels = {}
        schema = self.writer.register_schema("stereocal.SampleErrors", SchemaEncoding.JSONSchema,
                                             json.dumps(ERRORS_SCHEMA).encode())
        self.channels["/errors"] = self.writer.register_channel("/errors", MessageEncoding.JSON, schema)
        self.writer.add_metadata("run", {k: str(meta[k]) for k in ("checkpoint", "checkpoint_sha256", "epoch",
                                                                    "dataset", "trained_on", "caveat", "split")})

    def _write(self, topic: str, message, ns: int) -> None:
        if topic not in self.channels:
            schema = register_schema(self.writer, type(message))
            self.channels[topic] = self.writer.register_channel(topic, MessageEncoding.Protobuf, schema)
        self.writer.add_message(self.channels[topic], log_time=ns, data=message.SerializeToString(), publish_time=ns)

    def write(self, s: dict) -> None:
        ns = START_NS + s["index"] * STEP_NS
        stamp = _stamp(ns)
        width, height = s["size"]
        frames = {}
        for name, (K, world_from_optical, centre) in s["cameras"].items():
            frame = f"cam_{name}"
            frames[name] = (frame, world_from_optical, centre)
            q = camera.rotation_to_quaternion(torch.as_tensor(world_from_optical)[None])[0].tolist()
            tf = FrameTransform(timestamp=stamp, parent_frame_id="base_link", child_frame_id=frame)
            tf.translation.x, tf.translation.y, tf.translation.z = (float(c) for c in centre)
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
            self._write("/tf", tf, ns)
            P = np.hstack([K, np.zeros((3, 1))])
            info = CameraCalibration(timestamp=stamp, frame_id=frame, width=int(width), height=int(height),
                                     distortion_model="plumb_bob", D=[0.0] * 5, K=K.ravel().tolist(),
                                     R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())
            self._write(f"/cam_{name}/camera_info", info, ns)
        for eye in ("left", "right"):
            self._write(f"/cam_{eye}/image_compressed",
                        CompressedImage(timestamp=stamp, frame_id=f"cam_{eye}_gt", data=s[f"{eye}_png"], format="png"),
                        ns)
        for who in ("gt", "pred"):
            frame, world_from_optical, centre = frames[f"{s['labelled']}_{who}"]
            to_frame = lambda X: (np.asarray(X, np.float64) - centre) @ world_from_optical   # optical coordinates
            points = s[f"points_{who}"]
            self._write(f"/points/{who}", self._cloud(frame, stamp, to_frame(points) if points is not None
                                                      else np.zeros((0, 3)),
                                                      s.get("colors") if points is not None else None), ns)
            self._write(f"/ref_point/{who}", self._cloud(frame, stamp, to_frame(s[f"ref_{who}"][None])), ns)
        errors = {"key": s["key"], "index": s["index"], "errors": s["errors"], "units": UNITS,
                  "valid_pixels": s["valid_pixels"]}
        self.writer.add_message(self.channels["/errors"], log_time=ns, data=json.dumps(errors).encode(),
                                publish_time=ns)

    @staticmethod
    def _cloud(frame: str, stamp: Timestamp, points: np.ndarray, colors: np.ndarray | None = None) -> PointCloud:
        """x, y, z float32, then (with colors: (N,3) uint8 RGB) red, green, blue, alpha uint8: the fields
        Foxglove's 3D panel colours points by."""
        fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
                  for i, n in enumerate("xyz")]
        data, stride = np.ascontiguousarray(points, np.float32).tobytes(), 12
        if colors is not None:
            fields += [PackedElementField(name=n, offset=12 + i, type=PackedElementField.UINT8)
                       for i, n in enumerate(("red", "green", "blue", "alpha"))]
            packed = np.zeros(len(points), POINT_RGBA)
            packed["xyz"], packed["rgba"][:, :3], packed["rgba"][:, 3] = points, colors, 255
            data, stride = packed.tobytes(), POINT_RGBA.itemsize
        msg = PointCloud(timestamp=stamp, frame_id=frame, point_stride=stride, fields=fields, data=data)
        msg.pose.orientation.w = 1.0
        return msg

    def close(self) -> None:
        self.writer.finish()
        self.file.close()
