"""The tracked hand in the rerun viewer (``pip install 'phalanx[viewer]'``).

``view_tracks`` logs a tracks file with the images of its sequence;
``LiveLogger`` logs the pose messages of a live session (docs/live.md) as
``phalanx watch --rerun`` receives them.  Both write to a rerun recording
(``open_recording``): a ``.rrd`` file, a viewer this process starts, or one
already running.  The recording's entities:

    world                          view coordinates: the cameras' mean "up" points up
    world/cameras/NAME             Transform3D: the camera's pose in the world (static)
    world/cameras/NAME/image       Pinhole from the calibration (static), so that the viewer
                                   draws the frustum; the camera's image of each frame
                                   (recorded tracks: the silhouette as PNG, a colour frame as JPEG)
    world/hand/keypoints           Points3D: the 22 keypoints, KEYPOINT_NAMES order (keypoint_ids)
    world/hand/bones               LineStrips3D: the skeleton between the keypoints (BONES)
    world/hand/model               Capsules3D: the 15 phalanges of the hand model (recorded tracks)
    world/hand/palm                Mesh3D: the palm's two polygons (recorded tracks)
    pose/angles, pose/position     Scalars: the 27 pose values (degrees; world units)
    metrics/ess                    Scalars: effective sample size of the final weights
    metrics/chamfer_total          Scalars: summed chamfer over the cameras (recorded tracks)
    metrics/chamfer/NAME           Scalars: the chamfer of one camera (live)
    metrics/latency_ms, metrics/age_ms, metrics/groups_dropped   Scalars (live)
    log                            TextLog: cameras missing from a frame, the session's end (live)

Timelines: ``frame`` (the frame number); ``time`` (recorded: seconds into the
take by the sequence's rate); ``capture`` and ``published`` (live: the
message's ``t_capture`` and ``t_publish``, seconds since the epoch).
Positions are stored as float32, rerun's type for them.  The viewer draws no
lens distortion: the frusta are the pinholes of the calibrations' matrices.
"""
from __future__ import annotations

import functools
import math
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import FormatError, MissingExtra
from common.pose import DOF_NAMES, KEYPOINT_NAMES, NUM_DOF, NUM_KEYPOINTS

# the oldest rerun-sdk whose API this module uses (pyproject.toml's extra says the same)
MIN_RERUN = (0, 47)
INSTALL = "pip install 'phalanx[viewer]'"
APPLICATION_ID = "phalanx"

# the skeleton as strips through keypoint indices (KEYPOINT_NAMES): each digit from
# its base to its tip (the thumb from the radial wrist point), the palm's outline
# through the knuckles, and the web between thumb and index
BONES: tuple[tuple[int, ...], ...] = (
    (20, 0, 1, 2, 3),
    (4, 5, 6, 7),
    (8, 9, 10, 11),
    (12, 13, 14, 15),
    (16, 17, 18, 19),
    (20, 4, 8, 12, 16, 21, 20),
    (1, 4),
)
# RGB per digit, then the palm (overlay.py's BGR colours, in rerun's order)
DIGIT_COLOURS = ((230, 60, 60), (60, 200, 60), (40, 160, 230), (230, 200, 40), (200, 80, 200))
PALM_COLOUR = (200, 200, 200)
BONE_COLOURS = DIGIT_COLOURS + (PALM_COLOUR, PALM_COLOUR)
KEYPOINT_COLOURS = tuple(DIGIT_COLOURS[i // 4] for i in range(20)) + (PALM_COLOUR, PALM_COLOUR)
JPEG_QUALITY = 90


@functools.cache
def require_rerun():
    """The ``rerun`` module; MissingExtra naming the install command when it is
    missing, broken or older than ``MIN_RERUN``."""
    try:
        import rerun
    except ImportError as e:
        raise MissingExtra(f"the viewer needs rerun-sdk, which is not installed ({e}): {INSTALL}") from None
    version = getattr(rerun, "__version__", "0")
    try:
        have = tuple(int(part) for part in version.split(".")[:2])
    except ValueError:
        have = MIN_RERUN  # a development build: trust it
    if have < MIN_RERUN:
        need = ".".join(map(str, MIN_RERUN))
        raise MissingExtra(f"the viewer needs rerun-sdk >= {need}, this is {version}: "
                           f"{INSTALL.replace('install', 'install -U')}")
    return rerun


def _viewer_executable() -> str | None:
    """The ``rerun`` viewer: on PATH, else beside this Python (a venv not activated)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    return str(beside) if beside.exists() else None


def open_recording(name: str, save: str | os.PathLike[str] | None = None, spawn: bool = False,
                   connect: str | None = None):
    """A rerun recording stream to ``save`` (an .rrd file), a viewer started now
    (``spawn``) and/or the viewer at ``connect`` (its gRPC URL); ``name`` names
    the recording in the viewer.  At least one sink must be given."""
    rr = require_rerun()
    if not (save or spawn or connect):
        raise ValueError("open_recording: no sink (save, spawn or connect)")
    rec = rr.RecordingStream(APPLICATION_ID)
    sinks = []
    if save:
        sinks.append(rr.FileSink(os.fspath(save)))
    if spawn:
        exe = _viewer_executable()
        if exe:
            rr.spawn(connect=False, executable_path=exe)
        else:
            rr.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if connect:
        sinks.append(rr.GrpcSink(connect))
    # data logged before set_sinks would go nowhere
    rec.set_sinks(*sinks)
    rec.send_recording_name(name)
    return rec


def close_recording(rec) -> None:
    """Flush and close every sink: a file sink's .rrd gets its footer."""
    rec.flush()
    rec.disconnect()


# --------------------------------------------------------------------------- static parts

def world_up(cameras) -> str:
    """The name of rerun's right-handed view coordinates whose up is the world axis
    nearest to the cameras' mean image-up direction (``-y`` of each camera)."""
    up = -sum(np.asarray(c.R_cam_from_world)[1] for c in cameras)
    axis = int(np.argmax(np.abs(up)))
    return f"RIGHT_HAND_{'XYZ'[axis]}_{'UP' if up[axis] > 0 else 'DOWN'}"


def log_cameras(rec, cameras) -> None:
    """Each camera's pose and pinhole (static), and the world's up from them."""
    rr = require_rerun()
    if cameras:
        rec.log("world", getattr(rr.ViewCoordinates, world_up(cameras)), static=True)
    for cam in cameras:
        path = f"world/cameras/{rr.escape_entity_path_part(cam.name)}"
        # rerun's transform maps the child (camera) into the parent (world): the inverse
        # of the calibration's X_cam = R X_world + t
        R = np.asarray(cam.R_cam_from_world)
        rec.log(path, rr.Transform3D(translation=cam.center_world, mat3x3=R.T), static=True)
        rec.log(f"{path}/image", rr.Pinhole(image_from_camera=cam.matrix, resolution=list(cam.size),
                                            camera_xyz=rr.ViewCoordinates.RDF), static=True)


def log_hand_legend(rec) -> None:
    """The keypoints' names (as annotations, shown on hover) and the pose series' names."""
    rr = require_rerun()
    rec.log("world/hand", rr.AnnotationContext([rr.ClassDescription(
        info=rr.AnnotationInfo(id=0, label="hand"),
        keypoint_annotations=[rr.AnnotationInfo(id=i, label=n, color=KEYPOINT_COLOURS[i])
                              for i, n in enumerate(KEYPOINT_NAMES)])]), static=True)
    rec.log("pose/angles", rr.SeriesLines(names=list(DOF_NAMES[:24])), static=True)
    rec.log("pose/position", rr.SeriesLines(names=list(DOF_NAMES[24:])), static=True)


# --------------------------------------------------------------------------- per frame

def log_keypoints(rec, keypoints: np.ndarray) -> None:
    """The 22 keypoints (22, 3) and the bones between them."""
    rr = require_rerun()
    kp = np.asarray(keypoints, dtype=np.float64).reshape(NUM_KEYPOINTS, 3)
    rec.log("world/hand/keypoints", rr.Points3D(kp, class_ids=0, keypoint_ids=np.arange(NUM_KEYPOINTS),
                                                colors=KEYPOINT_COLOURS))
    rec.log("world/hand/bones", rr.LineStrips3D([kp[list(b)] for b in BONES], colors=BONE_COLOURS))


def log_pose(rec, pose: np.ndarray) -> None:
    rr = require_rerun()
    p = np.asarray(pose, dtype=np.float64).reshape(NUM_DOF)
    rec.log("pose/angles", rr.Scalars(p[:24]))
    rec.log("pose/position", rr.Scalars(p[24:]))


def _quaternions_from_z(directions: np.ndarray) -> np.ndarray:
    """xyzw quaternions turning +z onto each unit direction (n, 3)."""
    z = np.array([0.0, 0.0, 1.0])
    w = 1.0 + directions @ z
    q = np.concatenate([np.cross(z, directions), w[:, None]], axis=1)
    opposite = w < 1e-9  # straight down -z: any half turn about an axis normal to z
    q[opposite] = [1.0, 0.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def log_model(rec, segments: np.ndarray, radii: np.ndarray, polygons: np.ndarray) -> None:
    """The hand model of one pose: ``segments`` (15, 2, 3) as capsules of ``radii``,
    the palm ``polygons`` (2, 4, 3: a quad, a triangle with its last vertex repeated)."""
    rr = require_rerun()
    start, end = segments[:, 0], segments[:, 1]
    d = end - start
    lengths = np.linalg.norm(d, axis=1)
    unit = d / np.maximum(lengths, 1e-12)[:, None]
    rec.log("world/hand/model", rr.Capsules3D(lengths=lengths, radii=radii, translations=start,
                                              quaternions=_quaternions_from_z(unit),
                                              colors=[DIGIT_COLOURS[i // 3] for i in range(len(segments))]))
    vertices = np.concatenate([polygons[0], polygons[1, :3]])  # the quad's 4, the triangle's 3
    rec.log("world/hand/palm", rr.Mesh3D(vertex_positions=vertices, triangle_indices=[[0, 1, 2], [0, 2, 3], [4, 5, 6]],
                                         albedo_factor=PALM_COLOUR))


def _scalar(rec, path: str, value: float) -> None:
    if value is not None and math.isfinite(value):
        rec.log(path, require_rerun().Scalars(float(value)))


# --------------------------------------------------------------------------- recorded tracks

@dataclass
class ViewSummary:
    frames: int
    cameras: int
    images: str  # what images went in: silhouettes, colour frames
    sinks: list[str]

    def line(self) -> str:
        return (f"logged {self.frames} frames, {self.cameras} cameras with their {self.images} -> "
                f"{', '.join(self.sinks)}")


def _encoded(image: np.ndarray, silhouette: bool) -> tuple[bytes, str]:
    """An image as PNG (a silhouette, lossless and small) or JPEG (a colour frame)."""
    import cv2

    if silhouette:
        ok, buf = cv2.imencode(".png", np.where(np.asarray(image, bool), np.uint8(255), np.uint8(0)))
        media = "image/png"
    else:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        media = "image/jpeg"
    if not ok:
        raise RuntimeError(f"encoding an image as {media} failed")
    return buf.tobytes(), media


def view_tracks(tracks_path: str | os.PathLike[str], seq_dir: str | os.PathLike[str],
                save: str | os.PathLike[str] | None = None, spawn: bool = False, connect: str | None = None,
                hand: str | None = None, progress: bool = False) -> ViewSummary:
    """Log ``tracks_path`` with the cameras and images of ``seq_dir`` to the sinks
    (``open_recording``); ``save`` appears only when complete."""
    from common.hand import forward_kinematics
    from common.sequence import Sequence
    from common.tracks import load_tracks

    from coordinator.evaluation.video import tracks_scene
    from coordinator.progress import progress as progress_of

    rr = require_rerun()  # before any file is read: a missing extra is the first thing to fix
    tracks = load_tracks(tracks_path)
    if not len(tracks.frames):
        raise FormatError(tracks_path, "frames", "no tracked frames to show")
    with Sequence.open(seq_dir) as seq:
        cameras, shape, hand_name = tracks_scene(tracks, tracks_path, seq, seq_dir, hand)
        names = list(tracks.camera_names)
        skeleton = forward_kinematics(tracks.poses, shape)
        silhouettes = seq.info.kind == "silhouette"

        out = Path(save) if save else None
        partial = out.with_name(f".{out.name}.{os.getpid()}.partial") if out else None
        if out:
            out.parent.mkdir(parents=True, exist_ok=True)
        sinks = ([str(out)] if out else []) + (["a new viewer"] if spawn else []) + ([connect] if connect else [])
        rec = open_recording(f"{Path(tracks_path).name} on {seq.root.name}", partial, spawn, connect)
        try:
            log_cameras(rec, cameras)
            log_hand_legend(rec)
            paths = [f"world/cameras/{rr.escape_entity_path_part(n)}/image" for n in names]
            first, fps = seq.info.first_frame, float(seq.info.fps)
            for i, f in progress_of(enumerate(tracks.frames), len(tracks.frames), "view", enabled=progress):
                frame = int(f)
                rec.set_time("frame", sequence=frame)
                rec.set_time("time", duration=(frame - first) / fps)
                log_keypoints(rec, tracks.keypoints3d[i])
                log_model(rec, skeleton.segments[i], skeleton.radii, skeleton.polygons[i])
                log_pose(rec, tracks.poses[i])
                _scalar(rec, "metrics/ess", tracks.ess[i])
                _scalar(rec, "metrics/chamfer_total", tracks.chamfer[i])
                images = (seq.read_silhouettes(frame, names) if silhouettes
                          else [seq.read_frame(n, frame) for n in names])
                for path, image in zip(paths, images):
                    data, media = _encoded(image, silhouettes)
                    rec.log(path, rr.EncodedImage(contents=data, media_type=media))
            close_recording(rec)
        except BaseException:
            close_recording(rec)
            if partial is not None:
                partial.unlink(missing_ok=True)
            raise
        if out:
            os.replace(partial, out)
    return ViewSummary(len(tracks.frames), len(cameras), "silhouettes" if silhouettes else "colour frames", sinks)


# --------------------------------------------------------------------------- live sessions

def _message_error(text: str):
    from coordinator.live.messages import MessageError

    return MessageError(f"pose message: {text}")


def _array(msg: dict, key: str, shape: tuple[int, ...], required: bool = False) -> np.ndarray | None:
    if key not in msg:
        if required:
            raise _message_error(f"missing field {key!r}")
        return None
    try:
        a = np.asarray(msg[key], dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise _message_error(f"field {key!r}: expected finite numbers of shape {list(shape)}")
    return a


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _number(msg: dict, key: str) -> float | None:
    value = msg.get(key)
    if value is None:
        return None
    if not _finite(value):
        raise _message_error(f"field {key!r}: expected a finite number, got {value!r:.60}")
    return float(value)


class LiveLogger:
    """Pose and end messages (docs/live.md) into a rerun recording, one call a
    message; a pose message whose fields do not follow the schema raises
    MessageError before anything of it is logged."""

    def __init__(self, rec, cameras=None) -> None:
        self.rec = rec
        self.poses = 0
        log_hand_legend(rec)
        if cameras:
            log_cameras(rec, cameras)

    def __call__(self, msg: dict) -> None:
        if msg.get("type") == "end":
            self.end(msg)
        else:
            self.pose(msg)

    def pose(self, msg: dict) -> None:
        rr = require_rerun()
        frame = msg.get("frame")
        if isinstance(frame, bool) or not isinstance(frame, int):
            raise _message_error(f"field 'frame': expected an integer, got {frame!r:.60}")
        keypoints = _array(msg, "keypoints", (NUM_KEYPOINTS, 3), required=True)
        pose = _array(msg, "pose", (NUM_DOF,))
        numbers = {k: _number(msg, k) for k in ("t_capture", "t_publish", "latency_s", "age_s", "ess",
                                                "groups_dropped")}
        chamfer = msg.get("chamfer") or {}
        if not isinstance(chamfer, dict) or not all(isinstance(k, str) and k and (v is None or _finite(v))
                                                    for k, v in chamfer.items()):
            raise _message_error("field 'chamfer': expected {camera: number or null}")
        missing = msg.get("cameras_missing") or []
        if not isinstance(missing, list) or not all(isinstance(c, str) for c in missing):
            raise _message_error("field 'cameras_missing': expected a list of camera names")

        rec = self.rec
        rec.set_time("frame", sequence=frame)
        if numbers["t_capture"] is not None:
            rec.set_time("capture", timestamp=numbers["t_capture"])
        if numbers["t_publish"] is not None:
            rec.set_time("published", timestamp=numbers["t_publish"])
        log_keypoints(rec, keypoints)
        if pose is not None:
            log_pose(rec, pose)
        _scalar(rec, "metrics/ess", numbers["ess"])
        for cam, value in chamfer.items():
            _scalar(rec, f"metrics/chamfer/{rr.escape_entity_path_part(cam)}", value)
        if numbers["latency_s"] is not None:
            _scalar(rec, "metrics/latency_ms", numbers["latency_s"] * 1e3)
        if numbers["age_s"] is not None:
            _scalar(rec, "metrics/age_ms", numbers["age_s"] * 1e3)
        _scalar(rec, "metrics/groups_dropped", numbers["groups_dropped"])
        if missing:
            rec.log("log", rr.TextLog(f"frame {frame}: without {', '.join(missing)}", level="WARN"))
        self.poses += 1

    def end(self, msg: dict) -> None:
        rr = require_rerun()
        fields = ("frames_processed", "frames_incomplete", "groups_dropped", "frames_never_received",
                  "late_camera_frames", "bad_messages")
        text = ", ".join(f"{k} {msg[k]}" for k in fields if k in msg)
        self.rec.log("log", rr.TextLog(f"the session ended: {text}", level="INFO"))
