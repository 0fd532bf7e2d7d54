"""`koi task`: the task setter alone drives episodes on a lab that is already running."""

import json


def test_koi_task_runs_episodes_on_a_running_lab(bus, tmp_path, koi):
    bus.start("sim", "koi.services.sim", ["--lockstep"])
    bus.start("guidance", "koi.services.guidance")
    bus.start("policy", "koi.services.policy")
    r = koi("task", "--connect", bus.endpoint, "--episodes", "2", "--curve", "line", "--wait", "sim,guidance,policy",
            "--out", str(tmp_path / "o"), "--no-plots")
    assert r.returncode == 0, r.stderr + r.stdout
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert [e["reason"] for e in m["episodes"]] == ["end_of_path", "end_of_path"]
    assert "Table 2" in r.stdout
    r = koi("task", "--connect", bus.endpoint, "--episodes", "1", "--wait", "nothing-like-this", "--timeout", "3",
            "--out", str(tmp_path / "x"))
    assert r.returncode == 1 and "not alive" in r.stderr
