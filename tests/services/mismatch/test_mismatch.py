"""koi mismatch on small generated sessions: each effect named, none on a clean session, the
confusable pairs told apart, corrected.json used by the sim and the trainer, foreign and truncated
files, bad input."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from koi.services.mismatch.main import main
from koi.services.mismatch.sessions import SessionSpec, generate
from koi.services.sim.surrogate import SurrogateModel

T = SurrogateModel.default()
RUNS = 15

# effect -> (the effect, curve margin, its confusable partner that must not be named instead)
CASES = {
    "current": ({"current": {"vx": 0.02, "vy": -0.01}}, 0.3, "actuator_bias"),
    "pump_current": ({"pump_current": {"peak_speed": 0.05, "direction": 0.0, "region": [0, 3, 0, 0.6]}}, 0.12,
                     "wall_effect"),
    "actuation_delay": ({"actuation_delay": {"lag_s": 0.15}}, 0.3, "yaw_inertia"),
    "yaw_inertia": ({"yaw_inertia": {"carry": 0.3}}, 0.3, "actuation_delay"),
    "turn_speed_loss": ({"turn_speed_loss": {"loss_per_rad": 0.6}}, 0.3, None),
    "speed_dependent_turning": ({"speed_dependent_turning": {"gain": 1.5}}, 0.3, None),
    # near the walls only: runs that pass close to them (curves 6 cm from the walls; seed 4's go there often)
    "wall_effect": ({"wall_effect": {"band_m": 0.3, "slowdown": 0.5, "push_speed": 0.03}}, 0.06, "pump_current"),
    "battery_fade": ({"battery_fade": {"fraction_lost": 0.25, "t0": 0.0, "t1": 280.0}}, 0.3, "table_misfit"),
    "actuator_bias": ({"actuator_bias": {"rad_per_step": -0.03}}, 0.3, "current"),
    "table_misfit": ({"table_misfit": {"speed_factor": 0.85, "actions": [{"m": 6, "turn_factor": 0.5}]}}, 0.3,
                     "battery_fade"),
}


def session(tmp: Path, name: str, effects: dict, margin: float = 0.3, seed: int = 3, runs: int = RUNS) -> Path:
    f = tmp / f"{name}.mcap"
    if not f.exists():
        generate(SessionSpec(runs=runs, seed=seed, model=T.with_effects(effects), margin=margin), f)
    return f


def analyse(f: Path, out: Path, *extra) -> dict:
    assert main([str(f), "--out", str(out), "--no-report", *extra]) == 0
    return json.loads((out / "mismatch.json").read_text())


@pytest.fixture(scope="module")
def tmp(tmp_path_factory):
    return tmp_path_factory.mktemp("mismatch")


@pytest.mark.parametrize("name", list(CASES))
def test_each_effect_is_named_and_its_partner_is_not(tmp, name):
    effects, margin, partner = CASES[name]
    doc = analyse(session(tmp, name, effects, margin, seed=4 if name == "wall_effect" else 3), tmp / f"out-{name}")
    names = [e["name"] for e in doc["effects"]]
    assert names and names[0] == name, (names, doc["selection"][:3])
    assert partner not in names
    e = doc["effects"][0]
    assert e["sentence"] and e["evidence"]["p_value"] < 1e-3 and e["evidence"]["explained_share"] > 0
    fit = doc["fit"]
    assert fit["held_out_runs"] == 5
    assert fit["one_step"]["after"]["position_m"]["median"] <= fit["one_step"]["before"]["position_m"]["median"]


def test_params_come_back_within_the_outside_tolerances(tmp):
    doc = analyse(session(tmp, "current", CASES["current"][0]), tmp / "out-c2")
    p = doc["effects"][0]["params"]
    assert math.hypot(p["vx"] - 0.02, p["vy"] + 0.01) / math.hypot(0.02, 0.01) < 0.35
    doc = analyse(session(tmp, "actuation_delay", CASES["actuation_delay"][0]), tmp / "out-d2")
    assert abs(doc["effects"][0]["params"]["lag_s"] - 0.15) < 0.07
    doc = analyse(session(tmp, "table_misfit", CASES["table_misfit"][0]), tmp / "out-t2")
    p = doc["effects"][0]["params"]
    assert abs(p["speed_factor"] - 0.85) < 0.05 and 6 in [a["m"] for a in p["actions"]]
    doc = analyse(session(tmp, "pump_current", *CASES["pump_current"][:2]), tmp / "out-p2")
    e = doc["effects"][0]
    assert e["where"]["region"][2] == 0.0 and e["where"]["region"][3] < 1.0  # along the wall at y = 0
    assert abs(math.remainder(e["params"]["direction"], 2 * math.pi)) < math.pi / 4


def test_a_current_the_released_fish_takes_up_slowly_comes_back_with_its_pickup(tmp):
    """The fish starts every run at rest in the tank: a current it takes up over seconds is still
    `current`, with its pickup_s; a current there at once keeps pickup_s 0 (the simpler variant)."""
    eff = {"current": {"vx": -0.012, "vy": 0.009, "pickup_s": 3.0}}
    doc = analyse(session(tmp, "current-pickup", eff), tmp / "out-cp")
    e = doc["effects"][0]
    assert e["name"] == "current" and "takes it up over" in e["sentence"], doc["selection"][:3]
    p = e["params"]
    assert math.hypot(p["vx"] + 0.012, p["vy"] - 0.009) / 0.015 < 0.35 and abs(p["pickup_s"] - 3.0) < 1.0
    doc = analyse(session(tmp, "current", CASES["current"][0]), tmp / "out-c3")
    assert doc["effects"][0]["params"]["pickup_s"] == 0.0


def test_a_fade_that_keeps_the_turns_is_told_from_one_that_fades_them(tmp):
    """A weaker beat may cost speed only (turns come from the beat's offset): battery_fade with
    turn_share 0; the fade of both keeps turn_share 1."""
    eff = {"battery_fade": {"fraction_lost": 0.25, "t0": 0.0, "t1": 280.0, "turn_share": 0.0}}
    doc = analyse(session(tmp, "battery-speed", eff), tmp / "out-bs")
    e = doc["effects"][0]
    assert e["name"] == "battery_fade" and "turns keep their size" in e["sentence"], doc["selection"][:3]
    assert e["params"]["turn_share"] == 0.0 and abs(e["params"]["fraction_lost"] - 0.25) < 0.1
    doc = analyse(session(tmp, "battery_fade", CASES["battery_fade"][0]), tmp / "out-b2")
    assert doc["effects"][0]["params"]["turn_share"] == 1.0


def test_nothing_is_named_on_a_clean_session(tmp, capsys):
    f = session(tmp, "clean", {})
    assert main([str(f), "--out", str(tmp / "out-clean")]) == 0
    assert "Nothing significant is missing" in capsys.readouterr().out
    doc = json.loads((tmp / "out-clean" / "mismatch.json").read_text())
    assert doc["effects"] == [] and doc["schema"] == 1
    corrected = json.loads(Path(doc["corrected_model"]).read_text())
    assert Path(doc["corrected_model"]).is_absolute() and "effects" not in corrected
    html = (tmp / "out-clean" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 4 and "Nothing significant is missing" in html


def test_corrected_model_is_loaded_by_sim_and_trainer_and_reproduces_the_effect(tmp):
    import torch

    from koi.services.policy.learn.env import EnvConfig, FishEnv
    from koi.services.sim.fish import SurrogateFish

    doc = analyse(session(tmp, "current", CASES["current"][0]), tmp / "out-c3")
    model = SurrogateModel.load(doc["corrected_model"])
    assert model.effects.names() == ["current"]
    drift = []
    for m in (T, model):
        f = SurrogateFish(m)
        f.reset(0, 1.0, 1.0, 0.0)
        for _ in range(10):
            f.step(3)
        drift.append((f.x, f.y))
    dx, dy = np.subtract(drift[1], drift[0]) / (10 * T.h)
    assert math.hypot(dx - 0.02, dy + 0.01) < 0.007
    envs = [FishEnv(EnvConfig(n_envs=2, model=m, dtype="float64", seed=5)) for m in (T, model)]
    for env in envs:
        env.step(torch.tensor([3, 3]))
    assert envs[1].effects.names() == ["current"]
    vy = model.effects.on["current"]["vy"]
    np.testing.assert_allclose((envs[1].y - envs[0].y).numpy(), vy * T.h, atol=1e-9)


def test_fewer_than_four_runs_gives_no_fit_with_the_reason(tmp):
    doc = analyse(session(tmp, "short", {}, runs=3), tmp / "out-short")
    assert doc["fit"] is None and "at least 4 runs" in doc["fit_reason"]


def test_foreign_recorder_file_with_another_prefix(tmp):
    """Written with the mcap library's plain Writer: no Koi metadata, schemaless and jsonschema
    channels, prefix lab/tank1."""
    from mcap.writer import Writer

    from koi.services.record.mcapfile import Recording

    src = Recording(session(tmp, "current", CASES["current"][0]))
    f = tmp / "foreign.mcap"
    with open(f, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="someone else's recorder")
        schema = w.register_schema("pose", "jsonschema", b'{"type": "object"}')
        chans = {}
        for msg in src.messages():
            topic = msg.topic.replace("koi/", "lab/tank1/", 1)
            if topic not in chans:
                sid = schema if topic.endswith("/pose") else 0
                chans[topic] = w.register_channel(topic, "msgpack", schema_id=sid)
            w.add_message(chans[topic], log_time=int(msg.log_time * 1e9), data=msg.payload,
                          publish_time=int(msg.publish_time * 1e9))
        w.finish()
    doc = analyse(f, tmp / "out-foreign")
    assert doc["inputs"][0]["prefix"] == "lab/tank1" and doc["inputs"][0]["runs"] == RUNS
    assert [e["name"] for e in doc["effects"]][:1] == ["current"]
    # --prefix that matches nothing is bad input
    assert main([str(f), "--out", str(tmp / "out-foreign2"), "--prefix", "koi"]) == 2


def test_truncated_file_is_read_to_its_last_chunk_with_a_warning(tmp, capsys):
    data = session(tmp, "current", CASES["current"][0]).read_bytes()
    f = tmp / "cut.mcap"
    f.write_bytes(data[: int(len(data) * 0.7)])
    assert main([str(f), "--out", str(tmp / "out-cut"), "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "truncated" in err and "koi recover" in err
    doc = json.loads((tmp / "out-cut" / "mismatch.json").read_text())
    assert doc["inputs"][0]["truncated"] and 5 <= doc["runs"] < RUNS


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all"])
def test_empty_or_non_mcap_file_is_an_error(tmp, capsys, content):
    f = tmp / "bad.mcap"
    f.write_bytes(content)
    assert main([str(f), "--out", str(tmp / "out-bad")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("koi mismatch: error:") and "Traceback" not in err


def test_missing_file_and_bad_flags(tmp, capsys):
    assert main([str(tmp / "nope.mcap"), "--out", str(tmp / "o")]) == 2
    assert "no such file" in capsys.readouterr().err
    f = session(tmp, "clean", {})
    assert main([str(f), "--out", str(tmp / "o"), "--fish-model", "x.json"]) == 2
    assert "--engine physics" in capsys.readouterr().err


def test_a_refinement_is_judged_after_the_candidate_it_refines():
    """select() lets a refinement (the bias's slip) pass only where the candidate it refines passed
    earlier in the same round, so candidates() must list that one first."""
    from koi.services.mismatch.model import candidates

    order = [(c.name, c.variant) for c in candidates()]
    refining = [(i, c.refines) for i, c in enumerate(candidates()) if c.refines is not None]
    assert refining
    for i, target in refining:
        assert target in order[:i]
