"""koi mismatch --engine physics: runs replayed on the physics fish, corrected.json a fish model."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from koi.services.mismatch.main import main
from koi.services.mismatch.physics_map import to_physics
from koi.services.mismatch.sessions import SessionSpec, generate
from koi.services.sim.experiment import physics_runs
from koi.services.sim.fishmodel import Battery, Current, FishModel
from koi.services.sim.surrogate import SurrogateModel

FISH = FishModel.default()
X = SurrogateModel.default().X
# recorded runs as the mapping reads them (their k and m): a weaving run, a straight one, a hard turn
RUNS = [SimpleNamespace(k=np.arange(16), m=np.array(seq)) for seq in
        ([0, 6] * 8, [3] * 16, [1] * 16)]


def test_vocabulary_maps_to_the_fish_models_knobs():
    found = {"current": {"vx": 0.02, "vy": -0.01}, "actuation_delay": {"lag_s": 0.12},
             "battery_fade": {"fraction_lost": 0.2, "t0": 0.0, "t1": 300.0}, "wall_effect": {"band_m": 0.3, "slowdown": 0.3,
                                                                                             "push_speed": 0.0},
             "yaw_inertia": {"carry": 0.3}}
    fm, missing = to_physics(FISH, X, found, 0.5, RUNS)
    e = fm.effects
    assert e.current.kind == "uniform" and e.current.velocity == (0.02, -0.01)
    assert e.delay == 0.12 and e.battery.over_s == 300.0 and e.walls is not None
    # the beat's amplitude drop that costs the fish 20 % of its distance over the runs' actions
    assert 0.3 < e.battery.amplitude_drop < 0.8
    faded = FISH.with_effects(battery=Battery(amplitude_drop=e.battery.amplitude_drop, frequency_drop=0.0, over_s=1e-9))
    assert 1 - distance(faded) / distance(FISH) == pytest.approx(0.2, abs=0.01)
    assert missing == ["yaw_inertia"]
    # a pump along the bottom wall going +x is the counter-clockwise cell
    fm, _ = to_physics(FISH, X, {"pump_current": {"peak_speed": 0.04, "direction": 0.0, "region": [0, 3, 0, 0.5],
                                                 "falloff_m": 0.15, "shape": "cell"}}, 0.5, RUNS)
    assert fm.effects.current.kind == "pump" and fm.effects.current.sense == 1.0


def distance(model: FishModel) -> float:
    """The distance (m) the fish swims over RUNS' actions from rest, summed over the steps' arcs."""
    poses = physics_runs(model, X, np.stack([r.m for r in RUNS]))
    turn = np.diff(np.unwrap(poses[..., 2], axis=1), axis=1)
    chord = np.hypot(np.diff(poses[..., 0], axis=1), np.diff(poses[..., 1], axis=1))
    return float((chord / np.sinc(turn / 2.0 / np.pi)).sum())


def test_speed_factor_becomes_added_drag_that_slows_the_fish_by_it():
    from koi.services.mismatch.physics_map import _straight

    fm, _ = to_physics(FISH, X, {"table_misfit": {"speed_factor": 0.85, "actions": []}}, 0.5, RUNS)
    assert fm.effects.added_drag > 0
    assert _straight(fm, X)[0] / _straight(FISH, X)[0] == pytest.approx(0.85, abs=0.03)


def test_physics_session_with_a_current(tmp_path):
    f = tmp_path / "p.mcap"
    generate(SessionSpec(runs=8, seed=2, engine="physics",
                         fish_model=FISH.with_effects(current=Current(kind="uniform", velocity=(0.0, 0.04)))), f)
    out = tmp_path / "out"
    assert main([str(f), "--engine", "physics", "--out", str(out), "--no-report"]) == 0
    doc = json.loads((out / "mismatch.json").read_text())
    assert doc["simulator"]["engine"] == "physics" and "effect-free physics fish" in doc["simulator"]["table_source"]
    names = [e["name"] for e in doc["effects"]]
    assert "current" in names
    fm = FishModel.load(doc["corrected_model"])  # a fish-model file, loadable by koi sim --fish-model
    assert fm.effects.current is not None and fm.effects.current.velocity[1] > 0.01
    assert doc["fit"]["one_step"]["after"]["position_m"]["median"] < doc["fit"]["one_step"]["before"]["position_m"]["median"]


def test_physics_runs_every_substep_holds_the_step_boundaries():
    acts = np.stack([r.m for r in RUNS])[:, :4]
    every = physics_runs(FISH, X, acts, every_substep=True)
    S = int(round(FISH.cpg.h / FISH.dt))
    assert every.shape == (3, 4 * S + 1, 3)
    np.testing.assert_allclose(every[:, ::S], physics_runs(FISH, X, acts), atol=1e-12)


def test_the_replay_is_read_as_the_recording_is(tmp_path):
    """On a noise-free effect-free session the replay, seen at the recorded frames and fitted as
    they are, predicts the measured poses through every step: the head's yaw with the beat and the
    turn's bend within a step are the replay's too (read off its step boundaries and drawn as arcs,
    the heading missed by 60-90 mrad mid-step and 5-17 mrad per action at the steps' ends)."""
    from koi.services.mismatch.data import load, steps_of
    from koi.services.mismatch.main import clean_fish
    from koi.services.mismatch.model import Fitter
    from koi.services.mismatch.reference import reference_steps
    from koi.services.sim.camera import CameraSpec

    f = tmp_path / "clean.mcap"
    generate(SessionSpec(runs=4, seed=5, engine="physics", fish_model=FISH, filter_lag=0.0,
                         camera=CameraSpec(pos_sigma=0.0, yaw_sigma=0.0, latency=0.04, drop=0.0)), f)
    runs, _, _ = load([f])
    table = SurrogateModel.default()
    steps = reference_steps(steps_of(runs, table.h), table, clean_fish(FISH))
    x, y, yaw = Fitter(table, steps, 100.0).predict({})
    ok = steps.ok
    assert ok.mean() > 0.9
    pos = np.hypot(steps.X - x, steps.Y - y)[ok]
    hd = np.abs(steps.YAW - yaw)[ok]
    # what is left is the recording's own rounding of a frame to the fish's 10 ms substeps
    assert np.sqrt(np.mean(pos ** 2)) < 0.002 and np.sqrt(np.mean(hd ** 2)) < 0.008
    assert np.abs(hd).max() < 0.03


def test_a_late_command_on_the_physics_fish_is_a_delay_not_yaw_inertia(tmp_path):
    """The confusable pair on the physics fish: its command reaching the CPG 0.15 s late is named
    actuation_delay (the replay's own at that lag), not a turn carried across steps."""
    f = tmp_path / "delay.mcap"
    generate(SessionSpec(runs=8, seed=4, engine="physics", fish_model=FISH.with_effects(delay=0.15)), f)
    out = tmp_path / "out"
    assert main([str(f), "--engine", "physics", "--out", str(out), "--no-report"]) == 0
    doc = json.loads((out / "mismatch.json").read_text())
    names = [e["name"] for e in doc["effects"]]
    assert names[:1] == ["actuation_delay"] and "yaw_inertia" not in names
    assert doc["effects"][0]["params"]["lag_s"] == pytest.approx(0.15, abs=0.07)
    assert FishModel.load(doc["corrected_model"]).effects.delay == pytest.approx(0.15, abs=0.07)


def test_a_joint_bias_is_a_turn_and_a_slip_not_a_pump(tmp_path):
    """A joint bias on the physics fish turns every step and bends the body, so the head points off
    the track (its chord about 0.04 rad clockwise of the unbiased fish's for a 0.03 rad bias): named
    actuator_bias with that slip, and the slip is not left for a circulation cell to absorb."""
    f = tmp_path / "bias.mcap"
    generate(SessionSpec(runs=8, seed=6, engine="physics", fish_model=FISH.with_effects(joint_bias=(0.03,) * 3)), f)
    out = tmp_path / "out"
    assert main([str(f), "--engine", "physics", "--out", str(out), "--no-report"]) == 0
    doc = json.loads((out / "mismatch.json").read_text())
    names = [e["name"] for e in doc["effects"]]
    assert names[:1] == ["actuator_bias"] and "pump_current" not in names and "current" not in names
    p = doc["effects"][0]["params"]
    assert p["rad_per_step"] > 0.015 and -0.07 < p["slip_rad"] < -0.02
    assert FishModel.load(doc["corrected_model"]).effects.joint_bias[0] == pytest.approx(0.03, rel=0.4)


def test_a_physics_fish_with_walls_is_released_with_its_body_in_the_water():
    """A run that would start with part of the body in a wall (the contact springs would throw the
    fish out: 0.6 m in the first step) starts moved straight off that wall; elsewhere, and without
    walls, the start is kept."""
    from koi.services.mismatch.sessions import RELEASE_CLEARANCE, released
    from koi.services.sim.fishmodel import Walls
    from koi.services.sim.physics import PhysicsFish

    walled = FISH.with_effects(walls=Walls())
    spec = SessionSpec(engine="physics", fish_model=walled)
    for start in ((0.06, 1.69, -0.34), (0.1, 0.1, 3.0), (2.95, 1.0, 0.0), (1.5, 1.95, 1.2)):
        moved = released(start, spec)
        assert moved[2] == start[2]
        body = PhysicsFish(1, walled)
        body.reset(*moved)
        pts = np.asarray(body.points())[0]
        lo = Walls().half_width + RELEASE_CLEARANCE
        assert (pts >= lo - 1e-9).all() and (pts <= np.array(walled.effects.tank) - lo + 1e-9).all()
        assert moved != start
    assert released((1.5, 1.0, 0.3), spec) == (1.5, 1.0, 0.3)
    assert released((0.06, 1.69, -0.34), SessionSpec(engine="physics", fish_model=FISH)) == (0.06, 1.69, -0.34)
    assert released((0.06, 1.69, -0.34), SessionSpec()) == (0.06, 1.69, -0.34)
