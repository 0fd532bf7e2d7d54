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
    # deployed on a different fish the same policy tracks differently (not a copy of the surrogate run)
    assert phys["summary"]["los"]["e_bar"] != runs["surrogate"]["summary"]["los"]["e_bar"]
    p = koi("eval", "los", "--fish-model", str(tmp_path / "none.json"), "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "--fish-model needs --engine physics" in p.stderr
