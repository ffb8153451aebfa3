"""Synthetic multi-camera sequences of the seed's protocols (3.1 and 5.0).

Variants:
- ``rps``: rock-paper-scissors, 60 transitions by default, each of the 6 ordered
  transitions equally often, in a random order, while the hand also moves
  globally (the seed's training and test takes);
- ``easy``: the hand rotating in place while the fingers extend and flex (5.0);
- ``pen``: the easy motion with a pen held between index and middle finger that
  occludes the hand and breaks its silhouette (5.0).

Kinds:
- ``silhouette``: 8-bit masks, the tracker's input as it is;
- ``rgb``: colour frames as the seed's cameras give them (3.1): a skin-coloured,
  shaded hand in front of a textured non-skin background, each camera with its
  own gain and colour cast, plus the true masks in ``masks/<camera>/`` so that a
  skin segmenter can be trained and scored on them.

An rgb take's backgrounds and lighting (``camera_looks``) follow ``seed`` by
default, so every take has a scene of its own.  ``scene = N`` gives instead
scene N's backgrounds and lighting, the same for every seed: takes of one
static rig in one session (a background model trained on one fits the others),
while another N is another session (each camera's background cloth changes and
the light turns cooler or warmer), for testing a segmenter on a scene it was
not trained on.  ``plate`` leaves the hand out of every frame: the scene's
background plate.

The motion, labels, keypoints and truth are drawn from one
``numpy.random.Generator`` seeded by ``seed``; the rgb appearance draws from a
second one, so the same seed gives the same hand in both kinds and an rgb
sequence's masks equal the silhouette sequence's frames.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.camera import Camera, save_calibration
from common.gestures import GESTURES, gesture_local
from common.hand import HandShape, forward_kinematics
from common.pose import HARD_LOWER, HARD_UPPER, NUM_DOF
from common.primitives import project_skeleton
from common.render import _distance_to_segments, _polygon_signed_distance, _squared_lengths, render_sdf
from common.rig import default_rig

from coordinator.progress import progress as progress_of

VARIANTS = ("rps", "easy", "pen")
KINDS = ("silhouette", "rgb")
VISIBLE_WEIGHT = 1.0
OCCLUDED_WEIGHT = 0.1  # the seed weighs visible points 10x occluded ones (3.3)


@dataclass
class SynthSettings:
    variant: str = "rps"
    num_cameras: int = 5
    image_size: int = 128
    transitions: int = 60
    frames_per_transition: int = 20
    frames: int | None = None  # total; overrides frames_per_transition when given
    seed: int = 0
    faults: bool = False
    first_frame: int = 0
    fps: float = 30.0
    label_every: int = 5
    keypoints_every: int = 15
    keypoint_noise: float = 0.5  # pixels
    name: str = "synthetic"
    kind: str = "silhouette"
    # rgb only: None, the backgrounds and lighting follow ``seed``; N >= 0, scene N's
    # for every seed (``camera_looks``)
    scene: int | None = None
    # rgb only: the scene without the hand (a background plate, as a static rig
    # records before the session, for training a background model): empty
    # masks; the motion, labels, keypoints and truth are the hand's all the same
    plate: bool = False
    # rgb only: the take's light turns warmer by this share, on top of its scene's
    # (``relit``: red x (1 + s), blue x (1 - s)), as a lamp warming up or daylight
    # changing between two takes of one rig; 0 leaves the light as it was
    light_shift: float = 0.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {VARIANTS}, got {self.variant!r}")
        if self.kind not in KINDS:
            raise ValueError(f"kind: expected one of {KINDS}, got {self.kind!r}")
        if self.kind == "rgb" and self.faults:
            raise ValueError("faults: simulated segmentation faults apply to silhouette sequences; an rgb "
                             "sequence gets its faults from the skin segmenter")
        if self.transitions < 6 or self.transitions % 6:
            raise ValueError(f"transitions: expected a positive multiple of 6 (each ordered "
                             f"transition equally often), got {self.transitions}")
        if self.image_size < 16:
            raise ValueError(f"image_size: expected at least 16, got {self.image_size}")
        if self.num_cameras < 1:
            raise ValueError(f"num_cameras: expected at least 1, got {self.num_cameras}")
        if self.frames is not None and self.frames < 2:
            raise ValueError(f"frames: expected at least 2, got {self.frames}")
        if self.scene is not None and (isinstance(self.scene, bool) or not isinstance(self.scene, int)
                                       or self.scene < 0):
            raise ValueError(f"scene: expected None or an integer >= 0, got {self.scene!r}")
        if self.plate and self.kind != "rgb":
            raise ValueError("plate: a background plate is a colour take (kind 'rgb')")
        if self.scene is not None and self.kind != "rgb":
            raise ValueError("scene: backgrounds and lighting belong to colour takes (kind 'rgb')")
        if not (np.isfinite(self.light_shift) and -0.5 <= self.light_shift <= 0.5):
            raise ValueError(f"light_shift: expected a share in [-0.5, 0.5], got {self.light_shift!r}")
        if self.light_shift and self.kind != "rgb":
            raise ValueError("light_shift: lighting belongs to colour takes (kind 'rgb')")
        if self.frames_per_transition < 3:
            raise ValueError(f"frames_per_transition: expected at least 3, got {self.frames_per_transition}")

    def total_frames(self) -> int:
        return self.frames if self.frames is not None else self.transitions * self.frames_per_transition + self.frames_per_transition // 2


# --- motion ------------------------------------------------------------------

def gesture_order(transitions: int, rng: np.random.Generator) -> list[str]:
    """A random walk over the three gestures using every ordered pair equally often.

    Each gesture has as many ways in as out, so an Eulerian circuit of the
    multigraph exists (Hierholzer's algorithm over shuffled edge lists)."""
    per = transitions // 6
    out: dict[int, list[int]] = {g: [h for h in range(3) if h != g] * per for g in range(3)}
    for g in out:
        rng.shuffle(out[g])
    start = int(rng.integers(3))
    stack, circuit = [start], []
    while stack:
        v = stack[-1]
        if out[v]:
            stack.append(out[v].pop())
        else:
            circuit.append(stack.pop())
    circuit.reverse()
    return [GESTURES[i] for i in circuit]


def _smoothstep(t: np.ndarray) -> np.ndarray:
    return t * t * (3 - 2 * t)


def _global_motion(T: int, rng: np.random.Generator, amplitude_rot=(12.0, 18.0, 10.0),
                   amplitude_pos=(3.0, 2.5, 3.0)) -> np.ndarray:
    """Smooth global rotation and position (T, 6): per value, a slow swing plus a
    faster wobble, as a hand held up in front of a rig moves (a few degrees and a
    few millimetres a frame at most)."""
    t = np.arange(T, dtype=np.float64)
    amp = np.array(list(amplitude_rot) + list(amplitude_pos))
    out = np.zeros((T, 6))
    for j in range(6):
        for lo, hi, share in ((90, 300, 0.8), (25, 60, 0.35)):
            period = rng.uniform(lo, hi)
            out[:, j] += share * amp[j] * np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    return out


def rps_motion(s: SynthSettings, rng: np.random.Generator) -> tuple[np.ndarray, dict[int, str]]:
    """Poses (T, 27) and labels for the rock-paper-scissors protocol."""
    T = s.total_frames()
    order = gesture_order(s.transitions, rng)
    block = max(3, T // len(order))  # frames from one gesture's arrival to the next's
    hold = max(1, int(round(0.35 * block)))
    local = np.zeros((T, 21))
    phase_label: list[str] = []
    # every visit of a gesture gets its own small variation of the joint angles
    visits = [gesture_local(g) + rng.normal(0, 4.0, 21) * (np.arange(21) < 20) for g in order]
    for f in range(T):
        k = min(f // block, len(order) - 1)
        within = f - k * block
        if k == len(order) - 1 or within < hold:
            local[f] = visits[k]
            phase_label.append(order[k])
            continue
        u = (within - hold + 1) / (block - hold + 1)
        w = _smoothstep(np.asarray(u))
        local[f] = (1 - w) * visits[k] + w * visits[k + 1]
        phase_label.append(order[k] if w < 0.1 else order[k + 1] if w > 0.9 else "transition")
    poses = np.concatenate([local, _global_motion(T, rng)], axis=1)
    labels = {s.first_frame + f: phase_label[f] for f in range(0, T, s.label_every)}
    return poses, labels


def easy_motion(s: SynthSettings, rng: np.random.Generator) -> tuple[np.ndarray, dict[int, str]]:
    """The hand rotating in place while the fingers extend and flex (seed 5.0)."""
    T = s.total_frames()
    t = np.arange(T, dtype=np.float64)
    period = rng.uniform(36, 48)
    w = 0.5 - 0.5 * np.cos(2 * np.pi * t / period)  # 0 open .. 1 closed
    open_, closed = gesture_local("paper"), gesture_local("rock")
    local = (1 - w)[:, None] * open_ + w[:, None] * closed
    glob = _global_motion(T, rng, amplitude_rot=(15.0, 35.0, 12.0), amplitude_pos=(1.0, 1.0, 1.0))
    poses = np.concatenate([local, glob], axis=1)
    labels = {}
    for f in range(0, T, s.label_every):
        labels[s.first_frame + f] = "paper" if w[f] < 0.1 else "rock" if w[f] > 0.9 else "transition"
    return poses, labels


# --- images ------------------------------------------------------------------

def render_field(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Implicit rendering R (H, W) of one candidate in one camera (R < 0 inside),
    computed in its bounding box only; +inf elsewhere, which lies outside the hand."""
    W, H = size
    x0, y0, x1, y1 = _hand_box(caps, polys, poly_r, size)
    field = np.full((H, W), np.inf)
    if x1 < x0 or y1 < y0:
        return field
    off = np.array([x0, y0], dtype=np.float32)
    c = caps.copy()
    c[:, 0:2] -= off
    c[:, 2:4] -= off
    field[y0:y1 + 1, x0:x1 + 1] = render_sdf(c, polys - off, poly_r, (x1 - x0 + 1, y1 - y0 + 1))
    return field


def _hand_box(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray, size: tuple[int, int]):
    """The pixel box (x0, y0, x1, y1) ``render_field`` computes R in."""
    W, H = size
    pts = np.concatenate([caps[:, 0:2], caps[:, 2:4], polys.reshape(-1, 2)])
    pad = float(max(caps[:, 4].max(), poly_r.max())) + 2
    x0, y0 = np.floor(pts.min(axis=0) - pad).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0) + pad).astype(int)
    return max(x0, 0), max(y0, 0), min(x1, W - 1), min(y1, H - 1)


def _capsules_into(local: np.ndarray, caps: np.ndarray) -> None:
    """``local`` (h, w) |= each capsule's R_i < 0 over the pixels of its own box,
    all capsules' pixels in one flat batch through render_sdf's own segment
    distance, so the same R_i to the bit."""
    h, w = local.shape
    a, b, r = caps[:, 0:2], caps[:, 2:4], caps[:, 4]
    lo = np.floor(np.minimum(a, b) - r[:, None] - 1).astype(int)
    hi = np.ceil(np.maximum(a, b) + r[:, None] + 1).astype(int)
    u0, v0 = np.maximum(lo[:, 0], 0), np.maximum(lo[:, 1], 0)
    u1, v1 = np.minimum(hi[:, 0], w - 1), np.minimum(hi[:, 1], h - 1)
    bw, bh = np.maximum(u1 - u0 + 1, 0), np.maximum(v1 - v0 + 1, 0)
    counts = bw * bh
    total = int(counts.sum())
    if not total:
        return
    # each pixel's capsule and its place in that capsule's box
    owner = np.repeat(np.arange(len(caps)), counts)
    k = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    bw_o = bw[owner]
    x = (u0[owner] + k % bw_o).astype(np.float64)
    y = (v0[owner] + k // bw_o).astype(np.float64)
    ab = b - a
    d = _distance_to_segments(x, y, a[owner, 0], a[owner, 1], ab[owner, 0], ab[owner, 1],
                              _squared_lengths(ab)[owner])
    inside = d - r[owner] < 0
    local[y[inside].astype(int), x[inside].astype(int)] = True


def rasterize(caps: np.ndarray, polys: np.ndarray, poly_r: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Silhouette (H, W) bool of one candidate in one camera: ``render_field(...) < 0``
    to the bit, each primitive's R_i evaluated only in its own box (R < 0 needs
    some R_i < 0, which only a pixel within r of the primitive's outline has),
    in the same local coordinates as ``render_field``'s, so every R_i is the
    same float."""
    W, H = size
    mask = np.zeros((H, W), dtype=bool)
    x0, y0, x1, y1 = _hand_box(caps, polys, poly_r, size)
    if x1 < x0 or y1 < y0:
        return mask
    off = np.array([x0, y0], dtype=np.float32)
    c = caps.copy()
    c[:, 0:2] -= off
    c[:, 2:4] -= off
    local = mask[y0:y1 + 1, x0:x1 + 1]
    w, h = x1 - x0 + 1, y1 - y0 + 1
    # one grid of the box's pixel coordinates, sliced by each primitive's box
    grid_x = np.broadcast_to(np.arange(w, dtype=np.float64), (h, w))
    grid_y = np.broadcast_to(np.arange(h, dtype=np.float64)[:, None], (h, w))

    def box(points: np.ndarray, r: float):
        u0, v0 = np.floor(points.min(axis=0) - r - 1).astype(int)
        u1, v1 = np.ceil(points.max(axis=0) + r + 1).astype(int)
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w - 1), min(v1, h - 1)
        if u1 < u0 or v1 < v0:
            return None
        where = (slice(v0, v1 + 1), slice(u0, u1 + 1))
        return where, grid_x[where], grid_y[where]

    _capsules_into(local, np.asarray(c, dtype=np.float64))
    for vertices, r in zip(np.asarray(polys - off, dtype=np.float64), np.asarray(poly_r, dtype=np.float64)):
        b = box(vertices, r)
        if b is not None:
            where, x, y = b
            local[where] |= _polygon_signed_distance(x, y, vertices) - r < 0
    return mask


def _disk(shape, centre, radius) -> np.ndarray:
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    return (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2 <= radius ** 2


def add_faults(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Segmentation faults as a colour segmenter makes them: a ragged contour,
    small holes inside the hand and small skin-coloured blobs beside it."""
    import cv2

    m = mask.astype(np.uint8)
    edge = cv2.dilate(m, np.ones((3, 3), np.uint8)) - cv2.erode(m, np.ones((3, 3), np.uint8))
    flip = (edge > 0) & (rng.random(mask.shape) < 0.25)
    out = mask ^ flip
    ys, xs = np.nonzero(mask)
    if len(xs):
        size = max(mask.shape)
        for _ in range(int(rng.integers(0, 3))):
            i = int(rng.integers(len(xs)))
            out &= ~_disk(mask.shape, (xs[i], ys[i]), rng.uniform(0.6, 1.6) * size / 128)
        for _ in range(int(rng.integers(0, 3))):
            i = int(rng.integers(len(xs)))
            centre = (xs[i] + rng.normal(0, 0.12 * size), ys[i] + rng.normal(0, 0.12 * size))
            out |= _disk(mask.shape, centre, rng.uniform(0.8, 2.0) * size / 128)
    return out


def pen_segments(poses: np.ndarray, shape: HandShape) -> tuple[np.ndarray, float]:
    """The pen (T, 2, 3) held between index and middle finger, turning slowly, and its radius."""
    skel = forward_kinematics(poses, shape)
    kp = skel.keypoints
    grip = 0.5 * (kp[:, 5] + kp[:, 9])  # between the index and middle PIP joints
    across = kp[:, 4] - kp[:, 16]  # index MCP minus little MCP: the hand's width direction
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    along = kp[:, 8] - 0.5 * (kp[:, 20] + kp[:, 21])
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    T = len(poses)
    theta = np.radians(np.arange(T) * 4.0)
    d = np.cos(theta)[:, None] * across + np.sin(theta)[:, None] * along
    half = 7.0
    return np.stack([grip - half * d, grip + half * d], axis=1), 0.35


def _pen_mask(cam: Camera, seg: np.ndarray, radius: float, palm_depth: float, size) -> np.ndarray:
    """Pixels hidden by the pen where it is in front of the hand."""
    seg_cam = cam.to_camera(seg)
    if seg_cam[:, 2].mean() >= palm_depth:
        return np.zeros((size[1], size[0]), dtype=bool)
    uv = cam.project_camera(seg_cam)
    r = radius * cam.focal / seg_cam[:, 2].mean()
    caps = np.zeros((1, 5), dtype=np.float32)
    caps[0] = [uv[0, 0], uv[0, 1], uv[1, 0], uv[1, 1], r]
    far = np.full((2, 4, 2), -1e4, dtype=np.float32)
    return rasterize(np.repeat(caps, 15, axis=0), far, np.zeros(2, np.float32) + 0.01, size)


def keypoint_labels(skel_kp: np.ndarray, segments: np.ndarray, radii: np.ndarray,
                    cam: Camera, rng: np.random.Generator, noise_px: float) -> np.ndarray:
    """(22, 3) rows [x, y, w] for one frame in one camera: projected keypoints with
    label noise, weighted 1 when visible and 0.1 when something nearer covers them."""
    kp_cam = cam.to_camera(skel_kp)
    uv = cam.project_camera(kp_cam)
    seg_cam = cam.to_camera(segments)  # (15, 2, 3)
    a, b = seg_cam[:, 0], seg_cam[:, 1]
    # nine points along every phalanx (15, 9, 3), tested against the ray through
    # each keypoint (22, 3): a keypoint is covered where one of them lies within
    # its phalanx's radius of the ray and nearer the camera than the keypoint
    q = a[:, None] + np.linspace(0, 1, 9)[None, :, None] * (b - a)[:, None]
    depth = np.linalg.norm(kp_cam, axis=1)
    ray = kp_cam / depth[:, None]
    along = np.einsum("ijc,kc->kij", q, ray)  # (22, 15, 9)
    perp = np.linalg.norm(q[None] - along[..., None] * ray[:, None, None], axis=-1)
    hit = (perp < radii[None, :, None]) & (along < depth[:, None, None] - radii[None, :, None] - 0.3)
    occluded = hit.any(axis=(1, 2))
    rows = np.zeros((22, 3))
    # one draw of (22, 2) is the same stream as 22 draws of 2
    rows[:, :2] = uv + rng.normal(0, noise_px, (22, 2)) if noise_px > 0 else uv
    rows[:, 2] = np.where(occluded, OCCLUDED_WEIGHT, VISIBLE_WEIGHT)
    return rows


# --- colour frames ---------------------------------------------------------------

# BGR, 0..255 before lighting.  Skin has red well above blue; every background
# colour has blue at or above red, so no gain or cast below maps one onto the other.
SKIN_BGR = np.array([118.0, 148.0, 208.0])
BACKGROUND_BGR = (
    np.array([150.0, 95.0, 60.0]),   # blue cloth
    np.array([85.0, 135.0, 75.0]),   # green cloth
    np.array([112.0, 104.0, 98.0]),  # grey wall
)
PEN_BGR = np.array([105.0, 45.0, 35.0])
# per-channel (BGR) tint of a scene's light, by scene number modulo 3: neutral,
# cool (bluer), warm (redder); a take without a scene keeps the neutral light
SCENE_TINTS = (
    np.array([1.0, 1.0, 1.0]),
    np.array([1.12, 1.0, 0.88]),
    np.array([0.85, 1.0, 1.15]),
)
_SCENE_STREAM = 7_351  # the generator of scene N is default_rng((_SCENE_STREAM, N))
AMBIENT = 0.45  # share of the light that does not depend on the fake normal
SENSOR_NOISE = 2.5  # grey levels, per pixel and frame


@dataclass(frozen=True)
class CameraLook:
    """One camera's view of the scene: its static background and its lighting."""

    background: np.ndarray  # (H, W, 3) float BGR before lighting
    gain: float
    cast: np.ndarray  # (3,) per-channel multiplier, BGR
    light: np.ndarray  # (2,) image-plane direction the key light comes from


def _smooth_noise(shape: tuple[int, int], scale: float, rng: np.random.Generator) -> np.ndarray:
    import cv2

    field = rng.normal(0.0, 1.0, shape).astype(np.float32)
    field = cv2.GaussianBlur(field, (0, 0), scale)
    return field / max(float(field.std()), 1e-6)


def camera_looks(n: int, size: tuple[int, int], rng: np.random.Generator,
                 scene: int | None = None) -> list[CameraLook]:
    """Backgrounds and lighting of ``n`` cameras; the seed's cameras each see different light.

    ``scene`` None draws them from ``rng`` (the take's own scene).  A scene
    number draws them from a generator of that number alone, leaving ``rng``
    untouched, so every take of scene N shares its backgrounds and lighting;
    scene N gives camera i the background cloth ``BACKGROUND_BGR[(i + N) % 3]``
    and a light tinted by ``SCENE_TINTS[N % 3]``.
    """
    W, H = size
    yy, xx = np.mgrid[0:H, 0:W] / max(W, H)
    shift, tint = 0, SCENE_TINTS[0]
    if scene is not None:
        rng = np.random.default_rng((_SCENE_STREAM, int(scene)))
        shift, tint = int(scene), SCENE_TINTS[int(scene) % len(SCENE_TINTS)]
    looks = []
    for i in range(n):
        base = BACKGROUND_BGR[(i + shift) % len(BACKGROUND_BGR)] * rng.uniform(0.85, 1.15)
        # cloth-like texture: a coarse blotch, a weave and fine grain
        blotch = _smooth_noise((H, W), max(W, H) / 10, rng)
        angle = rng.uniform(0, np.pi)
        weave = np.sin(2 * np.pi * rng.uniform(6, 12) * (np.cos(angle) * xx + np.sin(angle) * yy))
        grain = rng.normal(0.0, 1.0, (H, W))
        texture = 1.0 + 0.12 * blotch + 0.06 * weave + 0.04 * grain
        background = base[None, None, :] * texture[..., None]
        theta = rng.uniform(0, 2 * np.pi)
        looks.append(CameraLook(background=background, gain=float(rng.uniform(0.75, 1.2)),
                                cast=rng.uniform(0.9, 1.1, 3) * tint, light=np.array([np.cos(theta), np.sin(theta)])))
    return looks


def relit(looks: list[CameraLook], shift: float) -> list[CameraLook]:
    """``looks`` under a light warmer by ``shift`` (cooler where negative):
    every camera's cast times (1 - shift, 1, 1 + shift), BGR; 0: ``looks`` as they are."""
    if not shift:
        return looks
    from dataclasses import replace

    tint = np.array([1.0 - shift, 1.0, 1.0 + shift])
    return [replace(look, cast=look.cast * tint) for look in looks]


def colour_frame(field: np.ndarray, caps: np.ndarray, look: CameraLook, occluder: np.ndarray | None,
                 rng: np.random.Generator) -> np.ndarray:
    """A BGR uint8 frame of the hand whose implicit rendering is ``field`` (R < 0 inside).

    Shading fakes a rounded surface from the signed distance: a capsule's
    normal turns towards the camera with depth inside its outline, so
    brightness rises from the contour to the axis over about one finger
    radius, plus a gentle gradient towards the key light.  Edge pixels are
    blended by their coverage, as a real lens blurs the contour.
    """
    H, W = field.shape
    inside = np.clip(-field, 0.0, None)
    radius = max(float(np.median(caps[:, 4])), 1.0)
    u = np.clip(inside / radius, 0.0, 1.0)
    facing = np.sqrt(u * (2.0 - u))
    yy, xx = np.mgrid[0:H, 0:W]
    hand = field < 0
    if hand.any():
        cy, cx = yy[hand].mean(), xx[hand].mean()
        extent = max(float(np.sqrt(hand.sum())), 1.0)
        towards = ((xx - cx) * look.light[0] + (yy - cy) * look.light[1]) / extent
    else:
        towards = np.zeros((H, W))
    shade = (AMBIENT + (1.0 - AMBIENT) * facing) * (1.0 + 0.15 * np.clip(towards, -1.0, 1.0))
    skin = SKIN_BGR[None, None, :] * shade[..., None] * (1.0 + 0.03 * rng.normal(0.0, 1.0, (H, W, 1)))
    coverage = np.clip(0.5 - field, 0.0, 1.0)[..., None]
    image = coverage * skin + (1.0 - coverage) * look.background
    if occluder is not None:
        image[occluder] = PEN_BGR
    image = image * look.gain * look.cast[None, None, :] + rng.normal(0.0, SENSOR_NOISE, image.shape)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


@dataclass
class SynthResult:
    poses: np.ndarray
    labels: dict[int, str]
    frames: np.ndarray
    cameras: list[Camera]
    silhouettes: np.ndarray | None = None  # (T, C, H, W) when kept in memory


def make_truth(s: SynthSettings) -> tuple[np.ndarray, dict[int, str], np.random.Generator]:
    rng = np.random.default_rng(s.seed)
    if s.variant == "rps":
        poses, labels = rps_motion(s, rng)
    else:
        poses, labels = easy_motion(s, rng)
    # stay well inside the hard bounds so the tracker can reach every true pose
    poses[:, :21] = np.clip(poses[:, :21], HARD_LOWER[:21] + 1, HARD_UPPER[:21] - 1)
    assert poses.shape[1] == NUM_DOF
    return poses, labels, rng


def synthesize(out: str | Path, s: SynthSettings, shape: HandShape | None = None,
               progress: bool = True) -> SynthResult:
    """Write a whole sequence directory (README.md, "File formats") and return its truth."""
    from common.segmentation import write_mask
    from common.sequence import Keypoints2D, SequenceInfo, Truth, staged_sequence

    shape = shape or HandShape.default()
    poses, labels, rng = make_truth(s)
    T = len(poses)
    size = (s.image_size, s.image_size)
    cams = default_rig(s.num_cameras, size)
    frames = s.first_frame + np.arange(T)
    info = SequenceInfo(name=s.name, fps=s.fps, first_frame=s.first_frame, num_frames=T,
                        image_size=size, kind=s.kind, cameras=tuple(c.name for c in cams),
                        units="cm")
    skel = forward_kinematics(poses, shape)
    prims = project_skeleton(skel, cams)
    pen = pen_segments(poses, shape) if s.variant == "pen" else None
    # a generator of its own keeps the truth and keypoint noise equal across kinds
    look_rng = np.random.default_rng((s.seed, 1))
    looks = relit(camera_looks(len(cams), size, look_rng, s.scene), s.light_shift) if s.kind == "rgb" else []
    kp2d: dict[int, dict[str, np.ndarray]] = {}
    # built beside its destination and renamed into place at the end, so an
    # interrupted synth leaves no half-written sequence behind
    with staged_sequence(out, info) as writer:
        tmp = writer.root
        for f in progress_of(range(T), T, f"synth {s.variant}", enabled=progress):
            for c, cam in enumerate(cams):
                if s.kind == "rgb":  # the shading needs R itself
                    field = render_field(prims.caps[f, c], prims.polys[f, c], prims.poly_r[f, c], size)
                    if s.plate:  # everything outside the hand
                        field = np.full_like(field, np.inf)
                    m = field < 0
                else:
                    m = rasterize(prims.caps[f, c], prims.polys[f, c], prims.poly_r[f, c], size)
                hidden = None
                if pen is not None and not s.plate:
                    palm_depth = float(cam.to_camera(skel.polygons[f, 0]).mean(axis=0)[2])
                    hidden = _pen_mask(cam, pen[0][f], pen[1], palm_depth, size)
                    m &= ~hidden
                if s.faults:
                    m = add_faults(m, rng)
                if s.kind == "rgb":
                    image = colour_frame(field, prims.caps[f, c], looks[c], hidden, look_rng)
                    writer.write_frame(cam.name, int(frames[f]), image)
                    write_mask(tmp, cam.name, int(frames[f]), m, writer.write_bytes)
                else:
                    writer.write_frame(cam.name, int(frames[f]), m)
            if f % s.keypoints_every == 0:
                kp2d[int(frames[f])] = {cam.name: keypoint_labels(skel.keypoints[f], skel.segments[f],
                                                                   shape.radii.reshape(15), cam, rng,
                                                                   s.keypoint_noise)
                                        for cam in cams}
        writer.write_labels(labels)
        writer.write_keypoints2d(Keypoints2D(kp2d))
        writer.write_truth(Truth(frames=frames, poses=poses, keypoints3d=skel.keypoints))
        save_calibration(tmp / "calibration.toml", cams)
        shape.save(tmp / "hand.toml")
    return SynthResult(poses, labels, frames, cams)
