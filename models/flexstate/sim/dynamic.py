"""The paper's dynamic scenario: a high-speed robot folds a thin cloth in the air.

A rectangular cloth hangs from a gripper that holds its upper rim. The gripper accelerates
upwards, reverses sharply and moves down and back; the lower half of the cloth keeps its
upward momentum, folds over in front of the upper half, and its rim flies towards the
gripper's jaw. The robot's controller watches the rim (as the high-speed vision of the
paper's lab does) and starts to close the jaw, which takes 8 ms, the moment the rim comes
within ``reach`` of the jaw line; if it never does, the jaw closes ``TIMEOUT_FRAMES`` after
the gripper stopped. The fold succeeds iff the rim arrived and arrived slowly enough for
the jaw to hold it (``rim_speed <= hold_speed``): a rim that comes too short, or too fast,
is not caught. Nothing assigns the label; it is read off the simulated cloth.

Generator version 3: the recording is locked to the robot's program (its motion starts at
a fixed time before the frame ``grasp_at`` = 216 of 384, where the rim arrives on average)
and runs on after the grasp. After the jaw has shut, the hand pulls down by ``pull`` and
rests (the same program whatever happened): a held rim follows the hand, a rim that was
missed or slipped out flies on and falls freely. So the consequence of the grasp is in
view for ~150 ms, as on a real lab's recording, while the swing before it is the same
physics as in version 2 (without its wind-up dip).

Coordinates: x to the right (along the rim), y towards the camera, z up; metres, seconds.
The camera looks at the cloth from the front (from +y) and records 1000 frames/s.

What varies per sequence is what the paper calls hard to control — the cloth's initial sag
and position, how taut the rim is held, the swing speed, stiffness, damping and drag — plus
nuisance that carries no information about the outcome (cloth size and mass, camera pose,
lighting, exposure, noise).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexstate.sim.cloth import Cloth, ClothMaterial, grid_normals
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
    "DynamicParams",
    "DynamicOutcome",
    "PhysicsResult",
    "GripperProgram",
    "simulate_physics",
    "camera_of",
    "lab_background",
    "render_frames",
    "simulate_sequence",
]

FPS = 1000.0
ACTIONS = ("success", "failure")
SIZE = 256


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _logu(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


@dataclass(frozen=True, kw_only=True)
class DynamicParams:
    """Everything that defines one dynamic sequence (all randomised by :meth:`sample`)."""

    # cloth (nuisance: size and mass)
    width: float = 0.30
    height: float = 0.36
    mass: float = 0.012
    # hard to control (the paper): stretch, stiffness, damping, drag
    rim_spread: float = 0.95            # held rim length / cloth width (< 1: slack rim)
    stretch_compliance: float = 1e-6
    bend_compliance: float = 0.4
    damping: float = 0.6
    drag: float = 0.6                   # 0.5 rho C_d, kg/m^3
    # initial sag and position
    sag: float = 0.1                    # bow of the hanging cloth: angle change, rad
    tilt: float = 0.0                   # angle of the hanging cloth from vertical, rad (+: lower rim towards the camera)
    twist: float = 0.0                  # tilt difference between the right and left edges, rad
    sway: float = 0.0                   # initial swing velocity of the lower rim in y, m/s
    start_x: float = 0.0                # gripper start position, m
    start_z: float = 0.0
    # the swing (execution varies around the robot's program)
    speed: float = 1.0                  # scales all gripper velocities and time
    lift: float = 3.4                   # peak upward speed, m/s (before ``speed``)
    drop: float = 2.6                   # peak downward speed after the reversal, m/s
    back: float = 0.8                   # backward speed while moving down, m/s
    start_ms: float = 26.0              # the motion starts this long after the recording's first frame, ms (may be < 0)
    grasp_at: int = 216                 # the recording frame the program aims the grasp at (start_ms is set from it)
    pull: float = 0.11                  # after the grasp the hand pulls down this far, m, and rests
    reach: float = 0.05                 # the jaw closes when the rim is this close to its line, m
    hold_speed: float = 2.2             # the jaw holds a rim that arrives at most this fast, m/s
    # camera, light and sensor (nuisance)
    cam_x: float = 0.0
    cam_z: float = 0.05
    cam_dist: float = 1.6
    cam_az: float = 0.0                 # camera azimuth from the front, rad (+: from the right)
    cam_target_z: float = -0.04         # height the camera is aimed at, m
    cam_roll: float = 0.0
    focal: float = 540.0
    light_x: float = 0.4
    light_z: float = 0.8
    albedo: float = 200.0               # the side facing the camera at rest
    back_ratio: float = 0.95            # the other side's albedo / albedo (woven cloth: about the same)
    ambient: float = 0.35
    blur_sigma: float = 0.9
    noise_sigma: float = 3.0
    gain: float = 1.0
    scene_seed: int = 0                 # the lab background; one per dataset

    @classmethod
    def sample(cls, rng: np.random.Generator, scene_seed: int = 0, n_frames: int = 384) -> DynamicParams:
        """Draw one sequence's parameters; the ranges give about a third successes.

        As in the paper's lab, one dataset is one setup: the cloth, the camera, the lamps
        and the room come from ``scene_seed`` alone, and only shake a little between
        sequences. What varies per sequence is what the paper calls hard to control: how
        the cloth hangs (sag, tilt, twist, sway, position), how taut the rim is held, its
        stretch, stiffness, damping and drag, and the swing.

        The recording (``simulate_physics``) is locked to the robot's program: its motion
        starts ``start_ms`` after the first frame, chosen so that the rim arrives (on
        average, at ``GRASP_PROGRAM_TIME``) at frame ``grasp_at`` = 56 % of ``n_frames``
        (216 of 384), give or take 5 ms of trigger jitter; the recording then runs on
        past the grasp, the pull and the rest.
        """
        scene = np.random.default_rng([scene_seed, 0x5CE2E])
        p = cls(
            # the setup (per dataset)
            width=_u(scene, 0.27, 0.33),
            height=_u(scene, 0.33, 0.39),
            mass=_u(scene, 0.009, 0.015),
            cam_x=_u(scene, -0.03, 0.03) + _u(rng, -0.002, 0.002),
            cam_z=_u(scene, 0.0, 0.1) + _u(rng, -0.002, 0.002),
            cam_dist=_u(scene, 1.5, 1.7),
            cam_roll=_u(scene, -0.03, 0.03) + _u(rng, -0.002, 0.002),
            focal=_u(scene, 520.0, 560.0),
            light_x=_u(scene, 0.1, 0.7),
            light_z=_u(scene, 0.5, 1.0),
            albedo=_u(scene, 170.0, 220.0),
            back_ratio=_u(scene, 0.88, 1.0),
            ambient=_u(scene, 0.25, 0.45),
            blur_sigma=_u(scene, 0.6, 1.2),
            noise_sigma=_u(scene, 2.0, 4.5),
            gain=_u(rng, 0.96, 1.04),               # lamp flicker between recordings
            scene_seed=scene_seed,
            # hard to control (per sequence)
            rim_spread=_u(rng, 0.86, 1.0),
            stretch_compliance=_logu(rng, 1e-8, 1e-6),
            bend_compliance=_logu(rng, 0.15, 1.2),
            damping=_u(rng, 0.2, 1.5),
            drag=_u(rng, 0.35, 0.9),
            sag=_u(rng, -0.15, 0.15),
            tilt=_u(rng, -0.12, 0.12),
            twist=_u(rng, -0.1, 0.1),
            sway=_u(rng, -0.15, 0.15),
            start_x=_u(rng, -0.03, 0.03),
            start_z=_u(rng, -0.03, 0.03),
            speed=_u(rng, 0.88, 1.12),
            lift=_u(rng, 3.4, 4.0),
            drop=_u(rng, 2.2, 3.0),
            back=_u(rng, 0.6, 1.0),
            pull=_u(rng, 0.08, 0.14),               # (version 2 drew post_ms here)
            start_ms=_u(rng, -5.0, 5.0),            # the camera's trigger against the robot's start
        )
        # Lock the recording to the program: the motion starts so that a rim arriving at the
        # program's nominal grasp time is at frame grasp_at. This depends on the robot's own
        # speed setting only, never on what the cloth does (a recording aligned on the actual
        # arrival would tell the arrival time, which goes with the label, from the swing's
        # phase in every early frame).
        grasp_at = int(round(GRASP_FRACTION * n_frames))
        start_ms = grasp_at - 1000.0 * GRASP_PROGRAM_TIME / p.speed + p.start_ms
        return dataclasses.replace(p, grasp_at=grasp_at, start_ms=float(start_ms))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DynamicParams:
        return cls(**d)

    def material(self) -> ClothMaterial:
        return ClothMaterial(
            mass=self.mass, stretch_compliance=self.stretch_compliance,
            bend_compliance=self.bend_compliance, drag_normal=self.drag, damping=self.damping,
        )


def _ramp(t: float) -> float:
    """Smooth 0 -> 1 on t in [0, 1] (half cosine)."""
    t = min(max(t, 0.0), 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * t)


# The robot's program as velocity keyframes (program time s, v_z m/s, v_y m/s) at speed 1;
# velocities are cosine-interpolated between keyframes. 100 ms of acceleration upwards to
# ``lift``, a 30 ms reversal to ``drop`` downwards while moving back by ``back``, and 80 ms
# to rest (the swing; version 2 began with an 80 ms wind-up dip, dropped so that the whole
# swing fits into the 216 frames before the grasp). Once the jaw has shut (whatever it
# holds), the hand pulls down by ``pull`` in ``PULL_TIME`` (a cosine bump of velocity, added
# to what is left of the swing) and rests: the same motion whether the rim was caught or not.
SWING_REST = 3              # keyframe index: the swing has come to rest
PULL_DELAY_FRAMES = 2       # the pull starts this long after the jaw has shut
PULL_TIME = 0.06            # s (at speed 1)
GRASP_PROGRAM_TIME = 0.19   # program time at which the rim arrives on average, s
GRASP_FRACTION = 216 / 384  # the recording frame (fraction) the program aims the grasp at


def _keyframes(lift: float, drop: float, back: float) -> np.ndarray:
    return np.array([
        [0.000, 0.0, 0.0],
        [0.100, lift, 0.0],
        [0.130, -drop, -back],
        [0.210, 0.0, 0.0],
    ])


@dataclass(frozen=True)
class GripperProgram:
    """The robot's program: the swing (see ``_keyframes``), then the pull once the jaw has
    shut; ``speed`` scales velocities and time."""

    lift: float
    drop: float
    back: float
    speed: float
    t_start: float               # the motion's start, seconds after the simulation's first frame
    pull: float = 0.0            # m

    @classmethod
    def of(cls, p: DynamicParams, lead_ms: float = 0.0) -> GripperProgram:
        """The program of ``p``; ``lead_ms``: the simulation starts this long before the
        recording's first frame."""
        return cls(lift=p.lift, drop=p.drop, back=p.back, speed=p.speed,
                   t_start=(p.start_ms + lead_ms) / 1000.0, pull=p.pull)

    @property
    def keyframes(self) -> np.ndarray:
        return _keyframes(self.lift, self.drop, self.back)

    @property
    def t_grasp(self) -> float:
        """The swing has come to rest (the jaw closes by 20 ms after this at the latest)."""
        return self.t_start + float(self.keyframes[SWING_REST, 0]) / self.speed

    @property
    def pull_time(self) -> float:
        return PULL_TIME / self.speed

    def velocity(self, t: float, t_pull: float | None = None) -> np.ndarray:
        """The gripper's velocity at ``t``; with ``t_pull``, the pull started then."""
        kf = self.keyframes
        tau = (t - self.t_start) * self.speed            # program time
        v = np.zeros(3)
        if 0 < tau < kf[-1, 0]:
            k = int(np.searchsorted(kf[:, 0], tau, side="right")) - 1
            a = _ramp((tau - kf[k, 0]) / (kf[k + 1, 0] - kf[k, 0]))
            v[1] = (kf[k, 2] + (kf[k + 1, 2] - kf[k, 2]) * a) * self.speed
            v[2] = (kf[k, 1] + (kf[k + 1, 1] - kf[k, 1]) * a) * self.speed
        if t_pull is not None and t_pull < t < t_pull + self.pull_time:
            # A velocity bump 0 -> peak -> 0 of mean pull / pull_time.
            u = (t - t_pull) / self.pull_time
            v[2] -= (self.pull / self.pull_time) * (1.0 - np.cos(2.0 * np.pi * u))
        return v


@dataclass(frozen=True)
class DynamicOutcome:
    """What the physics decided at the grasp.

    The jaw starts to close when the lower rim first comes within ``reach`` of its line
    (the controller sees it arrive) or, if it never does, ``TIMEOUT_FRAMES`` after the
    gripper came to rest. The rim is caught iff it arrived and its speed relative to the
    jaw was at most ``hold_speed``: a faster rim slips out of the jaw before it shuts.
    """

    success: bool
    arrived: bool                # the rim came within reach (the jaw was triggered by it)
    rim_distance: float          # mean distance of the lower rim to the jaw line at grasp_frame, m
    reach: float                 # the distance at which the jaw is triggered, m
    rim_speed: float             # mean speed of the lower rim relative to the jaw at grasp_frame, m/s
    hold_speed: float            # success iff arrived and rim_speed <= hold_speed
    grasp_frame: int             # the jaw starts to close (simulation frame)
    closed_frame: int            # the jaw is shut
    rest_frame: int              # the swing came to rest
    rim_offset_y: float          # mean lower rim minus jaw at grasp_frame, m (towards the camera +)
    rim_offset_z: float          # (up +)
    max_stretch: float           # largest relative stretch of any stretch constraint
    grasped_particles: int       # lower-rim particles held after a successful grasp
    first_frame: int             # simulation frame of the first recorded frame
    pull_frame: int = 0          # the hand starts to pull down (simulation frame; PULL_DELAY_FRAMES after closed_frame)
    end_frame: int = 0           # the pull ends: the hand rests for good

    @property
    def grasp_index(self) -> int:
        """The frame of the recording at which the jaw starts to close."""
        return self.grasp_frame - self.first_frame

    @property
    def label(self) -> str:
        return ACTIONS[0] if self.success else ACTIONS[1]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["label"] = self.label
        d["grasp_index"] = self.grasp_index
        return d


@dataclass
class PhysicsResult:
    positions: np.ndarray        # (T, N, 3) float32 cloth particles per recorded frame
    gripper: np.ndarray          # (T, 3) gripper centre per recorded frame
    outcome: DynamicOutcome
    nx: int
    ny: int


# The jaw sits in front of the gripper bar, where the folded-over layer arrives.
JAW_OFFSET = np.array([0.0, 0.03, -0.01])
CLOSE_FRAMES = 8        # the jaw takes 8 ms to shut
PULL_FRAMES = 6         # a caught rim is drawn a little into the shut jaw over 6 ms
TIMEOUT_FRAMES = 20     # the jaw closes anyway this long after the gripper stopped
WATCH_FROM = 0.13       # program time (s, at speed 1) from which the controller watches the rim (the reversal's end)
LEAD_FRAMES = 30        # the simulation starts at least this long before the recording (and before the motion)
OCCLUSION_STEP = 0.008  # m: a layer this far in front of another shades it (contact shadow)


def simulate_physics(
    p: DynamicParams, n_frames: int, *, nx: int = 15, ny: int = 19, substeps: int = 8,
    settle_ms: int = 30, window: str = "record",
) -> PhysicsResult:
    """Integrate the cloth at ``FPS * substeps`` Hz and record ``n_frames`` frames.

    ``window="record"`` (the recording): ``n_frames`` frames from the recording's first
    frame, the motion starting ``p.start_ms`` after it; the rim arrives near frame
    ``p.grasp_at`` and the recording runs on past the grasp. The simulation starts
    ``LEAD_FRAMES`` (or more, if the motion starts before the recording) earlier, the cloth
    hanging (swaying by ``p.sway``), so the first frame is a frame of the same physics.
    ``window="start"``: frames ``0 ..  n_frames-1`` of the simulation, the lead included.
    The simulation always runs at least to the shut jaw, so the outcome is defined either
    way. Positions are recorded at the end of each frame interval.
    """
    if window not in ("record", "start"):
        raise ValueError(f"window={window!r}: 'record' or 'start'")
    cloth = Cloth.hanging(nx=nx, ny=ny, width=p.width, height=p.height, material=p.material(),
                          origin=np.array([p.start_x, 0.0, p.start_z]))
    g = cloth.grid()
    # Initial sag, tilt and twist: each column is bent into an arc of constant curvature
    # (angle from the vertical changing linearly along it) without changing its length.
    xs = np.linspace(-0.5, 0.5, nx)
    ds = p.height / (ny - 1)
    s = np.arange(ny) * ds
    theta = (p.tilt + p.twist * xs)[None, :] + p.sag * (1.0 - 2.0 * s / p.height)[:, None]
    # Midpoint rule: segment k uses the angle at its middle.
    mid = 0.5 * (theta[1:] + theta[:-1])
    g[1:, :, 1] = np.cumsum(ds * np.sin(mid), axis=0)
    g[1:, :, 2] = p.start_z - np.cumsum(ds * np.cos(mid), axis=0)
    # A slack rim: the held edge is shorter than the cloth is wide.
    squeeze = 1.0 - (1.0 - p.rim_spread) * (1.0 - s / p.height)[:, None] ** 2
    g[:, :, 0] = p.start_x + (g[:, :, 0] - p.start_x) * squeeze
    cloth.v[:, 1] = (p.sway * (s / p.height)[:, None] * np.ones((1, nx))).ravel()
    top = np.arange(nx)
    cloth.pin(top)
    cloth.add_tethers(slack=0.01)
    rim_offsets = cloth.x[top] - np.array([p.start_x, 0.0, p.start_z])

    dt = 1.0 / (FPS * substeps)
    lead = LEAD_FRAMES + max(0, int(np.ceil(-p.start_ms)))   # simulation frames before the recording
    program = GripperProgram.of(p, lead_ms=lead)
    gripper = np.array([p.start_x, 0.0, p.start_z])
    # Let the constraints relax before recording (the gripper is still).
    for _ in range(settle_ms * substeps):
        cloth.step(dt, rim_offsets + gripper)

    rest_frame = int(round(program.t_grasp * FPS))
    watch_frame = int(np.ceil((program.t_start + WATCH_FROM / program.speed) * FPS))
    first = lead if window == "record" else 0
    need = first + n_frames                  # simulation frames to record
    lower = np.arange((ny - 1) * nx, ny * nx)
    positions: list[np.ndarray] = []
    grip_track: list[np.ndarray] = []
    max_stretch = 0.0
    grasp: tuple[int, bool, float, np.ndarray, float] | None = None
    outcome: DynamicOutcome | None = None
    held_from = held_to = np.zeros((0, 3))
    t_pull: float | None = None
    f = 0
    while True:
        closed_frame = grasp[0] + CLOSE_FRAMES if grasp else None
        if closed_frame is not None and f > closed_frame and f >= need:
            break
        # A caught rim is drawn into the closed jaw over PULL_FRAMES frames, then held.
        a = 0.0 if closed_frame is None else min(max(f - closed_frame, 0) / PULL_FRAMES, 1.0)
        offsets = np.concatenate([rim_offsets, held_from + a * (held_to - held_from)])
        accel = cloth.external_acceleration()    # drag changes slowly within a frame
        for k in range(substeps):
            t = (f + (k + 1) / substeps) / FPS
            gripper = gripper + program.velocity(t, t_pull) * dt
            cloth.step(dt, offsets + gripper, accel)
        max_stretch = max(max_stretch, float(cloth.strain("stretch").max()))
        jaw = gripper + JAW_OFFSET
        if grasp is None and f >= watch_frame:
            rel = cloth.x[lower] - jaw
            dist = float(np.sqrt(rel[:, 1] ** 2 + rel[:, 2] ** 2).mean())   # to the jaw line (along x)
            arrived = dist <= p.reach
            if arrived or f >= rest_frame + TIMEOUT_FRAMES:
                v_jaw = program.velocity((f + 1) / FPS, t_pull)
                speed = float(np.linalg.norm(cloth.v[lower] - v_jaw, axis=1).mean())
                grasp = (f, arrived, dist, rel.mean(axis=0), speed)
        if grasp is not None and f == grasp[0] + CLOSE_FRAMES:
            g_frame, arrived, dist, mean_rel, speed = grasp
            # The jaw is shut (at the end of this frame): the hand pulls down, whatever it holds.
            pull_frame = f + 1 + PULL_DELAY_FRAMES
            t_pull = pull_frame / FPS
            # A rim that arrives faster than the jaw can hold slips out before it shuts.
            success = arrived and speed <= p.hold_speed
            grasped = 0
            if success:
                rel = cloth.x[lower] - jaw
                near = np.sqrt(rel[:, 1] ** 2 + rel[:, 2] ** 2) <= 1.5 * p.reach
                held = lower[near]
                grasped = int(len(held))
                held_from = cloth.x[held] - gripper
                # The shut jaw draws the caught rim a little towards its line.
                held_to = held_from.copy()
                held_to[:, 1:] = JAW_OFFSET[1:] + 0.8 * (held_from[:, 1:] - JAW_OFFSET[1:])
                cloth.pin(held)     # sorted indices: the held ones come after the upper rim
            outcome = DynamicOutcome(
                success=bool(success), arrived=bool(arrived), rim_distance=dist, reach=p.reach,
                rim_speed=speed, hold_speed=p.hold_speed, grasp_frame=g_frame,
                closed_frame=g_frame + CLOSE_FRAMES, rest_frame=rest_frame,
                rim_offset_y=float(mean_rel[1]), rim_offset_z=float(mean_rel[2]),
                max_stretch=max_stretch, grasped_particles=grasped, first_frame=first,
                pull_frame=pull_frame, end_frame=int(np.ceil((t_pull + program.pull_time) * FPS)),
            )
        positions.append(cloth.x.astype(np.float32))
        grip_track.append(gripper.copy())
        f += 1
    assert outcome is not None and grasp is not None
    pos = np.stack(positions[first:need])
    grip = np.stack(grip_track[first:need])
    outcome = dataclasses.replace(outcome, max_stretch=max_stretch)
    return PhysicsResult(pos, grip, outcome, nx, ny)


# -- rendering -------------------------------------------------------------------------------

def camera_of(p: DynamicParams) -> Camera:
    """The frontal high-speed camera, slightly jittered per sequence."""
    target = np.array([0.0, 0.0, p.cam_target_z])
    offset = np.array([p.cam_dist * np.sin(p.cam_az), p.cam_dist * np.cos(p.cam_az), p.cam_z - p.cam_target_z])
    position = target + offset + np.array([p.cam_x, 0.0, 0.0])
    return Camera(position=position, target=target, focal=p.focal, size=SIZE, roll=p.cam_roll)


def lab_background(scene_seed: int) -> np.ndarray:
    """The lab behind the robot, as seen (defocused) by the camera: a wall with panels,
    a shelf line, cables and a table edge, all with their own texture and edges.

    The layout comes from ``scene_seed`` (one lab per dataset); the camera's small shake
    between sequences is in the camera pose, the lamp flicker in the gain.
    """
    import cv2

    srng = np.random.default_rng([scene_seed, 0xB4C6])
    big = SIZE + 32
    # The lab is dimmer than the lit cloth: the high-speed camera's lamps light the scene.
    img = 55.0 + 30.0 * value_noise(srng, big, 6) + 12.0 * value_noise(srng, big, 40)
    img = img.astype(np.float32)
    for _ in range(int(srng.integers(4, 7))):          # wall panels and cabinets
        x0, y0 = srng.integers(0, big - 40, 2)
        w, h = srng.integers(30, 110, 2)
        step = srng.uniform(40, 70) * (1.0 if srng.random() < 0.6 else -1.0)
        tone = float(np.clip(img[y0, x0] + step, 10, 150))
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), tone, -1)
        cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), tone * 0.6, 1)
    for _ in range(int(srng.integers(2, 4))):          # cables
        pts = np.cumsum(srng.normal(0, 9, (8, 2)), axis=0) + srng.uniform(0, big, 2)
        cv2.polylines(img, [pts.astype(np.int32)], False, float(srng.uniform(15, 35)), 2)
    table = int(srng.integers(int(0.8 * big), int(0.92 * big)))  # the table edge at the bottom
    img[table:] = img[table:] * 0.6 + 45.0
    img[table:table + 2] = 25.0
    img = cv2.GaussianBlur(img, (0, 0), 1.3)           # out of focus behind the cloth
    dx, dy = srng.integers(0, 32, 2)
    return img[dy:dy + SIZE, dx:dx + SIZE]


def _gripper_mesh(centre: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gripper as boxes: a jaw bar along the rim and the wrist above it.

    Returns vertices ``(V, 3)``, triangles ``(T, 3)`` and flat grey values ``(T,)``.
    """
    boxes = [  # (centre offset, half sizes, grey)
        (np.array([0.0, 0.012, 0.004]), np.array([width / 2 + 0.02, 0.018, 0.014]), 135.0),
        (np.array([0.0, -0.01, 0.11]), np.array([0.025, 0.025, 0.10]), 105.0),
    ]
    verts, tris, vals = [], [], []
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for k, (off, half, grey) in enumerate(boxes):
        verts.append(centre + off + corners * half)
        tris.append(faces + 8 * k)
        # Faces towards the camera (+y) and up catch the light; the rest is darker.
        vals.append(grey * np.array([1.0, 1.0, 0.8, 0.8, 0.9, 0.9, 1.15, 1.15, 0.7, 0.7, 0.7, 0.7]))
    return np.concatenate(verts), np.concatenate(tris), np.concatenate(vals)


def render_frames(p: DynamicParams, physics: PhysicsResult, rng: np.random.Generator) -> np.ndarray:
    """Frames ``(T, 256, 256)`` uint8 of the recorded motion, seen by the frontal camera."""
    cam = camera_of(p)
    eye = cam.position
    light = np.array([p.light_x, 1.0, p.light_z])
    tris = grid_triangles(physics.nx, physics.ny)
    albedo = p.albedo
    background = lab_background(p.scene_seed)
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    r2 = ((xx - SIZE / 2) ** 2 + (yy - SIZE / 2) ** 2) / (SIZE / 2) ** 2
    vignette = (1.0 - 0.22 * r2).astype(np.float32)
    frames = np.empty((len(physics.positions), SIZE, SIZE), dtype=np.uint8)
    nv = physics.nx * physics.ny
    all_tris = np.concatenate([tris, _gripper_mesh(physics.gripper[0], 0.3)[1] + nv])
    adjacency = triangle_adjacency(all_tris)
    for f, x in enumerate(physics.positions):
        gv, gt, gval = _gripper_mesh(physics.gripper[f], p.width * p.rim_spread)
        verts = np.concatenate([x.astype(np.float64), gv])
        normals = grid_normals(x.reshape(physics.ny, physics.nx, 3)).reshape(-1, 3)
        shades = triangle_shades(x, tris, eye, light, albedo, p.ambient, translucency=0.25,
                                 vertex_normals=normals, albedo_back=albedo * p.back_ratio)
        uv, depth = cam.project(verts)
        img = background.copy()
        fill_triangles(img, uv, depth, all_tris, np.concatenate([shades, gval]),
                       occlusion_step=OCCLUSION_STEP, adjacency=adjacency)
        frames[f] = finish(img, rng, blur_sigma=p.blur_sigma, noise_sigma=p.noise_sigma,
                           gain=p.gain, vignette=vignette)
    return frames


def simulate_sequence(
    p: DynamicParams, rng: np.random.Generator, n_frames: int = 384, **physics_options: Any,
) -> tuple[np.ndarray, DynamicOutcome]:
    """Simulate and render one sequence: frames ``(n_frames, 256, 256)`` uint8 and the
    outcome the physics decided. ``rng`` drives the rendering noise only; everything
    physical is in ``p``."""
    physics = simulate_physics(p, n_frames, **physics_options)
    return render_frames(p, physics, rng), physics.outcome
