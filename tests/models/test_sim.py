"""The cloth simulators: physics, determinism, the written datasets, physics-decided labels.

Kept fast: small cloth grids and few frames wherever the property allows it.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from flexstate.errors import ConfigError, DatasetError
from flexstate.io.data import find_dataset, read_frames, source_fps, write_video
from flexstate.sim import parse_per_class, simulate_dataset
from flexstate.sim.cloth import Cloth, ClothMaterial
from flexstate.sim.dynamic import (
    PULL_FRAMES,
    TIMEOUT_FRAMES,
    DynamicParams,
    GripperProgram,
    simulate_physics,
    simulate_sequence,
)
from flexstate.sim.static import COURSE_MODES, SHAPE_MODES, StaticParams, fold_program, make_shirt
from flexstate.sim.static import simulate_sequence as static_sequence

SMALL = dict(nx=9, ny=11)
# The whip that folds the cloth needs the default grid (15 x 19): on a coarse one the lower rim
# of version 3's swing (no wind-up dip) does not reach the jaw.
FOLD: dict = {}


def _hanging(nx: int = 9, ny: int = 11, **material) -> Cloth:
    c = Cloth.hanging(nx=nx, ny=ny, width=0.3, height=0.36, material=ClothMaterial(**material))
    c.pin(np.arange(nx))
    c.add_tethers()
    return c


# -- the cloth model -------------------------------------------------------------------------

def test_passive_cloth_loses_energy_and_settles():
    # Released at 0.5 rad from the vertical without air drag, the cloth swings as a
    # pendulum: PBD may only lose energy, never gain it, and damping brings it to rest.
    c = _hanging(drag_normal=0.0, drag_tangent=0.0, damping=5.0)
    g = c.grid()
    depth = -g[:, :, 2].copy()
    g[:, :, 1] = depth * np.sin(0.5)
    g[:, :, 2] = -depth * np.cos(0.5)
    e0 = c.kinetic_energy() + c.potential_energy()
    dt = 1.0 / 4000
    energies = []
    for _frame in range(900):
        for _ in range(4):
            c.step(dt)
        energies.append(c.kinetic_energy() + c.potential_energy())
    energies = np.array(energies)
    assert np.all(np.isfinite(c.x))
    assert energies.max() <= e0 + 1e-6, "the integrator created energy"
    assert c.kinetic_energy() < 0.03 * (e0 - energies.min())
    # At rest it hangs straight down below the rim, stretched by at most the tether slack.
    assert np.abs(c.grid()[:, :, 1]).max() < 0.02
    assert np.abs(c.strain("stretch")).max() < 0.011


def test_stretch_constraints_hold_through_the_swing():
    p = DynamicParams()
    res = simulate_physics(p, 60, **SMALL)
    assert 0.0 < res.outcome.max_stretch < 0.05
    assert np.all(np.isfinite(res.positions))


def test_driven_cloth_energy_stays_bounded():
    # Whatever the swing does, no particle may end up much faster than the gripper can make
    # it (a whip can at most double the driving speed or so); a blow-up would be far beyond.
    p = DynamicParams(lift=3.9, drop=3.0, speed=1.12)
    res = simulate_physics(p, 384, **SMALL)
    v = np.diff(res.positions, axis=0) * 1000.0
    v_grip = np.linalg.norm(np.diff(res.gripper, axis=0) * 1000.0, axis=1).max()
    assert np.linalg.norm(v, axis=2).max() < 4.0 * v_grip


def test_pinned_rim_follows_the_gripper():
    p = DynamicParams(start_x=0.02, start_z=-0.01)
    res = simulate_physics(p, 384, **SMALL)
    nx = res.nx
    rim = res.positions[:, :nx].astype(np.float64)
    offsets = rim - res.gripper[:, None, :]
    # The held rim keeps its place on the gripper (float32 storage: ~1e-7 m).
    assert np.abs(offsets - offsets[0]).max() < 1e-5
    assert np.ptp(res.gripper[:, 2]) > 0.1, "the gripper did not swing"
    # ...and the cloth below stays attached: row 1 within a rest length (plus slack) of row 0.
    row1 = res.positions[:, nx:2 * nx].astype(np.float64)
    rest = p.height / (res.ny - 1)
    assert np.linalg.norm(row1 - rim, axis=2).max() < 1.02 * rest


def test_gripper_program_reaches_rest_at_the_grasp():
    prog = GripperProgram.of(DynamicParams(speed=1.1))
    ts = np.arange(0.0, prog.t_grasp + 0.02, 1e-4)
    v = np.array([prog.velocity(t) for t in ts])
    assert np.abs(v[ts >= prog.t_grasp]).max() == 0.0
    assert v[:, 2].max() == pytest.approx(3.4 * 1.1, rel=0.01)


# -- the label is decided by the physics -----------------------------------------------------

def _arriving_swing(seed: int) -> DynamicParams:
    """A sampled swing whose lower rim reaches the jaw (most do)."""
    for k in range(20):
        p = DynamicParams.sample(np.random.default_rng([seed, k]))
        if simulate_physics(p, 10, **FOLD).outcome.arrived:
            return p
    raise AssertionError("no arriving swing in 20 draws")


def test_outcome_is_the_arrival_speed_against_what_the_jaw_holds():
    p = _arriving_swing(5)
    base = simulate_physics(p, 50, **FOLD).outcome
    v = base.rim_speed
    # The jaw was triggered by the rim: it is within reach of the jaw line.
    assert base.arrived and base.rim_distance <= p.reach
    assert base.grasp_frame <= base.rest_frame + TIMEOUT_FRAMES
    slow = simulate_physics(dataclasses.replace(p, hold_speed=v + 0.2), 50, **FOLD).outcome
    fast = simulate_physics(dataclasses.replace(p, hold_speed=v - 0.2), 50, **FOLD).outcome
    # Same motion, same arrival; only what the jaw can hold moves the label.
    assert slow.rim_speed == fast.rim_speed == v and slow.grasp_frame == fast.grasp_frame
    assert slow.success and not fast.success
    assert slow.grasped_particles > 0 and fast.grasped_particles == 0


def test_the_recording_is_locked_to_the_program_and_runs_past_the_grasp():
    # Version 3: the motion starts at a time fixed by the robot's program (and its speed),
    # the rim arrives near frame 216 of 384, and the camera keeps recording the consequence.
    for k in range(3):
        p = DynamicParams.sample(np.random.default_rng([6, k]))
        assert p.grasp_at == 216
        res = simulate_physics(p, 384, **SMALL)
        o = res.outcome
        assert len(res.positions) == len(res.gripper) == 384
        assert 180 <= o.grasp_index <= 270
        # The jaw has shut and the pull is over well before the end.
        assert o.end_frame - o.first_frame < 384 - 20 and o.pull_frame > o.closed_frame
        # The recording starts before (or within a few ms of) the motion, the cloth hanging.
        assert p.start_ms > -6.0
        assert np.abs(res.gripper[1] - res.gripper[0]).max() < 1e-4
    # Where the motion starts depends on the robot's speed setting, never on the cloth.
    a = DynamicParams.sample(np.random.default_rng([6, 0]))
    b = dataclasses.replace(a, hold_speed=0.1, drag=0.9, mass=0.02)
    assert simulate_physics(b, 5, **SMALL).outcome.first_frame == simulate_physics(a, 5, **SMALL).outcome.first_frame
    # The same physics recorded from the simulation's start agrees frame by frame.
    full = simulate_physics(p, o.first_frame + 384, window="start", **SMALL)
    np.testing.assert_array_equal(full.positions[o.first_frame:], res.positions)


def test_no_swing_no_fold():
    p = DynamicParams(lift=0.0, drop=0.0, back=0.0)
    out = simulate_physics(p, 10, **SMALL).outcome
    assert not out.success and not out.arrived
    assert out.grasp_frame == out.rest_frame + TIMEOUT_FRAMES    # the jaw closed on nothing
    assert out.rim_offset_z < -0.3          # the lower rim still hangs a cloth length below


def test_a_successful_grasp_holds_the_rim():
    # Raise what the jaw holds until this swing is caught, then check that the caught rim
    # moves with the gripper afterwards while the same swing with a weak jaw leaves it free.
    p = _arriving_swing(11)
    out = simulate_physics(p, 10, **FOLD).outcome
    # Record from the start, past the grasp, so there are frames after the caught rim settles.
    n = out.closed_frame + PULL_FRAMES + 25
    caught = simulate_physics(dataclasses.replace(p, hold_speed=out.rim_speed + 0.5), n,
                              window="start", **FOLD)
    missed = simulate_physics(dataclasses.replace(p, hold_speed=out.rim_speed - 0.5), n,
                              window="start", **FOLD)
    assert caught.outcome.success and not missed.outcome.success
    held = caught.outcome.closed_frame + PULL_FRAMES
    assert len(caught.positions) == n > held + 20
    nx, ny = caught.nx, caught.ny

    def rim_motion(res):
        lower = res.positions[held:, (ny - 1) * nx:].astype(np.float64)
        rel = lower - res.gripper[held:, None, :]
        return np.abs(rel - rel[0]).max(axis=(0, 2))     # per rim particle

    assert rim_motion(caught).min() < 1e-5              # held particles do not move on the gripper
    assert rim_motion(missed).min() > 1e-3              # a free rim keeps moving


def test_after_the_grasp_a_held_rim_follows_the_hand_and_a_missed_one_flies_on():
    # The same swing, caught (a strong jaw) or not (a weak one), in the default recording:
    # the hand does exactly the same in both (the pull is the program's, not the outcome's);
    # the held rim stays at the hand while it pulls down and rests, the free one moves on.
    p = _arriving_swing(11)
    out = simulate_physics(p, 10, **FOLD).outcome
    caught = simulate_physics(dataclasses.replace(p, hold_speed=out.rim_speed + 0.5), 384, **FOLD)
    missed = simulate_physics(dataclasses.replace(p, hold_speed=out.rim_speed - 0.5), 384, **FOLD)
    assert caught.outcome.success and not missed.outcome.success
    np.testing.assert_array_equal(caught.gripper, missed.gripper)
    o = caught.outcome
    held = o.closed_frame + PULL_FRAMES - o.first_frame        # recording frame: the rim is held
    assert held < 280                                            # ...with 100 ms of recording left
    nx, ny = caught.nx, caught.ny
    # The hand pulls down by ``pull`` after the grasp (plus what is left of the swing), then rests.
    drop = caught.gripper[o.pull_frame - o.first_frame - 1, 2] - caught.gripper[-1, 2]
    assert p.pull - 0.002 < drop < p.pull + 0.03
    assert np.abs(caught.gripper[-1] - caught.gripper[-2]).max() < 1e-9

    def rim_from_hand(res):
        """Mean lower rim minus the hand, per recorded frame from ``held`` on."""
        lower = res.positions[held:, (ny - 1) * nx:].astype(np.float64).mean(axis=1)
        return lower - res.gripper[held:]

    c, m = rim_from_hand(caught), rim_from_hand(missed)
    # Held: the rim's mean moves with the hand (its free particles sway by a few mm at most).
    assert np.linalg.norm(c - c[0], axis=1).max() < 0.015
    # Missed: within 50 ms it is centimetres away from where the hand has it, and stays away.
    assert np.linalg.norm(m[50] - m[0]) > 0.03
    assert np.linalg.norm(m[-1] - m[0]) > 0.05
    # In absolute terms the held rim went down with the hand; the free one did not follow it.
    assert caught.positions[-1, (ny - 1) * nx:, 2].mean() < missed.positions[-1, (ny - 1) * nx:, 2].mean() - 0.03


# -- rendering and determinism ---------------------------------------------------------------

def test_dynamic_sequence_is_deterministic_and_looks_like_a_camera_image():
    p = DynamicParams.sample(np.random.default_rng([2, 0]))
    a, out_a = simulate_sequence(p, np.random.default_rng(9), n_frames=12, **SMALL)
    b, out_b = simulate_sequence(p, np.random.default_rng(9), n_frames=12, **SMALL)
    c, _ = simulate_sequence(p, np.random.default_rng(10), n_frames=12, **SMALL)
    assert a.shape == (12, 256, 256) and a.dtype == np.uint8
    assert np.array_equal(a, b) and out_a == out_b
    assert not np.array_equal(a, c)                     # the sensor noise differs
    # Not a flat image: a textured lab, dimmer than the lit cloth that covers ~10 % of it.
    assert a[0].std() > 15 and np.median(a[0]) < 110 and np.percentile(a[0], 96) > 130


def test_static_sequence_is_deterministic_and_bad_folds_deviate():
    good = StaticParams.sample(np.random.default_rng([4, 0]), "good_fold")
    bad = StaticParams.sample(np.random.default_rng([4, 0]), "bad_fold")
    assert good.modes == () and len(bad.modes) >= 1
    # The nuisance is drawn the same way for both labels: same pose, size, table.
    assert (good.pose_angle, good.body_width, good.table_seed) == (bad.pose_angle, bad.body_width, bad.table_seed)
    short = StaticParams.from_dict({**good.to_dict(), "n_frames": 30})
    f1, _ = static_sequence(short, np.random.default_rng(1))
    f2, _ = static_sequence(short, np.random.default_rng(1))
    f3, _ = static_sequence(short, np.random.default_rng(2))
    assert f1.shape == (30, 256, 256) and np.array_equal(f1, f2) and not np.array_equal(f1, f3)


def test_every_bad_fold_goes_wrong_in_its_course():
    # A bad fold always has one course deviation (the paper's model reads the course);
    # a shape deviation comes on top only sometimes, and each kind shows up.
    bad = [StaticParams.sample(np.random.default_rng([8, k]), "bad_fold") for k in range(60)]
    course = [set(b.modes) & set(COURSE_MODES) for b in bad]
    assert all(len(c) == 1 for c in course)
    assert set().union(*course) == set(COURSE_MODES)
    with_shape = [b for b in bad if set(b.modes) & set(SHAPE_MODES)]
    assert 0 < len(with_shape) < len(bad) / 2
    assert all(set(b.modes) <= set(COURSE_MODES) | set(SHAPE_MODES) for b in bad)


def test_correct_fold_ends_as_the_folded_rectangle():
    p = StaticParams.sample(np.random.default_rng([6, 1]), "good_fold")
    p = StaticParams.from_dict({**p.to_dict(), "pose_angle": 0.0, "pose_x": 0.0, "pose_y": 0.0})
    from flexstate.sim.static import FoldTimeline

    shirt = make_shirt(p)
    frames = list(FoldTimeline(p, shirt, fold_program(p)).frames())
    assert len(frames) == p.n_frames
    x = frames[-1][0]
    width = x[:, 0].max() - x[:, 0].min()
    length = x[:, 1].max() - x[:, 1].min()
    expect_w = p.body_width * (1.0 - p.side_inset[0] - p.side_inset[1])
    assert width == pytest.approx(expect_w, rel=0.12)
    assert length == pytest.approx(p.body_length * max(p.top_at, 1 - p.top_at), rel=0.12)
    # Rigid folds: the mesh edges inside each flap keep their length.
    tri = shirt.triangles
    e0 = np.linalg.norm(shirt.vertices[tri[:, 0]] - shirt.vertices[tri[:, 1]], axis=1)
    e1 = np.linalg.norm(x[tri[:, 0]] - x[tri[:, 1]], axis=1)
    assert np.median(np.abs(e1 - e0)) < 1e-9
    assert x[:, 2].min() >= -1e-9 and frames[-1][1] is None


# -- datasets on disk ------------------------------------------------------------------------

def test_dynamic_dataset_loads_through_the_core_loader(tmp_path):
    man = simulate_dataset("dynamic", tmp_path / "d", n=2, seed=3, n_frames=24)
    ds = find_dataset(tmp_path / "d", min_actions=1)
    assert ds.manifest == man and man["version"] == "3"
    assert len(ds.sequences) == 2
    by_path = {s["path"]: s for s in man["sequences"]}
    for ref in ds.sequences:
        entry = by_path[f"{ref.action}/{ref.path.name}"]
        frames = read_frames(ref.path)
        assert frames.shape == (24, 256, 256) and entry["frames"] == 24
        assert source_fps(ref.path) == pytest.approx(1000.0)
        # The label on disk is the physics' verdict, by the documented rule.
        out = entry["outcome"]
        caught = out["arrived"] and out["rim_speed"] <= out["hold_speed"]
        assert ref.action == ("success" if caught else "failure")
        # Lossless and deterministic: the file holds exactly the frames the simulator makes.
        p = DynamicParams.from_dict(entry["params"])
        again, _ = simulate_sequence(p, np.random.default_rng([3, entry["index"], 1]), n_frames=24)
        assert np.array_equal(frames, again)


def test_static_dataset_per_class_and_same_seed_same_files(tmp_path):
    a = simulate_dataset("static", tmp_path / "a", per_class={"good_fold": 1, "bad_fold": 1},
                         seed=2, n_frames=20, preview=True)
    b = simulate_dataset("static", tmp_path / "b", per_class={"good_fold": 1, "bad_fold": 1},
                         seed=2, n_frames=20)
    assert a["counts"] == {"good_fold": 1, "bad_fold": 1}
    assert [s["params"] for s in a["sequences"]] == [s["params"] for s in b["sequences"]]
    ds = find_dataset(tmp_path / "a")
    assert ds.actions == ("bad_fold", "good_fold") and ds.counts() == {"bad_fold": 1, "good_fold": 1}
    for ref in ds.sequences:
        fa = read_frames(ref.path)
        fb = read_frames(tmp_path / "b" / ref.action / ref.path.name)
        assert fa.shape == (20, 256, 256) and np.array_equal(fa, fb)
        assert source_fps(ref.path) == pytest.approx(30.0)
    assert (tmp_path / "a" / "preview.png").stat().st_size > 1000
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["generator"] == "flexstate.sim.static" and manifest["seed"] == 2
    bad = [s for s in manifest["sequences"] if s["label"] == "bad_fold"][0]
    assert bad["outcome"]["modes"] and bad["params"]["modes"] == bad["outcome"]["modes"]


def test_per_class_gives_up_after_max_tries(tmp_path):
    # A class the physics cannot produce in two tries: a clear error, not an endless loop.
    with pytest.raises(DatasetError, match="after 2 simulated sequences"):
        simulate_dataset("dynamic", tmp_path / "x", per_class={"success": 5}, n_frames=2, max_tries=2)


def test_bad_requests_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError):
        simulate_dataset("windy", tmp_path / "a", n=1)
    with pytest.raises(ConfigError):
        simulate_dataset("dynamic", tmp_path / "a")
    with pytest.raises(ConfigError):
        simulate_dataset("dynamic", tmp_path / "a", per_class={"succes": 1})
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not empty"):
        simulate_dataset("static", tmp_path / "full", n=1)
    assert parse_per_class("success=9, failure=18", ("success", "failure")) == {"success": 9, "failure": 18}
    for text in ("success", "success=x", "win=3", "success=-1", "success=0"):
        with pytest.raises(ConfigError):
            parse_per_class(text, ("success", "failure"))


def test_ffv1_round_trip_is_exact(tmp_path):
    frames = np.random.default_rng(0).integers(0, 256, (5, 64, 80), dtype=np.uint8)
    write_video(tmp_path / "v.avi", frames, 1000.0)
    assert np.array_equal(read_frames(tmp_path / "v.avi"), frames)
    with pytest.raises(DatasetError):
        write_video(tmp_path / "w.avi", frames.astype(np.float32), 30.0)


def test_cli_simulate(tmp_path, capsys):
    from flexstate_service.cli import main

    rc = main(["simulate", "static", "-n", "2", "-o", str(tmp_path / "s"), "--frames", "15", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "wrote 2 sequences" in out and "frames/s" in out
    assert find_dataset(tmp_path / "s").counts() == {"bad_fold": 1, "good_fold": 1}
    assert main(["simulate", "dynamic", "--per-class", "win=2", "-o", str(tmp_path / "t")]) == 2


# -- the oracle ------------------------------------------------------------------------------

def test_oracle_tells_a_course_label_from_a_last_frame_label():
    from flexstate.sim.oracle import RimTracks, oracle_scores

    rng = np.random.default_rng(0)
    n, T = 40, 200
    fast = np.arange(n) % 2 == 0
    t = np.arange(T)[None, :] - (T - 1)                 # ms before the last frame
    speed = np.where(fast, 3.0, 1.5)[:, None] + rng.normal(0, 0.1, (n, 1))
    # Every rim ends at the same place; only how fast it came differs (the course).
    z = speed * t / 1000.0 + rng.normal(0, 1e-3, (n, T))
    z[:, -1] = rng.normal(0, 1e-3, n)
    rim = np.stack([np.zeros((n, T)), np.zeros((n, T)), z], axis=2)
    course = oracle_scores(RimTracks(rim, fast, np.ones(n, bool)))
    assert course["course"] > 0.9 and course["last"] < 0.75
    # The same swings, but the rim's last position gives the label away.
    rim2 = rim.copy()
    rim2[:, -1, 1] = np.where(fast, 0.02, -0.02)
    given = oracle_scores(RimTracks(rim2, fast, np.ones(n, bool)))
    assert given["last"] > 0.9
