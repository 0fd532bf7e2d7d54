"""The surrogate reproduces Table 1 step by step (eq. 5-7 as NOTES.md fixes them)."""

import json
import math

import numpy as np
import pytest

from koi.services.sim.fish import SurrogateFish
from koi.services.angles import wrap_angle
from koi.services.sim.surrogate import ModelError, SurrogateModel, speed, step, step_increments

# Table 1 as printed in the paper: m = 1..7 -> index 0..6, [t_a = 0, t_a = 1]
TABLE1_D = [[0.14, 0.13], [0.15, 0.16], [0.15, 0.15], [0.15, 0.17], [0.15, 0.16], [0.14, 0.16], [0.16, 0.16]]
TABLE1_A = [[-0.26, -0.41], [-0.10, -0.24], [-0.06, -0.15], [0.01, -0.04], [0.11, 0.11], [0.20, 0.13], [0.24, 0.38]]
TABLE1_X = [-0.26, -0.18, -0.09, 0.0, 0.18, 0.26, 0.35]


def test_shipped_default_is_table_1():
    m = SurrogateModel.default()
    np.testing.assert_array_equal(m.D, TABLE1_D)
    np.testing.assert_array_equal(m.A, TABLE1_A)
    np.testing.assert_array_equal(m.X, TABLE1_X)
    assert (m.h, m.V_max, m.ramp_base) == (0.5, 0.3, 1.15)


@pytest.mark.parametrize("m", range(7))
def test_every_step_follows_table_1(m):
    """From any pose, step k under action m moves an arc of (1 - 1.15^-(k+1)) D[m][k mod 2] and
    turns A[m][k mod 2]; the chord between the poses is that arc's chord."""
    model = SurrogateModel.default()
    fish = SurrogateFish(model)
    fish.reset(0, 1.0, 0.5, 0.3)
    for k in range(12):
        x0, y0, yaw0 = fish.x, fish.y, fish.yaw
        fish.step(m)
        ta = k % 2
        arc = (1 - 1.15 ** -(k + 1)) * TABLE1_D[m][ta]
        turn = TABLE1_A[m][ta]
        assert wrap_angle(np.float64(fish.yaw - yaw0 - turn)) == pytest.approx(0.0, abs=1e-12)
        chord = math.hypot(fish.x - x0, fish.y - y0)
        expected_chord = arc * math.sin(turn / 2) / (turn / 2) if turn else arc
        assert chord == pytest.approx(expected_chord, rel=1e-12)
        # the chord points along the mean heading of the arc
        assert math.atan2(fish.y - y0, fish.x - x0) == pytest.approx(float(wrap_angle(np.float64(yaw0 + turn / 2))), abs=1e-12)


def test_speed_ramp_is_eq_5():
    """v(k) = (1 - 1.15^-k) 0.3 m/s, as numbers worked out by hand (not the code's expression)."""
    expected = [0.0, 0.0391304348, 0.0731568998, 0.1027451303, 0.1284740264, 0.1508469795]
    np.testing.assert_allclose(speed(np.arange(6), 0.3, 1.15), expected, atol=1e-9)
    assert speed(np.array([50]), 0.3, 1.15)[0] == pytest.approx(0.29972, abs=1e-5)  # 1.15^50 = 1083.7: near V_max


def test_fish_moves_in_its_first_step():
    s, _ = step_increments(np.array([0]), np.array([3]), SurrogateModel.default().D, SurrogateModel.default().A, 1.15)
    assert s[0] == pytest.approx((1 - 1 / 1.15) * 0.15)


def test_batched_step_on_torch_equals_numpy():
    torch = pytest.importorskip("torch")
    model = SurrogateModel.default()
    rng = np.random.default_rng(3)
    x, y, yaw = rng.uniform(0, 3, 50), rng.uniform(0, 2, 50), rng.uniform(-3, 3, 50)
    k, m = rng.integers(0, 100, 50), rng.integers(0, 7, 50)
    a = step(x, y, yaw, k, m, model.D, model.A, model.ramp_base)
    t = step(*(torch.tensor(v) for v in (x, y, yaw, k, m, model.D, model.A)), model.ramp_base)
    for u, v in zip(a, t):
        np.testing.assert_allclose(v.numpy(), u, rtol=0, atol=1e-12)


def test_round_trip_through_json(tmp_path):
    m = SurrogateModel.default()
    f = tmp_path / "s.json"
    f.write_text(json.dumps(m.to_dict()))
    assert SurrogateModel.load(f).to_dict() == m.to_dict()


@pytest.mark.parametrize("mutate,words", [
    (lambda b: b.pop("ramp_base"), "ramp_base must be a positive number"),
    (lambda b: b.update(schema=9), "schema must be 1"),
    (lambda b: b["actions"].pop(), "list of 7"),
    (lambda b: b["actions"][2].update(D=[0.1]), r"actions\[2\]\.D"),
    (lambda b: b["actions"][2].update(m=1), r"actions\[2\]\.m must be a distinct"),
    (lambda b: b["actions"][0].update(D=[-0.1, 0.1]), "must be >= 0"),
])
def test_bad_model_files_name_the_problem(tmp_path, mutate, words):
    body = SurrogateModel.default().to_dict()
    mutate(body)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(body))
    with pytest.raises(ModelError, match=words):
        SurrogateModel.load(f)


def test_unreadable_and_non_json_files(tmp_path):
    with pytest.raises(ModelError, match="cannot read"):
        SurrogateModel.load(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{nope")
    with pytest.raises(ModelError, match="not JSON"):
        SurrogateModel.load(tmp_path / "x.json")


def test_the_ramp_factor_is_eq_5s_power_in_every_namespace():
    """1 - b^-(k+1), computed through exp: to 1e-15 in float64 (numpy, torch, one int), to 2 float32
    ulps of 1 in float32, for the steps of a run and far past them."""
    import math

    import torch

    from koi.services.sim.surrogate import ramp_factor

    k = np.arange(0, 400)
    for b in (1.15, 1.02, 3.0):
        want = 1.0 - b ** (-(k + 1.0))
        np.testing.assert_allclose(ramp_factor(k, b, np.float64), want, rtol=0, atol=1e-15)
        np.testing.assert_allclose(ramp_factor(torch.as_tensor(k), b, torch.float64).numpy(), want, rtol=0, atol=1e-15)
        assert all(abs(ramp_factor(int(j), b, float) - want[j]) <= 1e-15 for j in (0, 1, 7, 99))
        f32 = ramp_factor(torch.as_tensor(k), b, torch.float32).numpy().astype(np.float64)
        np.testing.assert_allclose(f32, want, rtol=0, atol=2 * float(np.finfo(np.float32).eps))
    assert math.isclose(float(speed(np.array([1]), 0.3, 1.15)[0]), 0.3 * (1 - 1 / 1.15), rel_tol=1e-15)
