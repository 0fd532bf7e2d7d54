"""The camera model's statistics, the fish-model file, and the physics engine's single-fish adapter."""

import json

import numpy as np
import pytest

from koi.services.sim.camera import Camera, CameraSpec
from koi.services.sim.engines import PhysicsSingleFish, make_fish
from koi.services.sim.fishmodel import FishModel, FishModelError
from koi.services.sim.surrogate import SurrogateModel


def test_camera_noise_has_the_stated_spread_and_no_bias():
    cam = Camera(CameraSpec(pos_sigma=0.003, yaw_sigma=0.02), seed=1)
    n = 20000
    x, y, yaw = cam.observe(np.full(n, 1.0), np.full(n, 0.5), np.full(n, 3.1))
    for err, sigma in ((x - 1.0, 0.003), (y - 0.5, 0.003)):
        assert abs(np.mean(err)) < 4 * sigma / np.sqrt(n)
        assert abs(np.std(err) / sigma - 1) < 0.03
    dyaw = np.angle(np.exp(1j * (yaw - 3.1)))  # across the +-pi wrap
    assert np.all(np.abs(yaw) <= np.pi)
    assert abs(np.std(dyaw) / 0.02 - 1) < 0.03
    assert abs(np.corrcoef(x, y)[0, 1]) < 0.03  # independent axes


def test_camera_drops_frames_at_the_stated_rate():
    cam = Camera(CameraSpec(drop=0.1), seed=2)
    drops = np.array([cam.dropped() for _ in range(20000)])
    assert abs(drops.mean() - 0.1) < 0.01
    assert not any(Camera(CameraSpec(), seed=2).dropped() for _ in range(100))


def test_camera_spec_checks_its_values():
    assert CameraSpec(drop=1.0).check() and CameraSpec(pos_sigma=-1).check() and not CameraSpec().check()


def test_fish_model_file_round_trip_and_errors(tmp_path):
    model = FishModel.default()
    path = tmp_path / "fish.json"
    path.write_text(json.dumps(model.to_dict()))
    again = FishModel.load(path)
    assert again.body == model.body and again.servo == model.servo and again.effects == model.effects
    on = dict(model.to_dict(), effects={"delay": 0.1, "current": {"kind": "pump", "speed": 0.05},
                                        "walls": {}, "battery": {"over_s": 600}})
    path.write_text(json.dumps(on))
    loaded = FishModel.load(path)
    assert sorted(loaded.effects.on()) == ["battery", "current", "delay", "walls"]
    assert loaded.effects.battery.over_s == 600 and loaded.effects.walls.half_width == 0.025
    for bad, words in ((dict(on, effects={"curent": {}}), "unknown key(s) curent"),
                       (dict(on, body={"length": [0.1, 0.2]}), "body.length must have 4 entries"),
                       (dict(on, effects={"delay": 0.7}), "effects.delay must be in"),
                       (dict(on, effects={"current": {"kind": "river"}}), "'uniform' or 'pump'"),
                       (dict(on, dt=0.003), "dt 0.003 s must divide"),
                       (dict(on, schema=9), "schema must be 1")):
        path.write_text(json.dumps(bad))
        with pytest.raises(FishModelError, match=words.replace("(", r"\(").replace(")", r"\)")):
            FishModel.load(path)
    path.write_text("{not json")
    with pytest.raises(FishModelError, match="not JSON"):
        FishModel.load(path)
    with pytest.raises(FishModelError, match="cannot read"):
        FishModel.load(tmp_path / "missing.json")


def test_physics_single_fish_replans_a_step_from_its_start():
    """A late action re-plans the step from its start state: the result equals a fish that got
    the action in time (as the surrogate engine does)."""
    table = SurrogateModel.default()
    a = make_fish("physics", table)
    b = make_fish("physics", table)
    assert isinstance(a, PhysicsSingleFish)
    for f in (a, b):
        f.reset(0, 1.0, 1.0, 0.3)
        f.step(6)
    a.pose_along(3, 0.2)
    a.pose_along(3, 0.4)  # frames under the action in force
    a.step(0)  # then action 0 arrives late
    b.step(0)
    assert (a.x, a.y, a.yaw, a.k) == pytest.approx((b.x, b.y, b.yaw, b.k), abs=1e-12)
    assert a.k == 2 and a.t == 1.0


def test_physics_single_fish_battery_reads_the_session_clock_it_is_given():
    """The session generator and the sim service set t_session at each reset (the time between runs
    counts): a fish set late in the session swims with the faded battery from its first step, and a
    step re-planned from its start keeps that clock."""
    from koi.services.sim.fishmodel import Battery

    table = SurrogateModel.default()
    model = FishModel.default().with_effects(battery=Battery(amplitude_drop=0.3, frequency_drop=0.0, over_s=100.0))
    early, late = make_fish("physics", table, model), make_fish("physics", table, model)
    for f, t in ((early, 0.0), (late, 100.0)):
        f.reset(0, 0.0, 0.0, 0.0)
        f.t_session = t
        assert f.t_session == t
        for _ in range(8):
            f.pose_along(3, 0.5)  # a frame mid-step, then the step from its start
            f.step(3)
    assert late.t_session == pytest.approx(104.0)
    assert late.x < 0.9 * early.x  # the faded fish swam at least 10 % less far
