"""The tests' synthetic frames, all in one place (each scene is what some tests need):

- ``make_sequence`` / ``write_dataset``: two actions that visit the *same* shapes in a
  different temporal order (the paper's point: the information is in the transitions):
  ``tri_to_square`` shows a triangle, then a square; ``square_to_tri`` the reverse. Pose,
  size and the switch time are randomised per sequence.
- ``ellipse_sequence``: a circle deforming into a wide (``widen``) or tall (``heighten``)
  ellipse, wobbling a little so every frame differs: what the daemon's tiny model
  (``tests/service/synthetic.py``) tells apart within a few frames.
- ``make_motion`` / ``make_novel``: flexstate's own method's scenes, an object moving on a
  textured background. ``up`` and ``down``: a bright square rests at a random place for a
  random while (nothing tells the actions apart), then moves up or down; ``make_novel``: an
  action no model here is trained on (a large dark bar sweeping sideways over a bright
  frame). The background is a fixed smooth texture per episode, so a method must see the
  object, not the room.
- ``cloth_frames``: filled smooth blobs with fold lines and noise (the fast paths' frames).
- ``make_folds``: the fold-event reader's still scene: a light sheet on a textured table,
  folded strip by strip by an arm that reaches in through the bottom border, pauses between
  folds at a random pace. ``good``: five folds with the largest last; ``bad``: the largest
  third (the top fold too early); options for a fold undone and redone and a flap that settles
  with no arm in view.

``write_video`` writes any of them as a lossless video file.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from flexstate.io.data import write_video as _write_video

__all__ = ["ACTIONS", "ELLIPSE_ACTIONS", "ELLIPSE_SHAPE", "MOTIONS", "FOLD_ACTIONS", "make_folds", "make_sequence",
           "write_dataset", "ellipse_sequence", "texture", "square_path", "make_motion",
           "make_novel", "cloth_frames", "write_video", "SHIRT_ACTIONS", "make_shirt_folds", "lab_scene"]

ACTIONS = ("square_to_tri", "tri_to_square")
ELLIPSE_ACTIONS = ("heighten", "widen")
ELLIPSE_SHAPE = (64, 64)
MOTIONS = ("down", "up")


def write_video(path: str | Path, frames: np.ndarray, fps: float = 100.0) -> Path:
    """Lossless FFV1 video (the core's writer), at 100 fps unless told otherwise."""
    return _write_video(path, frames, fps)


# -- shapes in a different order -------------------------------------------------------------
def _polygon(n_sides: int, center, radius: float, angle: float) -> np.ndarray:
    a = angle + np.arange(n_sides) * 2 * np.pi / n_sides
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], 1).astype(np.int32)


def make_sequence(action: str, rng: np.random.Generator, n_frames: int = 60, size: int = 96) -> np.ndarray:
    """(n_frames, size, size) uint8 frames of one sequence."""
    first, second = (3, 4) if action == "tri_to_square" else (4, 3)
    switch = int(n_frames * rng.uniform(0.4, 0.6))
    cx, cy = size / 2 + rng.uniform(-6, 6, 2)
    radius = size * rng.uniform(0.25, 0.35)
    angle = rng.uniform(0, 0.3)
    out = np.empty((n_frames, size, size), np.uint8)
    for t in range(n_frames):
        img = np.full((size, size), 40, np.uint8)
        sides = first if t < switch else second
        r = radius * (1 + 0.05 * np.sin(t / 5))
        cv2.fillPoly(img, [_polygon(sides, (cx, cy), r, angle + 0.01 * t)], 210)
        out[t] = img
    return out


def write_dataset(root: Path, n_per_action: int = 4, n_frames: int = 60, size: int = 96,
                  seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for action in ACTIONS:
        for i in range(n_per_action):
            write_video(root / action / f"seq{i:02d}.avi", make_sequence(action, rng, n_frames, size), 30.0)
    return root


# -- deforming ellipses ----------------------------------------------------------------------
def ellipse_sequence(action: str, n_frames: int = 40, seed: int = 0,
                     shape: tuple[int, int] = ELLIPSE_SHAPE) -> np.ndarray:
    """(n_frames, H, W) uint8: a filled grey ellipse on black deforming as ``action`` says."""
    if action not in ELLIPSE_ACTIONS:
        raise ValueError(f"action={action!r}: one of {ELLIPSE_ACTIONS}")
    rng = np.random.default_rng(seed)
    H, W = shape
    out = np.zeros((n_frames, H, W), np.uint8)
    r0 = min(H, W) * 0.18
    grow = min(H, W) * 0.22
    for t in range(n_frames):
        s = t / max(n_frames - 1, 1)
        a = r0 + grow * s + rng.normal(0, 0.4)   # the axis that grows
        b = r0 - 0.35 * r0 * s + rng.normal(0, 0.4)
        ax = (a, b) if action == "widen" else (b, a)
        centre = (int(W / 2 + rng.integers(-2, 3)), int(H / 2 + rng.integers(-2, 3)))
        cv2.ellipse(out[t], centre, (max(int(ax[0]), 2), max(int(ax[1]), 2)),
                    float(rng.normal(0, 3)), 0, 360, 200, -1)
    return out


# -- an object moving on a texture -----------------------------------------------------------
def texture(rng: np.random.Generator, size: int, lo: int, hi: int) -> np.ndarray:
    """A smooth random grey texture in [lo, hi]."""
    t = cv2.GaussianBlur(rng.uniform(0, 1, (size, size)).astype(np.float32), (0, 0), 2.0)
    t = (t - t.min()) / (np.ptp(t) + 1e-9)
    return (lo + (hi - lo) * t).astype(np.uint8)


def square_path(action: str, rng: np.random.Generator, n_frames: int, size: int):
    """Per-frame (x, y) of the square's top-left corner and its side."""
    side = int(rng.integers(8, 12))
    x0 = rng.uniform(size * 0.3, size * 0.6)
    y0 = rng.uniform(size * 0.35, size * 0.5)
    start = int(rng.integers(4, 9))
    speed = rng.uniform(0.6, 1.0) * (-1 if action == "up" else 1)
    t = np.arange(n_frames)
    y = y0 + speed * np.clip(t - start, 0, None)
    x = x0 + 0.1 * np.sin(t / 3.0)
    return x, y, side


def _noisy(f: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    if noise <= 0:
        return f
    return np.clip(f + rng.normal(0, noise, f.shape), 0, 255).astype(np.uint8)


def make_motion(action: str, rng: np.random.Generator, n_frames: int = 30, size: int = 64,
                noise: float = 3.0) -> np.ndarray:
    """(n_frames, size, size) uint8 frames of one ``up`` or ``down`` episode, with Gaussian
    sensor noise of ``noise`` grey levels."""
    bg = texture(rng, size, 20, 70)
    x, y, side = square_path(action, rng, n_frames, size)
    out = np.empty((n_frames, size, size), np.uint8)
    for i in range(n_frames):
        f = bg.copy()
        xi, yi = int(round(x[i])), int(round(y[i]))
        f[max(yi, 0):max(yi + side, 0), max(xi, 0):max(xi + side, 0)] = 210
        out[i] = _noisy(f, rng, noise)
    return out


def make_novel(rng: np.random.Generator, n_frames: int = 30, size: int = 64, noise: float = 3.0) -> np.ndarray:
    """An unseen action: a tall dark bar sweeping fast across a bright textured frame."""
    bg = texture(rng, size, 150, 230)
    out = np.empty((n_frames, size, size), np.uint8)
    width = int(rng.integers(14, 20))
    for i in range(n_frames):
        f = bg.copy()
        x = int(round(i * (size - width) / (n_frames - 1)))
        f[2:size - 2, x:x + width] = 10
        out[i] = _noisy(f, rng, noise)
    return out


# -- cloth-like blobs ------------------------------------------------------------------------
def cloth_frames(n: int, size: int, seed: int) -> np.ndarray:
    """Filled smooth blobs with fold lines and noise: ~500-1500 edge pixels at 256."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, size, size), np.uint8)
    ang = np.linspace(0, 2 * np.pi, 128, endpoint=False)
    for t in range(n):
        img = np.full((size, size), 40.0, np.float32)
        k = np.arange(1, 5)[:, None]
        r = 0.3 * size * (1 + (rng.normal(0, 0.1, (4, 1)) / k * np.cos(k * ang + rng.uniform(0, 6, (4, 1)))).sum(0))
        c = size / 2 + rng.normal(0, 0.02 * size, 2)
        poly = np.stack([c[0] + r * np.cos(ang), c[1] + 0.8 * r * np.sin(ang)], 1)
        cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], 170.0, cv2.LINE_AA, shift=4)
        p0, p1 = (c + rng.normal(0, 0.1 * size, (2, 2))).astype(int)
        cv2.line(img, tuple(map(int, p0)), tuple(map(int, p1)), 110.0, 3, cv2.LINE_AA)
        img += rng.normal(0, 3, img.shape).astype(np.float32)
        out[t] = np.clip(img, 0, 255).astype(np.uint8)
    return out


# -- a sheet folded strip by strip on a table ------------------------------------------------
FOLD_ACTIONS = ("bad", "good")
_STRIPS = ((14, 18), (46, 50), (18, 24), (40, 46), (24, 40))   # columns of each fold's flap, largest last


def make_folds(action: str, rng: np.random.Generator, size: int = 64, noise: float = 2.0,
               order: tuple[int, ...] | None = None, redo: int | None = None, unaided: int | None = None,
               pace: float = 1.0) -> np.ndarray:
    """(T, size, size) uint8 frames: a sheet (rows 12-44, columns 14-50 at 64) folded in five
    strips, each by an arm (a dark bar from the bottom border) that reaches in, darkens the
    strip step by step (the flap laid over), withdraws, and pauses. ``order``: the strips'
    order (default: ``good`` the largest last, ``bad`` the largest third); ``redo``: that fold
    is half done, undone and done again; ``unaided``: after that fold the strip goes on
    changing after the arm has left (a flap settling by itself); ``pace`` scales every duration."""
    k = size / 64
    bg = texture(rng, size, 60, 110).astype(np.float32)
    sheet = bg.copy()
    r0, r1 = int(12 * k), int(44 * k)
    sheet[r0:r1, int(14 * k):int(50 * k)] = 175.0
    if order is None:
        order = (0, 1, 2, 3, 4) if action == "good" else (0, 1, 4, 2, 3)
    frames: list[np.ndarray] = []

    def d(lo, hi):
        return max(int(round(rng.integers(lo, hi + 1) * pace)), 1)

    def emit(img, arm_col=None, arm_top=None):
        f = img.copy()
        if arm_col is not None:
            f[int(arm_top):, max(arm_col - int(4 * k), 0):arm_col + int(4 * k)] = 45.0      # an arm 8 cells wide
        frames.append(f)

    for _ in range(d(12, 18)):
        emit(sheet)
    for j, s in enumerate(order):
        c0, c1 = int(_STRIPS[s][0] * k), int(_STRIPS[s][1] * k)
        col, top = (c0 + c1) // 2, r0 + (r1 - r0) // 2
        before = sheet.copy()
        after = sheet.copy()
        after[r0:r1, c0:c1] = 100.0
        n_reach = d(3, 5)
        for i in range(n_reach):
            emit(sheet, col, size - (size - top) * (i + 1) / n_reach)
        path = [0.5, 0.0, 1.0] if redo == j else [1.0]
        level = 0.0
        for goal in path:
            n = d(8, 14)
            for i in range(n):
                a = level + (goal - level) * (i + 1) / n
                sheet = before + a * (after - before)
                emit(sheet, int(c0 + (c1 - c0) * (1 - a)), top)      # the hand carries the flap over
            level = goal
        n_rel = d(3, 5)
        for i in range(n_rel):
            emit(sheet, c0, top + (size - top) * (i + 1) / n_rel)
        for _ in range(d(8, 16)):
            emit(sheet)
        if unaided == j:        # the flap settles further with no arm in view
            settled = sheet.copy()
            settled[r0:r1, c0:c1] = 60.0
            n = d(3, 4)
            for i in range(n):
                emit(sheet + (settled - sheet) * (i + 1) / n)
            sheet = settled
            for _ in range(d(8, 12)):
                emit(sheet)
    for _ in range(d(12, 18)):
        emit(sheet)
    gain = 1.0 + 0.02 * np.sin(np.arange(len(frames)) / 7.0)      # lamp flicker
    out = np.stack(frames) * gain[:, None, None]
    return np.clip(out + rng.normal(0, noise, out.shape), 0, 255).astype(np.uint8)


# -- a shirt that folds by itself (no arm in view) -------------------------------------------
SHIRT_ACTIONS = ("bad", "good")


def make_shirt_folds(action: str, rng: np.random.Generator, size: int = 64, noise: float = 2.0,
                     order: tuple[str, ...] | None = None, stop: dict[str, float] | None = None,
                     angle: float = 0.0, scale: float = 1.0, gain: float = 1.0, pace: float = 1.0) -> np.ndarray:
    """(T, size, size) uint8 frames: a light T-shirt (a body with two sleeves) on a textured
    table, seen from above, folding by itself with no arm in view: the left side in, the right
    side in, then the top down, each flap turning about its fold line (its projection shrinks
    by cos of the angle; the turned flap shows a darker back), with pauses at a random pace.
    ``good``: that order, every fold to 180 deg; ``bad``: the top fold first (``order``
    overrides); ``stop``: a fold's final angle in degrees (an incomplete fold stands up at 100-145).
    ``angle`` (deg), ``scale``, ``gain``: the whole scene turned, nearer, brighter."""
    k = size / 64
    table = texture(rng, size, 50, 95).astype(np.float32)
    shirt = np.zeros((size, size), np.uint8)
    cv2.rectangle(shirt, (int(22 * k), int(18 * k)), (int(42 * k), int(50 * k)), 1, -1)
    for pts in ([(22, 18), (13, 27), (17, 31), (22, 26)], [(42, 18), (51, 27), (47, 31), (42, 26)]):
        cv2.fillPoly(shirt, [(np.array(pts) * k).astype(np.int32)], 1)
    if order is None:
        order = ("left", "right", "top") if action == "good" else ("top", "left", "right")
    stop = dict(stop or {})
    lines = {"left": 28 * k, "right": 36 * k, "top": 32 * k}
    front = np.where(shirt > 0, 185.0, 0.0).astype(np.float32)

    def fold(img: np.ndarray, m: np.ndarray, side: str, theta: float) -> tuple[np.ndarray, np.ndarray]:
        """The shirt (grey, mask) with the part beyond ``side``'s line turned by theta."""
        c = float(np.cos(theta))
        c = float(np.copysign(max(abs(c), 0.05), c))     # edge-on: a thin sliver, not a singular map
        x0 = lines[side]
        yy, xx = np.mgrid[:size, :size]
        beyond = {"left": xx < x0, "right": xx > x0, "top": yy < x0}[side]
        flap = (m > 0) & beyond
        rest_img, rest = np.where(flap, 0.0, img), np.where(flap, 0, m)
        # a point d beyond the line lands at d cos(theta) from it (the far side past 90 deg)
        if side == "top":
            M = np.array([[1, 0, 0], [0, c, x0 * (1 - c)]], np.float32)
        else:
            M = np.array([[c, 0, x0 * (1 - c)], [0, 1, 0]], np.float32)
        # a flap turned past 90 deg shows its back (darker), a tilted one is shaded by its tilt
        shade = 185.0 - 40.0 * abs(np.sin(theta)) if theta < np.pi / 2 else 150.0 - 20.0 * abs(np.sin(theta))
        f_img = np.where(flap, shade, 0.0).astype(np.float32)
        moved = cv2.warpAffine(f_img, M, (size, size), flags=cv2.INTER_NEAREST)
        mmask = cv2.warpAffine(flap.astype(np.uint8), M, (size, size), flags=cv2.INTER_NEAREST)
        out_img = np.where(mmask > 0, moved, rest_img)
        return out_img, np.maximum(rest, mmask)

    def d(lo: int, hi: int) -> int:
        return max(int(round(rng.integers(lo, hi + 1) * pace)), 1)

    img, m = front.copy(), shirt.copy()
    states: list[tuple[np.ndarray, np.ndarray]] = [(img, m)] * d(14, 20)
    for side in order:
        end = np.deg2rad(stop.get(side, 178.0))
        n = d(14, 22)
        for i in range(n):
            states.append(fold(img, m, side, end * (i + 1) / n))
        img, m = states[-1]
        states += [(img, m)] * d(12, 30)
    states += [(img, m)] * d(30, 45)
    rot = cv2.getRotationMatrix2D((size / 2, size / 2), angle, scale)
    frames = []
    for g, mm in states:
        g2 = cv2.warpAffine(g, rot, (size, size), flags=cv2.INTER_LINEAR)
        m2 = cv2.warpAffine(mm.astype(np.float32), rot, (size, size), flags=cv2.INTER_LINEAR)
        frames.append(np.where(m2 > 0.5, g2 / np.maximum(m2, 1e-3), table))
    out = np.stack(frames) * gain * (1.0 + 0.02 * np.sin(np.arange(len(frames)) / 7.0))[:, None, None]
    return np.clip(out + rng.normal(0, noise, out.shape), 0, 255).astype(np.uint8)


# -- a lab scene, one thing at a time ---------------------------------------------------------
def lab_scene(rng: np.random.Generator, n_frames: int = 2, size: int = 128, *, room: float = 60.0,
              cloth: float = 190.0, distance: float = 1.0, dx: float = 0.0, dy: float = 0.0,
              backdrop: int = 0, relief: float = 20.0, noise: float = 2.0) -> np.ndarray:
    """(n_frames, size, size) uint8: a cloth at rest hanging in a lab, before anything moves
    (what ``flexstate.methods.flex.scene`` reads). The lab's settings, each shifted alone by a test:
    ``room`` and ``cloth`` the grey levels of the room and the lit cloth (brightness),
    ``distance`` the camera's distance (the cloth's size and its offset from the centre scale
    by 1 / distance), ``dx``/``dy`` the camera's pose (where the cloth sits, fractions of the
    side), ``backdrop``/``relief`` the background's texture seed and amplitude. Per episode
    only the camera shakes (a pixel) and the sensor noise differs."""
    bg = texture(np.random.default_rng([backdrop, 0xBAC]), size, 0, 255).astype(np.float32)
    bg = room + relief * (bg / 255.0 - 0.5)
    w, h = 0.26 * size / distance, 0.34 * size / distance
    cx = size * (0.5 + (dx + 0.02) / distance) + rng.uniform(-1, 1)
    cy = size * (0.5 + (dy + 0.05) / distance) + rng.uniform(-1, 1)
    f = bg.copy()
    f[int(round(cy - h / 2)):int(round(cy + h / 2)), int(round(cx - w / 2)):int(round(cx + w / 2))] = cloth
    out = np.empty((n_frames, size, size), np.uint8)
    for i in range(n_frames):
        out[i] = np.clip(f + rng.normal(0, noise, f.shape), 0, 255).astype(np.uint8)
    return out
