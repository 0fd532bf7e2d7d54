"""Each physical effect of the physics fish changes the motion in the expected direction, and the
walls keep the fish in the tank."""

import dataclasses

import numpy as np

from koi.services.sim.fishmodel import Battery, Current, FishModel, Walls
from koi.services.sim.physics import PhysicsFish, pump_field

BASE = FishModel.default()


def swim(model, u, steps, x=1.5, y=1.0, yaw=0.0, n=1):
    fish = PhysicsFish(n, model)
    fish.reset(x, y, yaw)
    P = [np.stack(fish.pose(), -1)]
    for _ in range(steps):
        fish.step(np.broadcast_to(np.asarray(u, dtype=np.float64), (n,)))
        P.append(np.stack(fish.pose(), -1))
    return np.array(P), fish


def test_a_uniform_current_carries_the_fish_along():
    c = np.array([0.0, 0.05])  # 5 cm/s across the fish's heading
    inputs = [0.18, 0.0, -0.26, 0.35] * 5
    f0 = PhysicsFish(1, BASE)
    f0.reset(1.5, 1.0, 0.0)
    f1 = PhysicsFish(1, BASE.with_effects(current=Current(kind="uniform", velocity=tuple(c))))
    f1.reset(1.5, 1.0, 0.0)
    f1.qd[:, :2] = c  # at rest in the moving water
    for u in inputs:
        f0.step(np.array([u]))
        f1.step(np.array([u]))
    # Galilean invariance: in a uniform current the fish swims as in still water, carried along
    t = len(inputs) * 0.5
    np.testing.assert_allclose(f1.centre_of_mass()[0], f0.centre_of_mass()[0] + c * t, atol=1e-9)
    np.testing.assert_allclose(f1.q[0, 2], f0.q[0, 2], atol=1e-9)
    # started at rest on the ground instead, not swimming (the CPG's amplitude target 0), the
    # water carries it along the current (0.5 m in 10 s at most)
    f2 = PhysicsFish(1, BASE.with_effects(current=Current(kind="uniform", velocity=tuple(c))))
    f2.reset(1.5, 1.0, 0.0)
    f2.amplitude[:] = 0.0
    for _ in range(20):
        f2.step(np.array([0.0]))
    drift = f2.centre_of_mass()[0] - np.array([1.5, 1.0])
    assert 0.1 < drift[1] < 0.5, drift


def test_a_fish_released_at_rest_takes_up_a_current_as_the_surrogates_pickup_says():
    """The surrogate's `pickup_s` (effects.pickup) is the shape of this: released at rest in a
    1.35 cm/s current, the swimming physics fish's drift (its step's motion against the same step in
    still water, turned to its heading) grows as 1 - exp(-(t / 3.7 s)^2) to within 0.1 of the
    current's speed."""
    from koi.services.sim.effects import pickup

    n, K, h = 8, 20, 0.5
    c = np.array([0.0, 0.0135])
    yaw0 = np.linspace(-np.pi, np.pi, n, endpoint=False)
    runs = []
    for model in (BASE, BASE.with_effects(current=Current(kind="uniform", velocity=tuple(c)))):
        fish = PhysicsFish(n, model)
        fish.reset(np.zeros(n), np.zeros(n), yaw0)
        P = [np.stack(fish.pose(), -1)]
        for _ in range(K):
            fish.step(np.zeros(n))
            P.append(np.stack(fish.pose(), -1))
        runs.append(np.array(P))
    still, carried = runs
    d0, d1 = np.diff(still, axis=0), np.diff(carried, axis=0)
    rot = carried[:-1, :, 2] - still[:-1, :, 2]
    turned = np.stack([np.cos(rot) * d0[..., 0] - np.sin(rot) * d0[..., 1],
                       np.sin(rot) * d0[..., 0] + np.cos(rot) * d0[..., 1]], -1)
    drift = ((d1[..., :2] - turned) / h).mean(axis=1) @ c / (c @ c)  # share of the current, per step
    t_mid = (np.arange(K) + 0.5) * h
    np.testing.assert_allclose(drift, pickup(t_mid, 3.7), atol=0.1)
    assert drift[:2].max() < 0.3 and drift[-4:].min() > 0.9


def test_the_pump_field_has_no_flow_through_the_walls_and_the_fish_drifts_with_it():
    xy = np.array([[0.0, 1.0], [3.0, 0.5], [1.5, 0.0], [1.0, 2.0]])
    v = pump_field(xy, 0.1, 1.0, (3.0, 2.0))
    assert abs(v[0, 0]) < 1e-12 and abs(v[1, 0]) < 1e-12 and abs(v[2, 1]) < 1e-12 and abs(v[3, 1]) < 1e-12
    assert pump_field(np.array([1.5, 0.0]), 0.1, 1.0, (3.0, 2.0))[0] > 0.099  # counter-clockwise: +x at the bottom
    # a fish with its CPG off, put near the bottom wall, is carried toward +x
    model = dataclasses.replace(BASE.with_effects(current=Current(kind="pump", speed=0.1)),
                                cpg=dataclasses.replace(BASE.cpg, R=(0.0, 0.0, 0.0)))
    P, _ = swim(model, 0.0, 10, x=1.5, y=0.3)
    assert P[-1, 0, 0] - P[0, 0, 0] > 0.2


def test_a_command_delay_shifts_the_actuation_by_the_delay():
    """The CPG's offsets (what eq. 2 drives) follow u(k) exactly d seconds late, and the turn
    that results comes later."""
    d = 0.2

    def offsets_and_yaw(model):
        fish = PhysicsFish(1, model)
        xs, yaws = [], []
        for _ in range(100):  # two steps
            fish.substep(np.array([0.35]))
            xs.append(fish.cpg.x[0, 0])
            yaws.append(fish.q[0, 2])
            if abs(fish.tau[0] - 0.5) < 1e-9:
                fish.end_step(np.array([0.35]))
        return np.array(xs), np.array(yaws)

    x0, yaw0 = offsets_and_yaw(BASE)
    x1, yaw1 = offsets_and_yaw(BASE.with_effects(delay=d))
    shift = round(d / BASE.dt)
    assert np.all(x1[:shift - 1] == 0.0)
    np.testing.assert_allclose(x1[shift:], x0[:-shift], atol=1e-12)
    assert yaw1[shift] < 0.5 * yaw0[shift]  # turned less by the time the command takes effect


def test_battery_fade_makes_the_fish_slower():
    fresh, _ = swim(BASE, 0.0, 40, x=0.0)
    faded, fish = swim(BASE.with_effects(battery=Battery(amplitude_drop=0.5, frequency_drop=0.3, over_s=10.0)), 0.0, 40, x=0.0)
    v = lambda P: np.hypot(*(P[-1, 0, :2] - P[-7, 0, :2])) / 3.0  # noqa: E731
    assert v(faded) < 0.8 * v(fresh)
    assert fish.t_session[0] > 19.9


def test_a_joint_bias_turns_the_fish_to_its_side():
    straight, _ = swim(BASE, 0.0, 12)
    left, _ = swim(BASE.with_effects(joint_bias=(0.03, 0.03, 0.03)), 0.0, 12)
    assert left[-1, 0, 2] > straight[-1, 0, 2] + 0.1


def test_added_drag_slows_the_fish():
    plain, _ = swim(BASE, 0.0, 30, x=0.0)
    dragged, _ = swim(BASE.with_effects(added_drag=0.005), 0.0, 30, x=0.0)
    assert dragged[-1, 0, 0] - dragged[0, 0, 0] < 0.8 * (plain[-1, 0, 0] - plain[0, 0, 0])


def test_the_walls_stop_the_fish_without_a_clamp_and_without_them_it_leaves():
    walls = Walls()
    free, _ = swim(BASE, 0.0, 30, x=2.2, y=1.0)
    assert free[-1, 0, 0] > 3.0  # open water: it swims through where the wall would be
    fish = PhysicsFish(1, BASE.with_effects(walls=walls))
    fish.reset(2.2, 1.0, 0.0)
    x, vx, force = [], [], []
    for _ in range(30):
        for _ in range(round(fish.model.cpg.h / fish.model.dt)):
            fish.substep(np.array([0.0]))
            x.append(fish.centre_of_mass()[0, 0])
            force.append(fish.wall_force()[0])
        fish.end_step(np.array([0.0]))
    x, force = np.array(x), np.array(force)
    vx = np.diff(x) / fish.model.dt
    assert x.max() < 3.0 - walls.half_width
    assert fish.points()[..., 0].max() < 3.0  # no part of the body is through the wall
    # pushed back by a contact force (pointing away from the wall at x = 3), not clamped: the
    # velocity toward the wall turns around over several substeps, no single jump
    hit = int(np.argmax(np.abs(force[:, 0]) > 0))
    assert hit > 0 and force[:, 0].min() < -1.0 and force[:, 0].max() <= 0.0
    before, after = vx[hit - 5], vx[hit:].min()
    assert before > 0.15 and after < 0.0
    assert np.abs(np.diff(vx[hit - 5:])).max() < 0.5 * (before - after)
    assert x[-1] > 2.6  # at rest against the wall or turned away along it


def test_the_wall_raises_the_thrust_of_a_fish_swimming_along_it():
    """From rest along the wall (0.1 m off it, before the fish drifts into it): farther with the
    near-wall gain on than off."""
    off, _ = swim(BASE.with_effects(walls=Walls(thrust_gain=0.0)), 0.0, 4, x=0.5, y=0.1)
    on, _ = swim(BASE.with_effects(walls=Walls(thrust_gain=0.3)), 0.0, 4, x=0.5, y=0.1)
    assert on[-1, 0, 0] - on[0, 0, 0] > 1.03 * (off[-1, 0, 0] - off[0, 0, 0])
