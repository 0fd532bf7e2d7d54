"""The experiment of section 3.2 and the fitting rule: exact round trips on the surrogate engine,
fits from poses and actions only, and the command's outputs."""

import json

import numpy as np
import pytest

from koi.services.sim import experiment
from koi.services.sim.fit import Run, fit
from koi.services.sim.surrogate import SurrogateModel


def test_round_trip_recovers_table_1():
    model = SurrogateModel.default()
    runs = experiment.protocol(lambda a: experiment.surrogate_runs(model, a), seed=0)
    assert len(runs) == 7 * 5 + 3 and runs[0].poses.shape == (24, 3) and runs[-1].poses.shape == (60, 3)
    f = fit(runs, model.h)
    np.testing.assert_allclose(f.model.D, model.D, atol=1e-9)
    np.testing.assert_allclose(f.model.A, model.A, atol=1e-12)
    assert f.model.ramp_base == pytest.approx(1.15, abs=1e-6)
    assert f.model.V_max == pytest.approx(0.30428571, abs=1e-6)
    assert f.V_max_paper == pytest.approx(0.34, abs=0.01)  # single steps reach 0.17 m (NOTES.md)
    assert f.observed.all() and f.residual < 1e-9


def test_round_trip_on_another_table():
    base = SurrogateModel.default()
    other = SurrogateModel(base.X, base.D * 0.8, -base.A[::-1, ::-1].copy(), 0.5, 0.24, 1.3)
    runs = experiment.protocol(lambda a: experiment.surrogate_runs(other, a), seed=4)
    f = fit(runs, 0.5)
    np.testing.assert_allclose(f.model.D, other.D, atol=1e-9)
    np.testing.assert_allclose(f.model.A, other.A, atol=1e-12)
    assert f.model.ramp_base == pytest.approx(1.3, abs=1e-6)


def test_unobserved_entries_keep_the_reference():
    model = SurrogateModel.default()
    acts = np.full((2, 10), 3)
    runs = [Run(p, a) for p, a in zip(experiment.surrogate_runs(model, acts), acts)]
    f = fit(runs, 0.5)
    assert f.observed[3].all() and not f.observed[0].any()
    np.testing.assert_allclose(f.model.D[3], model.D[3], atol=1e-9)
    assert f.model.extra["fit"]["unobserved"][0] == [0, 0]


def test_bad_runs_are_refused():
    with pytest.raises(ValueError, match="one pose more"):
        fit([Run(np.zeros((3, 3)), np.zeros(3, dtype=int))])
    with pytest.raises(ValueError, match="no steps"):
        fit([])


def test_command_writes_its_outputs(tmp_path):
    assert experiment.main(["--out", str(tmp_path)]) == 0
    body = json.loads((tmp_path / "surrogate.json").read_text())
    assert SurrogateModel.from_dict(body).ramp_base == pytest.approx(1.15, abs=1e-6)
    assert "Table 1" in (tmp_path / "table.txt").read_text()
    assert (tmp_path / "speed.png").read_bytes()[:4] == b"\x89PNG"
    runs = json.loads((tmp_path / "experiment.json").read_text())["runs"]
    assert sum(r["kind"] == "random" for r in runs) == 3


def test_experiment_on_the_physics_engine(tmp_path, koi):
    import json

    p = koi("experiment", "--engine", "physics", "--out", str(tmp_path), timeout=180)
    assert p.returncode == 0, p.stderr
    table = json.loads((tmp_path / "surrogate.json").read_text())
    assert "physics engine" in table["source"]
    assert (tmp_path / "speed.png").stat().st_size > 1000 and "Table 1" in (tmp_path / "table.txt").read_text()
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": 1, "body": {"lenght": [1, 2, 3, 4]}}')
    p = koi("experiment", "--engine", "physics", "--fish-model", str(bad), "--out", str(tmp_path / "b"))
    assert p.returncode == 2 and "unknown key(s) lenght" in p.stderr and "Traceback" not in p.stderr
