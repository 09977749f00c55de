"""The paper's static scenario: a person folds a T-shirt on a table, seen from above.

The shirt is a mesh (body plus two sleeves, structured grids) lying flat. A fold is a
rotation of everything on one side of a fold line about that line, lifted over the rest
of the stack and laid down on top, so folds of folded layers stack correctly and the
crease bends the triangles across it. The person's hands reach in from the bottom of the
image, take the flap's far edge, carry it over and withdraw.

A correct fold (the paper's "correct fold"): each sleeve folded in along the body's side,
each side folded in by about a quarter of the width, then the top folded down at about half
the length. A bad fold is the same routine done sloppily, with one or two of: a side fold
line off (``offset``), a side's fold line skewed (``skew``), a side's flap left raised and
pressed flat only when the next fold begins (``incomplete``), the top fold before the second
side (``order``), a sleeve not folded in (``sleeve_out``), a fold started, dropped back and
done again (``redo``). What varies for both classes and carries no label: the shirt's pose,
size, proportions, colour and stripes, which side the person starts with, the person's
speed and pauses, the table texture, light, camera height and sensor.

World: metres, table plane z = 0, x to the right, y away from the person; the camera
looks straight down. 30 frames/s.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from flexstate.sim.render import (
    Camera,
    fill_triangles,
    finish,
    grid_triangles,
    triangle_adjacency,
    triangle_shades,
    value_noise,
)

__all__ = [
    "FPS",
    "ACTIONS",
    "BAD_MODES",
    "COURSE_MODES",
    "SHAPE_MODES",
    "Fold",
    "StaticParams",
    "Shirt",
    "make_shirt",
    "fold_program",
    "FoldTimeline",
    "simulate_sequence",
]

FPS = 30.0
ACTIONS = ("good_fold", "bad_fold")
BAD_MODES = ("offset", "skew", "incomplete", "order", "sleeve_out", "redo")
COURSE_MODES = ("incomplete", "order", "redo")     # the course differs, the result hardly
SHAPE_MODES = ("offset", "skew", "sleeve_out")     # the fold lines or a sleeve are off
SHAPE_MODE_P = 0.3                                 # a bad fold's chance of a shape mode too
SIZE = 256
LAYER = 0.004          # cloth thickness, m: a folded flap lies this much above the stack


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


@dataclass(frozen=True, kw_only=True)
class Fold:
    """One fold in the shirt's own frame (origin at the body centre, x right, y to the
    collar), before the shirt's pose is applied.

    The fold line passes through ``point`` at ``angle`` (radians from the +y axis for
    side folds, from the +x axis for the top fold); ``side`` picks the flap: the half-plane
    that contains ``point + side_dir``.
    """

    name: str                          # "left_sleeve" | "left_side" | "right_sleeve" | "right_side" | "top"
    point: tuple[float, float]
    direction: tuple[float, float]     # unit vector along the line
    flap_dir: tuple[float, float]      # unit vector into the flap, perpendicular to the line
    duration: int                      # frames of the fold motion itself
    reach: int                         # frames for the hands to reach the flap
    release: int                       # frames for the hands to withdraw
    pause: int                         # frames of rest after the fold
    end_angle: float = np.pi           # how far the flap is turned (pi: laid flat on top);
                                       # a raised flap is laid flat when the next fold begins
    false_start: float = 0.0           # > 0: first lifted to this angle and dropped back


@dataclass(frozen=True, kw_only=True)
class StaticParams:
    """Everything that defines one static sequence (see :meth:`sample`)."""

    label: str = "good_fold"
    modes: tuple[str, ...] = ()
    n_frames: int = 500
    # the shirt
    body_width: float = 0.50
    body_length: float = 0.68
    sleeve_length: float = 0.20
    sleeve_width: float = 0.17
    sleeve_angle: float = 0.55         # radians below horizontal
    tone: float = 150.0
    stripes: int = 0                   # 0: plain, else the stripe period in grid rows
    stripe_contrast: float = 0.0
    # pose on the table
    pose_x: float = 0.0
    pose_y: float = 0.0
    pose_angle: float = 0.0
    # the folds, in the shirt's frame
    side_inset: tuple[float, float] = (0.26, 0.26)   # fraction of the body width, left and right
    side_skew: tuple[float, float] = (0.0, 0.0)      # radians
    sleeve_inset: tuple[float, float] = (0.01, 0.01)  # m inside the body edge
    top_at: float = 0.5                # fraction of the body length from the top
    top_skew: float = 0.0
    side_end_angle: tuple[float, float] = (np.pi, np.pi)  # < pi: that side's flap left raised
    right_first: bool = False
    order: tuple[str, ...] = ("left_sleeve", "left_side", "right_sleeve", "right_side", "top")
    false_start: tuple[tuple[str, float], ...] = ()   # (fold, angle): lifted that far, dropped, redone
    # the person
    durations: tuple[int, ...] = ()    # per fold in ``order``: (reach, fold, release, pause) flattened
    start_idle: int = 20
    skin: float = 160.0
    # table, light, camera, sensor
    table_tone: float = 110.0
    table_kind: int = 0                # 0 wood grain, 1 cloth weave, 2 mottled
    table_seed: int = 0
    light_x: float = 0.3
    light_y: float = 0.4
    cam_height: float = 1.5
    focal: float = 300.0
    blur_sigma: float = 0.8
    noise_sigma: float = 2.5
    gain: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StaticParams:
        d = dict(d)
        for k in ("modes", "side_inset", "side_skew", "sleeve_inset", "order", "durations", "side_end_angle"):
            if k in d:
                d[k] = tuple(d[k])
        if "false_start" in d:
            d["false_start"] = tuple((str(name), float(a)) for name, a in d["false_start"])
        return cls(**d)

    @classmethod
    def sample(cls, rng: np.random.Generator, label: str, scene_seed: int = 0) -> StaticParams:
        """Draw one sequence: the nuisance first (the same draws whatever the label), then
        the deviations of a bad fold.

        As in the paper's recordings, one dataset is one setup: the T-shirt, the table, the
        camera and the light come from ``scene_seed``. Per sequence: the shirt's pose, the
        person's fold lines within a correct fold's tolerance (so the folded size varies),
        the order of the sides, the speed and pauses, the lighting's flicker.
        """
        if label not in ACTIONS:
            raise ValueError(f"label={label!r}: choose one of {ACTIONS}")
        scene = np.random.default_rng([scene_seed, 0x7541])
        scale = _u(scene, 0.85, 1.15)
        p: dict[str, Any] = dict(
            label=label,
            body_width=0.50 * scale * _u(scene, 0.94, 1.06),
            body_length=0.68 * scale * _u(scene, 0.94, 1.06),
            sleeve_length=0.20 * scale * _u(scene, 0.85, 1.15),
            sleeve_width=0.17 * scale * _u(scene, 0.9, 1.1),
            sleeve_angle=_u(scene, 0.35, 0.75),
            tone=_u(scene, 120.0, 215.0),
            stripes=int(scene.choice([0, 0, 2, 3])),
            stripe_contrast=_u(scene, 0.12, 0.3),
            skin=_u(scene, 120.0, 200.0),
            table_kind=int(scene.integers(0, 3)),
            table_seed=int(scene.integers(0, 2**31)),
            light_x=_u(scene, -0.5, 0.5),
            light_y=_u(scene, -0.5, 0.5),
            cam_height=_u(scene, 1.4, 1.6),
            focal=_u(scene, 285.0, 315.0),
            blur_sigma=_u(scene, 0.6, 1.1),
            noise_sigma=_u(scene, 1.5, 4.0),
        )
        # The table differs from the shirt by 35-90 grey levels, darker or lighter.
        tt = p["tone"] + (1.0 if scene.random() < 0.5 else -1.0) * _u(scene, 35.0, 90.0)
        p["table_tone"] = float(tt if 50.0 <= tt <= 225.0 else 2 * p["tone"] - tt)
        inset = _u(rng, 0.2, 0.3)
        p.update(
            n_frames=int(rng.integers(400, 601)),
            pose_x=_u(rng, -0.05, 0.05),
            pose_y=_u(rng, -0.04, 0.04),
            pose_angle=_u(rng, -0.35, 0.35),
            side_inset=(inset + _u(rng, -0.02, 0.02), inset + _u(rng, -0.02, 0.02)),
            side_skew=(_u(rng, -0.05, 0.05), _u(rng, -0.05, 0.05)),
            sleeve_inset=(_u(rng, 0.0, 0.03), _u(rng, 0.0, 0.03)),
            top_at=_u(rng, 0.42, 0.58),
            top_skew=_u(rng, -0.05, 0.05),
            right_first=bool(rng.random() < 0.5),
            start_idle=int(rng.integers(10, 40)),
            gain=_u(rng, 0.96, 1.04),
        )
        # Drawn for both labels so the nuisance is the same whatever the label.
        first, second = ("right", "left") if p["right_first"] else ("left", "right")
        order = [f"{first}_sleeve", f"{first}_side", f"{second}_sleeve", f"{second}_side", "top"]
        # A bad fold is always done in a wrong course (one of COURSE_MODES) and sometimes
        # also sloppily shaped (one of SHAPE_MODES): the course is what the paper's model reads.
        course_mode = COURSE_MODES[int(rng.integers(0, len(COURSE_MODES)))]
        shape_mode = SHAPE_MODES[int(rng.integers(0, len(SHAPE_MODES)))]
        with_shape = bool(rng.random() < SHAPE_MODE_P)
        which = int(rng.integers(0, 2))                # which side a deviation hits
        sign = 1.0 if rng.random() < 0.5 else -1.0
        dev = rng.random(4)
        redo_fold = int(rng.integers(0, 4))
        redo_angle = _u(rng, 0.3, 0.6) * np.pi
        modes: tuple[str, ...] = ()
        false_start: dict[str, float] = {}
        loose_side: dict[str, float] = {}
        if label == "bad_fold":
            modes = tuple(sorted({course_mode, shape_mode} if with_shape else {course_mode}))
            insets = list(p["side_inset"])
            skews = list(p["side_skew"])
            if "offset" in modes:       # one side folded in clearly more or less than the other
                insets[which] = float(np.clip(inset + sign * (0.08 + 0.05 * dev[0]), 0.08, 0.42))
            if "skew" in modes:         # one side's fold line visibly slanted
                skews[which] = sign * (0.1 + 0.08 * dev[2])
            if "incomplete" in modes:   # one side's flap left raised, pressed flat only later
                loose_side[("left", "right")[which]] = (0.72 + 0.16 * dev[3]) * np.pi
            if "order" in modes:        # the top fold before the second side
                order = order[:2] + ["top"] + order[2:4]
            if "sleeve_out" in modes:   # one sleeve is never folded in
                order.remove(f"{('left', 'right')[which]}_sleeve")
            if "redo" in modes:         # a fold started, dropped back, and done again
                false_start[order[min(redo_fold, len(order) - 1)]] = redo_angle
            p["side_inset"], p["side_skew"] = tuple(insets), tuple(skews)
        p["false_start"] = tuple(sorted(false_start.items()))
        p["side_end_angle"] = (loose_side.get("left", np.pi), loose_side.get("right", np.pi))
        p["modes"] = modes
        p["order"] = tuple(order)
        # The person's timing: reach, fold, release, pause for each fold (frames at 30 fps),
        # then stretched or squeezed to the sequence length.
        raw = []
        for _ in range(5):
            raw += [_u(rng, 8, 16), _u(rng, 30, 70), _u(rng, 7, 14), _u(rng, 4, 30)]
        raw = np.array(raw[: 4 * len(order)])
        tail = _u(rng, 20, 60)
        budget = p["n_frames"] - p["start_idle"] - tail
        durations = np.maximum(np.round(raw * budget / raw.sum()), 3).astype(int)
        p["durations"] = tuple(int(d) for d in durations)
        return cls(**p)


# -- the shirt mesh ---------------------------------------------------------------------------

@dataclass
class Shirt:
    """The mesh: vertices ``(N, 3)`` in world coordinates, triangles ``(T, 3)``, and a
    per-triangle albedo (grey level)."""

    vertices: np.ndarray
    triangles: np.ndarray
    albedo: np.ndarray
    parts: dict[str, np.ndarray] = field(default_factory=dict)   # vertex indices per part


def _person(p: StaticParams) -> np.ndarray:
    """Where the person stands: at the bottom of the image, in front of the shirt."""
    return np.array([p.pose_x, -0.9])


def _pose(p: StaticParams) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(p.pose_angle), np.sin(p.pose_angle)
    return np.array([[c, -s], [s, c]]), np.array([p.pose_x, p.pose_y])


def make_shirt(p: StaticParams) -> Shirt:
    """The flat shirt, posed on the table."""
    W, L = p.body_width, p.body_length
    nbx, nby = 15, 19
    u = np.linspace(-W / 2, W / 2, nbx)
    v = np.linspace(-L / 2, L / 2, nby)
    by, bx = np.meshgrid(v, u, indexing="ij")
    # A slight taper to the hem and a neckline dip at the collar.
    bx = bx * (1.0 - 0.05 * (0.5 - by / L))
    neck = 0.09 * W / 0.5
    dip = np.clip(1.0 - (bx / neck) ** 2, 0.0, None) * 0.05
    by = by - dip * np.clip((by - (L / 2 - 0.08)) / 0.08, 0.0, 1.0)
    body = np.stack([bx, by], axis=-1).reshape(-1, 2)
    parts_xy = [body]
    tris = [grid_triangles(nbx, nby)]
    rows = [np.repeat(np.arange(nby), nbx)]
    offset = len(body)
    nsx, nsy = 6, 6
    sleeves = {}
    for side in (-1.0, 1.0):
        shoulder = np.array([side * W / 2 * 0.97, L / 2 - 0.01])
        armpit = np.array([side * W / 2, L / 2 - p.sleeve_width * 1.15])
        out = np.array([side * np.cos(p.sleeve_angle), -np.sin(p.sleeve_angle)])
        cuff_top = shoulder + out * p.sleeve_length * 1.25
        cuff_bottom = armpit + out * p.sleeve_length * 0.7
        a = np.linspace(0, 1, nsx)[None, :, None]
        b = np.linspace(0, 1, nsy)[:, None, None]
        # Bilinear patch: columns from the body edge out to the cuff, rows top to bottom.
        top = shoulder + a * (cuff_top - shoulder)
        bottom = armpit + a * (cuff_bottom - armpit)
        grid = (top * (1 - b) + bottom * b).reshape(-1, 2)
        sleeves["left" if side < 0 else "right"] = np.arange(offset, offset + len(grid))
        parts_xy.append(grid)
        tris.append(grid_triangles(nsx, nsy, offset))
        rows.append(np.full(len(grid), -1))
        offset += len(grid)
    xy = np.concatenate(parts_xy)
    rot, shift = _pose(p)
    world = xy @ rot.T + shift
    vertices = np.concatenate([world, np.zeros((len(world), 1))], axis=1)
    triangles = np.concatenate(tris)
    albedo = np.full(len(triangles), p.tone)
    if p.stripes:
        row = np.concatenate(rows)[triangles].min(axis=1)
        striped = (row >= 0) & ((row // p.stripes) % 2 == 1)
        albedo = np.where(striped, p.tone * (1.0 - p.stripe_contrast), albedo)
    parts = {"body": np.arange(len(body)), "left_sleeve": sleeves["left"], "right_sleeve": sleeves["right"]}
    return Shirt(vertices, triangles, albedo, parts)


def fold_program(p: StaticParams) -> list[Fold]:
    """The folds in the order the person does them, fold lines in the shirt's frame."""
    W, L = p.body_width, p.body_length
    d = p.durations
    folds = []
    for k, name in enumerate(p.order):
        reach, duration, release, pause = d[4 * k: 4 * k + 4]
        if name.endswith("sleeve"):
            side = -1.0 if name.startswith("left") else 1.0
            inset = p.sleeve_inset[0 if side < 0 else 1]
            point = (side * (W / 2 - inset), L / 2)
            direction, flap = (0.0, 1.0), (side, 0.0)
        elif name.endswith("side"):
            side = -1.0 if name.startswith("left") else 1.0
            i = 0 if side < 0 else 1
            point = (side * W * (0.5 - p.side_inset[i]), 0.0)
            a = p.side_skew[i]
            direction, flap = (np.sin(a), np.cos(a)), (side * np.cos(a), -side * np.sin(a))
        else:  # top
            point = (0.0, L / 2 - p.top_at * L)
            a = p.top_skew
            direction, flap = (np.cos(a), np.sin(a)), (-np.sin(a), np.cos(a))
        folds.append(Fold(name=name, point=point, direction=tuple(map(float, direction)),
                          flap_dir=tuple(map(float, flap)), duration=duration, reach=reach,
                          release=release, pause=pause,
                          end_angle=(p.side_end_angle[0 if name.startswith("left") else 1]
                                     if name.endswith("side") else np.pi),
                          false_start=dict(p.false_start).get(name, 0.0)))
    return folds


def _ease(t: np.ndarray | float) -> np.ndarray | float:
    """Smooth 0 -> 1 (a person's hand accelerates and slows down)."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _fold_angles(fold: Fold) -> np.ndarray:
    """The flap's angle in each frame of a fold. A false start spends the first 35 % of the
    frames lifting the flap to ``false_start`` and 10 % letting it fall back flat."""
    n = fold.duration
    if fold.false_start <= 0:
        return fold.end_angle * _ease(np.arange(1, n + 1) / n)
    n_up, n_down = max(int(0.35 * n), 1), max(int(0.10 * n), 1)
    n_fold = max(n - n_up - n_down, 1)
    up = fold.false_start * _ease(np.arange(1, n_up + 1) / n_up)
    down = fold.false_start * (1.0 - np.arange(1, n_down + 1) / n_down) ** 2   # falls, accelerating
    again = fold.end_angle * _ease(np.arange(1, n_fold + 1) / n_fold)
    return np.concatenate([up, down, again])


@dataclass
class FoldTimeline:
    """Plays the fold program frame by frame: shirt vertices and the hands per frame."""

    params: StaticParams
    shirt: Shirt
    folds: list[Fold]

    def frames(self):
        """Yield ``(vertices (N, 3), hands (k, 3) or None)`` for each of ``n_frames``."""
        p = self.params
        rot, shift = _pose(p)
        x = self.shirt.vertices.copy()
        person = _person(p)
        # Where the hands wait, out of view near the person's body.
        rest = np.array([[person[0] - 0.25, person[1], 0.35], [person[0] + 0.25, person[1], 0.35]])
        count = 0
        for _ in range(p.start_idle):
            if count == p.n_frames:
                return
            count += 1
            yield x, None
        loose = None          # (turned, angle) of a flap left raised, laid flat next
        for fold in self.folds:
            if loose is not None:
                # The person presses the loose flap down before reaching for the next fold.
                settle, angle = loose
                n = max(fold.reach // 2, 3)
                for k in range(n):
                    if count == p.n_frames:
                        return
                    x = settle(angle + (np.pi - angle) * float(_ease((k + 1) / n)))
                    count += 1
                    yield x, None
                loose = None
            q = shift + rot @ np.array(fold.point)
            u = rot @ np.array(fold.direction)
            nrm = rot @ np.array(fold.flap_dir)
            rel = x[:, :2] - q
            s = rel @ nrm
            t = rel @ u
            flap = s > 1e-4
            if not flap.any():
                continue
            h = float(x[:, 2].max()) + LAYER / 2
            # The hands take the flap's far edge at two places along the line.
            ft = t[flap]
            idx = np.flatnonzero(flap)
            lo, hi = np.quantile(ft, [0.2, 0.8])
            grips = []
            for band in (ft <= lo, ft >= hi):
                cand = idx[band] if band.any() else idx
                grips.append(cand[np.argmax(s[cand])])
            x0 = x.copy()

            def turned(theta: float, x0=x0, flap=flap, s=s, t=t, q=q, u=u, nrm=nrm, h=h) -> np.ndarray:
                w = x0[flap, 2] - h
                s2 = s[flap] * np.cos(theta) - w * np.sin(theta)
                w2 = s[flap] * np.sin(theta) + w * np.cos(theta)
                out = x0.copy()
                out[flap, :2] = q + np.outer(t[flap], u) + np.outer(s2, nrm)
                out[flap, 2] = h + w2
                return out

            lift = np.array([0.0, 0.0, 0.025])
            start = x0[grips] + lift
            for k in range(fold.reach):
                if count == p.n_frames:
                    return
                a = _ease((k + 1) / fold.reach)
                count += 1
                yield x0, rest + a * (start - rest)
            for theta in _fold_angles(fold):
                if count == p.n_frames:
                    return
                x = turned(theta)
                count += 1
                yield x, x[grips] + lift
            if fold.end_angle < np.pi:
                loose = (turned, fold.end_angle)
            end = x[grips] + lift
            for k in range(fold.release):
                if count == p.n_frames:
                    return
                a = _ease((k + 1) / fold.release)
                count += 1
                yield x, end + a * (rest - end)
            for _ in range(fold.pause):
                if count == p.n_frames:
                    return
                count += 1
                yield x, None
        while count < p.n_frames:
            count += 1
            yield x, None


# -- rendering -------------------------------------------------------------------------------

def table_texture(p: StaticParams, size: int) -> np.ndarray:
    """The table top: wood grain, a woven cloth, or a mottled surface; float32 grey."""
    rng = np.random.default_rng(p.table_seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    if p.table_kind == 0:        # wood: stretched noise, wavy grain lines, plank seams
        n = value_noise(rng, size, 24)
        warp = 6.0 * value_noise(rng, size, 5)
        grain = np.sin((yy + warp * 3.0) * 0.35 + 8.0 * n)
        img = p.table_tone * (1.0 + 0.08 * grain + 0.12 * (n - 0.5))
        period = int(rng.integers(60, 100))
        img[(yy.astype(int) % period) < 2] *= 0.7
    elif p.table_kind == 1:      # cloth weave: a fine check plus a coarse mottle
        weave = np.sin(xx * 1.7) * np.sin(yy * 1.7)
        img = p.table_tone * (1.0 + 0.05 * weave + 0.18 * (value_noise(rng, size, 8) - 0.5))
    else:                        # mottled laminate with a few scratches
        img = p.table_tone * (1.0 + 0.3 * (value_noise(rng, size, 12) - 0.5)
                              + 0.1 * (value_noise(rng, size, 50) - 0.5))
        for _ in range(6):
            a, b = rng.uniform(0, size, 2), rng.uniform(0, size, 2)
            cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), float(p.table_tone * 0.8), 1)
    return img.astype(np.float32)


def _hand_polys(hands: np.ndarray, person: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """World polygons of the arms (quads from the hand to the shoulder) and hands."""
    arms, palms = [], []
    for k, hand in enumerate(hands):
        shoulder = np.array([person[0] + (-0.2 if k == 0 else 0.2), person[1], 0.45])
        d = hand[:2] - shoulder[:2]
        d = d / max(np.linalg.norm(d), 1e-6)
        n = np.array([-d[1], d[0]])
        wrist = hand - np.append(d * 0.06, 0.0)
        arm = np.array([
            np.append(wrist[:2] + n * 0.035, wrist[2] + 0.02),
            np.append(wrist[:2] - n * 0.035, wrist[2] + 0.02),
            np.append(shoulder[:2] - n * 0.05, shoulder[2]),
            np.append(shoulder[:2] + n * 0.05, shoulder[2]),
        ])
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        palm = np.stack([hand[0] + 0.055 * np.cos(ang) * d[0] - 0.04 * np.sin(ang) * d[1],
                         hand[1] + 0.055 * np.cos(ang) * d[1] + 0.04 * np.sin(ang) * d[0],
                         np.full(12, hand[2] + 0.02)], axis=1)
        arms.append(arm)
        palms.append(palm)
    return arms, palms


def render_frames(p: StaticParams, rng: np.random.Generator) -> tuple[np.ndarray, Camera]:
    """Frames ``(n_frames, 256, 256)`` uint8 of the whole fold, and the camera; ``rng``
    draws the sensor noise."""
    shirt = make_shirt(p)
    timeline = FoldTimeline(p, shirt, fold_program(p))
    centre = np.array([p.pose_x * 0.5, p.pose_y * 0.5 - 0.03, 0.0])
    cam = Camera(position=centre + np.array([0.0, 0.0, p.cam_height]), target=centre,
                 focal=p.focal, size=SIZE)
    table = table_texture(p, SIZE)
    light = np.array([p.light_x, p.light_y, 1.0])
    shadow_dir = -light[:2] / light[2]
    person = _person(p)
    tris = shirt.triangles
    adjacency = triangle_adjacency(tris)
    frames = np.empty((p.n_frames, SIZE, SIZE), dtype=np.uint8)
    shadow = np.zeros((SIZE, SIZE), dtype=np.float32)
    scale = 16.0
    for f, (x, hands) in enumerate(timeline.frames()):
        # Shadows on the table: every triangle (and the arms) projected along the light.
        shadow[:] = 0.0
        flat = x.copy()
        flat[:, :2] += shadow_dir * (x[:, 2:3] + 0.004)
        flat[:, 2] = 0.0
        suv, _ = cam.project(flat)
        polys = list(np.round(suv[tris] * scale).astype(np.int32))
        arms: list[np.ndarray] = []
        palms: list[np.ndarray] = []
        if hands is not None:
            arms, palms = _hand_polys(hands, person)
            for poly in arms + palms:
                fp = poly.copy()
                fp[:, :2] += shadow_dir * fp[:, 2:3]
                fp[:, 2] = 0.0
                polys.append(np.round(cam.project(fp)[0] * scale).astype(np.int32))
        cv2.fillPoly(shadow, polys, 1.0, lineType=cv2.LINE_8, shift=4)
        shadow = cv2.GaussianBlur(shadow, (0, 0), 2.5)
        img = table * (1.0 - 0.35 * shadow)
        uv, depth = cam.project(x)
        shades = triangle_shades(x, tris, cam.position, light, shirt.albedo, ambient=0.55)
        fill_triangles(img, uv, depth, tris, shades, occlusion_step=0.5 * LAYER, adjacency=adjacency)
        for arm, palm in zip(arms, palms, strict=True):
            cv2.fillConvexPoly(img, np.round(cam.project(arm)[0] * scale).astype(np.int32),
                               float(p.skin * 0.85), lineType=cv2.LINE_8, shift=4)
            cv2.fillConvexPoly(img, np.round(cam.project(palm)[0] * scale).astype(np.int32),
                               float(p.skin), lineType=cv2.LINE_8, shift=4)
        frames[f] = finish(img, rng, blur_sigma=p.blur_sigma, noise_sigma=p.noise_sigma, gain=p.gain)
    return frames, cam


def simulate_sequence(p: StaticParams, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, Any]]:
    """Frames ``(n_frames, 256, 256)`` uint8 and the sequence's facts (label, modes, the
    order of folds). The label is the person's: a bad fold is one done with deviations.
    ``rng`` draws the sensor noise; everything else is in ``p``."""
    frames, _ = render_frames(p, rng)
    return frames, {"label": p.label, "modes": list(p.modes), "order": list(p.order)}
