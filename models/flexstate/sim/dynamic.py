"""The paper's dynamic scenario: a high-speed robot folds a thin cloth in the air.

A rectangular cloth hangs from a gripper that holds its upper rim. The gripper accelerates
upwards, reverses sharply and moves down and back; the lower half of the cloth keeps its
upward momentum, folds over in front of the upper half, and its rim flies towards the
gripper. At a fixed moment of the robot's program (when it has come to rest) the gripper's jaw closes, which
takes 8 ms: the fold succeeds iff the lower rim stays within the jaw's reach the whole time
it closes (``rim_distance <= reach``, ``rim_distance`` the largest mean distance of the
rim to the jaw line during the closing). A rim that arrives too late, too early, or in
the right place but too fast is not caught. Nothing assigns the label; it is read off the
simulated cloth.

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
    start_ms: float = 40.0              # recording starts this long before the motion
    post_ms: float = 20.0               # (sample) the recording ends this long after the jaw shut
    reach: float = 0.05                 # grasp reach of the jaw, m (the success threshold)
    # camera, light and sensor (nuisance)
    cam_x: float = 0.0
    cam_z: float = 0.05
    cam_dist: float = 1.6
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

        The camera is triggered by the robot's controller so that a recording of
        ``n_frames`` frames ends ``post_ms`` after the jaw has shut: the motion starts
        ``start_ms`` into the recording, which therefore varies with the swing speed.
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
            post_ms=_u(rng, 2.0, 12.0),
        )
        motion_ms = 1000.0 * float(_keyframes(p.lift, p.drop, p.back)[-1, 0]) / p.speed
        start = n_frames - p.post_ms - CLOSE_FRAMES - motion_ms
        return dataclasses.replace(p, start_ms=float(max(start, 5.0)))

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
# velocities are cosine-interpolated between keyframes. A small wind-up dip, 100 ms of
# acceleration upwards to ``lift``, a 30 ms reversal to ``drop`` downwards while moving
# back by ``back``, and 80 ms to rest. The gripper closes at the last keyframe.
def _keyframes(lift: float, drop: float, back: float) -> np.ndarray:
    return np.array([
        [0.000, 0.0, 0.0],
        [0.040, -0.8, 0.0],
        [0.080, 0.0, 0.0],
        [0.180, lift, 0.0],
        [0.210, -drop, -back],
        [0.290, 0.0, 0.0],
    ])


@dataclass(frozen=True)
class GripperProgram:
    """The robot's swing (see ``_keyframes``); ``speed`` scales velocities and time."""

    lift: float
    drop: float
    back: float
    speed: float
    t_start: float               # seconds after the recording starts

    @classmethod
    def of(cls, p: DynamicParams) -> GripperProgram:
        return cls(lift=p.lift, drop=p.drop, back=p.back, speed=p.speed, t_start=p.start_ms / 1000.0)

    @property
    def keyframes(self) -> np.ndarray:
        return _keyframes(self.lift, self.drop, self.back)

    @property
    def t_grasp(self) -> float:
        return self.t_start + float(self.keyframes[-1, 0]) / self.speed

    def velocity(self, t: float) -> np.ndarray:
        kf = self.keyframes
        tau = (t - self.t_start) * self.speed            # program time
        if tau <= 0 or tau >= kf[-1, 0]:
            return np.zeros(3)
        k = int(np.searchsorted(kf[:, 0], tau, side="right")) - 1
        a = _ramp((tau - kf[k, 0]) / (kf[k + 1, 0] - kf[k, 0]))
        vz = kf[k, 1] + (kf[k + 1, 1] - kf[k, 1]) * a
        vy = kf[k, 2] + (kf[k + 1, 2] - kf[k, 2]) * a
        return np.array([0.0, vy * self.speed, vz * self.speed])


@dataclass(frozen=True)
class DynamicOutcome:
    """What the physics decided at the grasp moment."""

    success: bool
    rim_distance: float          # largest mean distance of the lower rim to the jaw line
                                 # while the jaw closes (grasp_frame..closed_frame), m
    reach: float                 # success iff rim_distance <= reach
    grasp_frame: int             # the jaw starts to close (the gripper has stopped)
    closed_frame: int            # the jaw is shut
    rim_distance_at_grasp: float  # mean rim distance when the jaw starts to close, m
    rim_offset_y: float          # mean lower rim minus jaw at grasp_frame, m (towards the camera +)
    rim_offset_z: float          # (up +)
    rim_speed: float             # mean speed of the lower rim at grasp_frame, m/s
    max_stretch: float           # largest relative stretch of any stretch constraint
    grasped_particles: int       # lower-rim particles held after a successful grasp

    @property
    def label(self) -> str:
        return ACTIONS[0] if self.success else ACTIONS[1]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["label"] = self.label
        return d


@dataclass
class PhysicsResult:
    positions: np.ndarray        # (T, N, 3) float32 cloth particles per frame
    gripper: np.ndarray          # (T, 3) gripper centre per frame
    outcome: DynamicOutcome
    nx: int
    ny: int


# The jaw sits in front of the gripper bar, where the folded-over layer arrives.
JAW_OFFSET = np.array([0.0, 0.03, -0.01])
CLOSE_FRAMES = 8        # the jaw takes 8 ms to shut
PULL_FRAMES = 6         # a caught rim is drawn a little into the shut jaw over 6 ms
OCCLUSION_STEP = 0.008  # m: a layer this far in front of another shades it (contact shadow)


def simulate_physics(
    p: DynamicParams, n_frames: int, *, nx: int = 15, ny: int = 19, substeps: int = 8,
    settle_ms: int = 30,
) -> PhysicsResult:
    """Integrate the cloth at ``FPS * substeps`` Hz and record ``n_frames`` frames.

    The simulation always runs to the grasp moment, so the outcome is defined even when
    ``n_frames`` ends before it. Positions are recorded at the end of each frame interval.
    """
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
    program = GripperProgram.of(p)
    gripper = np.array([p.start_x, 0.0, p.start_z])
    # Let the constraints relax before recording (the gripper is still).
    for _ in range(settle_ms * substeps):
        cloth.step(dt, rim_offsets + gripper)

    grasp_frame = int(round(program.t_grasp * FPS))
    closed_frame = grasp_frame + CLOSE_FRAMES
    total = max(n_frames, closed_frame + 1)
    positions = np.empty((n_frames, nx * ny, 3), dtype=np.float32)
    grip_track = np.empty((n_frames, 3))
    lower = np.arange((ny - 1) * nx, ny * nx)
    max_stretch = 0.0
    window: list[float] = []          # mean rim-to-jaw distance while the jaw closes
    first: tuple[np.ndarray, float] | None = None
    outcome: DynamicOutcome | None = None
    held_from = held_to = np.zeros((0, 3))
    for f in range(total):
        # A caught rim is drawn into the closed jaw over PULL_FRAMES frames.
        a = min(max(f - closed_frame, 0) / PULL_FRAMES, 1.0)
        offsets = np.concatenate([rim_offsets, held_from + a * (held_to - held_from)])
        accel = cloth.external_acceleration()    # drag changes slowly within a frame
        for k in range(substeps):
            t = (f + (k + 1) / substeps) / FPS
            gripper = gripper + program.velocity(t) * dt
            cloth.step(dt, offsets + gripper, accel)
        max_stretch = max(max_stretch, float(cloth.strain("stretch").max()))
        if grasp_frame <= f <= closed_frame:
            rel = cloth.x[lower] - (gripper + JAW_OFFSET)
            dist = np.sqrt(rel[:, 1] ** 2 + rel[:, 2] ** 2)     # to the jaw line (along x)
            window.append(float(dist.mean()))
            if first is None:
                first = (rel.mean(axis=0), float(np.linalg.norm(cloth.v[lower], axis=1).mean()))
        if f == closed_frame:
            # Caught iff the rim stayed inside the jaw's reach the whole time it closed: a
            # rim that is there but too fast leaves the jaw before it shuts.
            rim_distance = max(window)
            success = rim_distance <= p.reach
            grasped = 0
            if success:
                held = lower[dist <= 1.5 * p.reach]
                grasped = int(len(held))
                held_from = cloth.x[held] - gripper
                # The shut jaw draws the caught rim a little towards its line.
                held_to = held_from.copy()
                held_to[:, 1:] = JAW_OFFSET[1:] + 0.8 * (held_from[:, 1:] - JAW_OFFSET[1:])
                cloth.pin(held)     # sorted indices: the held ones come after the upper rim
            assert first is not None
            outcome = DynamicOutcome(
                success=bool(success), rim_distance=rim_distance, reach=p.reach,
                grasp_frame=grasp_frame, closed_frame=closed_frame,
                rim_distance_at_grasp=window[0],
                rim_offset_y=float(first[0][1]), rim_offset_z=float(first[0][2]),
                rim_speed=first[1], max_stretch=max_stretch, grasped_particles=grasped,
            )
        if f < n_frames:
            positions[f] = cloth.x
            grip_track[f] = gripper
    assert outcome is not None
    return PhysicsResult(positions, grip_track, dataclasses.replace(outcome, max_stretch=max_stretch),
                         nx, ny)


# -- rendering -------------------------------------------------------------------------------

def camera_of(p: DynamicParams) -> Camera:
    """The frontal high-speed camera, slightly jittered per sequence."""
    return Camera(position=np.array([p.cam_x, p.cam_dist, p.cam_z]),
                  target=np.array([0.0, 0.0, -0.04]), focal=p.focal, size=SIZE, roll=p.cam_roll)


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
