"""`koi eval` on both engines."""

import json


def test_eval_los_on_the_surrogate_and_on_the_physics_fish(tmp_path, koi):
    runs = {}
    for engine in ("surrogate", "physics"):
        out = tmp_path / engine
        p = koi("eval", "los", "--engine", engine, "--repeats", "2", "--out", str(out), timeout=180)
        assert p.returncode == 0, p.stderr
        runs[engine] = json.loads((out / "eval.json").read_text())
        assert (out / "P1.png").exists()
    phys = runs["physics"]
    assert phys["config"]["engine"] == "physics" and phys["config"]["camera"]["pos_sigma"] > 0
    assert phys["summary"]["los"]["completion"] == 1.0
    # values, not only "different from the surrogate": LOS keeps within a few cm of the path on the
    # surrogate (about 0.02 m) and, through the camera on the physics fish, within about 0.05 m
    sur, ph = runs["surrogate"]["summary"]["los"], phys["summary"]["los"]
    assert 0.005 < sur["e_bar"] < 0.04 and sur["e_max"] < 0.2 and sur["completion"] == 1.0
    assert 0.01 < ph["e_bar"] < 0.12 and ph["e_max"] < 0.3 and ph["e_bar"] > sur["e_bar"]
    for curve in phys["curves"]:
        assert len(curve["los"]["runs"]) == 2 and all(r["reason"] == "end_of_path" for r in curve["los"]["runs"])
    p = koi("eval", "los", "--fish-model", str(tmp_path / "none.json"), "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "--fish-model needs --engine physics" in p.stderr
