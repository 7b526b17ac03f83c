"""The review in MCAP for Foxglove (protobuf foxglove schemas, the conventions of nuscenes2mcap and ROS).

/tf                      FrameTransform base_link -> cam_left_gt, cam_left_pred, cam_right_gt, cam_right_pred
                         (base_link is W: the vehicle frame for Daimler, the left camera's FLU frame for CVGL;
                         camera frames are optical: x right, y down, z forward)
/cam_left/image_compressed, /cam_right/image_compressed    CompressedImage (PNG, as stored) in the gt camera frames
/cam_<eye>_<gt|pred>/camera_info                             CameraCalibration per camera, ROS stereo convention:
                         K the stored (raw) image's intrinsics, D zero (plumb_bob), R the rectification rotation
                         (the camera's optical frame to its rectified frame), P = [[fx',0,cx',Tx],[0,fy',cy',Ty],
                         [0,0,1,0]] of the rectified image; P of both cameras projects points given in the left
                         camera's rectified frame, so Tx = Ty = 0 for the left camera and Tx = -fx'·b for the right.
                         Daimler rigs are rectified (the stored images are): R = I, P = [K | (Tx, 0, 0)], b the
                         baseline parameter. CVGL rigs are not: R and P are cv2.stereoRectify's (R1, P1), (R2, P2)
                         of K and camera.stereo_extrinsics(pitch, t) (zero disparity: one cx', cy'), so b = |t|;
                         a rig whose baseline is mostly vertical is rectified vertically (OpenCV): then Tx = 0 and
                         Ty = -fy'·c_y, c the right camera's centre in the left rectified frame.
/points/gt, /points/pred                                     PointCloud in the labelled camera's gt / pred frame,
                                                             x y z float32 + red green blue alpha uint8 (its image)
/ref_point/gt, /ref_point/pred                               the reference 3D point, same frames
/errors                  JSON with JSON Schema stereocal.SampleErrors (ERRORS_SCHEMA): per-parameter errors
                         pred - gt in the units of its `units` field: px, m, and degrees for the pitch ("deg",
                         as in the rerun plot and the tables; the ten parameters themselves are stored in rad)
metadata "run"           checkpoint, epoch, datasets, caveat, split, the review's recording_id (as in review.rrd)
One schema per message type (5: four foxglove protobuf types and stereocal.SampleErrors).
log_time: one sample per 100 ms from a fixed start, so samples play in order.
McapCalibration writes `pipeline calibrate`'s calibration.mcap (its layout in its docstring).
"""

from __future__ import annotations

import json
import os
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
from model.parameters import DISPLAY_UNITS as UNITS, PARAMS   # the units people read: the pitch in degrees
from pipeline.transforms import stereo_rectify
from pipeline.shards.writer import commit_temp, temp_path

START_NS = 1_700_000_000 * 10**9
STEP_NS = 100_000_000
POINT_RGBA = np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)])   # 16 bytes per coloured point
ERRORS_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "stereocal.SampleErrors",
    "description": "Per-sample errors of the predicted calibration (pred - gt), one message per reviewed sample.",
    "type": "object",
    "properties": {
        "key": {"type": "string", "description": "sample key in the shards"},
        "index": {"type": "integer", "minimum": 0, "description": "position of the sample in the review"},
        "errors": {"type": "object", "description": "pred - gt per parameter, in the unit given by `units`",
                   "properties": {p: {"type": "number", "description": f"pred - gt of {p}, {UNITS[p]}"}
                                  for p in PARAMS},
                   "required": list(PARAMS), "additionalProperties": False},
        "units": {"type": "object", "description": "unit of each entry of `errors`",
                  "properties": {p: {"type": "string", "enum": [UNITS[p]]} for p in PARAMS},
                  "required": list(PARAMS), "additionalProperties": False},
        "valid_pixels": {"type": "integer", "minimum": 0,
                         "description": "finite pixels of the sample's disparity map (0 without one)"}},
    "required": ["key", "index", "errors", "units", "valid_pixels"],
    "additionalProperties": False}


def _in_camera(points: np.ndarray, world_from_optical: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(N,3) points of W in the optical frame of the camera at `centre` (what a camera_info's frame means)."""
    R, t, X = (camera.as_float64(np.asarray(a)[None]) for a in (world_from_optical.T, centre, points))
    return camera.world_to_optical_points(X, R, t)[0].numpy()


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)


def stereo_calibration(K: np.ndarray, params: dict, labelled: str, size: tuple[int, int]) -> dict:
    """ROS CameraInfo (R, P) of both cameras of a rig: {"left": (R (3,3), P (3,4)), "right": ...}.

    K: (3,3) shared intrinsics; params: the ten parameters (SI, pitch in rad); labelled: the camera the labels
    describe ("left": a rectified Daimler rig; "right": a CVGL rig whose left camera is W); size: (width, height).
    """
    if labelled == "left":   # already rectified: the stored images are the rectified ones
        P = np.hstack([K, np.zeros((3, 1))])
        P_right = P.copy()
        P_right[0, 3] = -K[0, 0] * params["b"]
        return {"left": (np.eye(3), P), "right": (np.eye(3), P_right)}
    pitch = torch.tensor([float(params["pitch"])], dtype=torch.float64)
    t = torch.tensor([[float(params[n]) for n in ("tx", "ty", "tz")]], dtype=torch.float64)
    R, T = (v[0].numpy() for v in camera.stereo_extrinsics(pitch, t))
    # the project's rectification (zero disparity: one principal point for both rectified images; no zoom)
    R1, R2, P1, P2, *_ = stereo_rectify(K, R, T, size)
    return {"left": (R1, P1), "right": (R2, P2)}


class McapFile:
    """An MCAP file of foxglove protobuf messages: one schema per message type, one channel per topic."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.tmp = temp_path(self.path)   # renamed to path by close(): a stopped run leaves no partial file there
        self.file = open(self.tmp, "wb")
        self.writer = Writer(self.file, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library="stereocal")
        self.channels, self.schemas = {}, {}

    def _schema(self, message_type) -> int:
        # one schema record per message type, shared by every topic of that type
        name = message_type.DESCRIPTOR.full_name
        if name not in self.schemas:
            self.schemas[name] = register_schema(self.writer, message_type)
        return self.schemas[name]

    def _write(self, topic: str, message, ns: int) -> None:
        if topic not in self.channels:
            self.channels[topic] = self.writer.register_channel(topic, MessageEncoding.Protobuf,
                                                                self._schema(type(message)))
        self.writer.add_message(self.channels[topic], log_time=ns, data=message.SerializeToString(), publish_time=ns)

    def _camera(self, frame: str, pose: tuple, rectified: tuple, size: tuple[int, int], ns: int,
                D=None) -> None:
        """/tf base_link -> frame and /<frame>/camera_info of a camera: pose (K, world_from_optical, centre in W),
        rectified (R, P) in the ROS stereo convention (see the module docstring), D its plumb_bob distortion (5,)
        (None: zeros)."""
        K, world_from_optical, centre = pose
        stamp = _stamp(ns)
        q = camera.rotation_to_quaternion(torch.as_tensor(world_from_optical)[None])[0].tolist()
        tf = FrameTransform(timestamp=stamp, parent_frame_id="base_link", child_frame_id=frame)
        tf.translation.x, tf.translation.y, tf.translation.z = (float(c) for c in centre)
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
        self._write("/tf", tf, ns)
        R, P = rectified
        info = CameraCalibration(timestamp=stamp, frame_id=frame, width=int(size[0]), height=int(size[1]),
                                 distortion_model="plumb_bob", D=[0.0] * 5 if D is None else np.ravel(D).tolist(),
                                 K=np.ravel(K).tolist(),
                                 R=np.ravel(R).tolist(), P=np.ravel(P).tolist())
        self._write(f"/{frame}/camera_info", info, ns)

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

    def close(self, commit: bool = True) -> None:
        """Finish the file and (commit) put it under its name; commit False (a failed or stopped run): remove it."""
        if commit:
            self.writer.finish()
            self.file.flush()
            os.fsync(self.file.fileno())
        self.file.close()
        if commit:
            commit_temp(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)


class McapReview(McapFile):
    def __init__(self, path: Path, meta: dict, recording_id: str):
        super().__init__(path)
        self.schemas["stereocal.SampleErrors"] = self.writer.register_schema(
            "stereocal.SampleErrors", SchemaEncoding.JSONSchema, json.dumps(ERRORS_SCHEMA).encode())
        self.channels["/errors"] = self.writer.register_channel("/errors", MessageEncoding.JSON,
                                                                self.schemas["stereocal.SampleErrors"])
        run = {k: str(meta[k]) for k in ("checkpoint", "checkpoint_sha256", "epoch", "dataset", "trained_on",
                                         "caveat", "split")}
        self.writer.add_metadata("run", dict(run, recording_id=recording_id))

    def write(self, s: dict) -> None:
        ns = START_NS + s["index"] * STEP_NS
        stamp = _stamp(ns)
        width, height = s["size"]
        rectified = {who: stereo_calibration(s["cameras"][f"left_{who}"][0], s[who], s["labelled"], s["size"])
                     for who in ("gt", "pred")}
        frames = {}
        for name, pose in s["cameras"].items():
            frames[name] = (f"cam_{name}", pose[1], pose[2])
            eye, who = name.split("_")
            self._camera(f"cam_{name}", pose, rectified[who][eye], (width, height), ns)
        for eye in ("left", "right"):
            self._write(f"/cam_{eye}/image_compressed",
                        CompressedImage(timestamp=stamp, frame_id=f"cam_{eye}_gt", data=s[f"{eye}_png"], format="png"),
                        ns)
        for who in ("gt", "pred"):
            frame, world_from_optical, centre = frames[f"{s['labelled']}_{who}"]
            points = s[f"points_{who}"]
            in_camera = _in_camera(points, world_from_optical, centre) if points is not None else np.zeros((0, 3))
            self._write(f"/points/{who}", self._cloud(frame, stamp, in_camera,
                                                      s.get("colors") if points is not None else None), ns)
            self._write(f"/ref_point/{who}", self._cloud(frame, stamp, _in_camera(s[f"ref_{who}"][None],
                                                                                world_from_optical, centre)), ns)
        errors = {"key": s["key"], "index": s["index"], "errors": {p: float(s["errors"][p]) for p in PARAMS},
                  "units": {p: UNITS[p] for p in PARAMS}, "valid_pixels": int(s["valid_pixels"])}
        self.writer.add_message(self.channels["/errors"], log_time=ns, data=json.dumps(errors).encode(),
                                publish_time=ns)


class McapCalibration(McapFile):
    """calibration.mcap of `pipeline calibrate` (one pair, one message per topic at START_NS), for Foxglove.

    /tf                                   base_link (W, the left camera's FLU frame) -> cam_left, cam_right (optical)
    /cam_left/camera_info, /cam_right/camera_info   CameraCalibration: K, D (the lens's), R and P of the calibration's rectification
                                          (R1, P1 / R2, P2: ROS's stereo convention, as in the review)
    /cam_left/image_compressed, /cam_right/image_compressed   the user's images (PNG) in their camera frames
    /points                               PointCloud in base_link, x y z float32 + red green blue alpha uint8
    metadata "calibration"                what the caller gives (calibrate: model, inliers, the ten parameters, ...)
    """

    def __init__(self, path: Path, metadata: dict):
        super().__init__(path)
        self.writer.add_metadata("calibration", {k: str(v) for k, v in metadata.items()})

    def write(self, rig: dict) -> None:
        """rig as RerunCalibration.write's, plus "rectified" {"left", "right": (R (3,3), P (3,4))} and optionally
        "distortion" {"left", "right": D (5,)}."""
        ns = START_NS
        for eye, pose in rig["cameras"].items():
            self._camera(f"cam_{eye}", pose, rig["rectified"][eye], rig["size"], ns,
                         (rig.get("distortion") or {}).get(eye))
            self._write(f"/cam_{eye}/image_compressed", CompressedImage(
                timestamp=_stamp(ns), frame_id=f"cam_{eye}", data=rig["images"][eye], format="png"), ns)
        self._write("/points", self._cloud("base_link", _stamp(ns), rig["points"], rig["colors"]), ns)
