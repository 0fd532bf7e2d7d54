"""koi train end to end with tiny budgets: it learns, the stop rule stops it, its checkpoint and
ONNX model decide the same actions, and it resumes."""

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from koi.services.policy.learn import train
from koi.services.policy.learn.nets import load_checkpoint
from koi.services.policy.learn.stoprule import StopRule


def run_train(tmp_path, name, *args):
    out = tmp_path / name
    rc = train.main(["--out", str(out), "--no-progress", "--eval-episodes", "200", *args])
    assert rc == 0
    return out, json.loads((out / "train.json").read_text())


def test_stop_rule_orders_and_stops():
    s = StopRule(threshold=0.5, window=3)
    s.add([0.0, 1.0])
    assert not s.full and not s.reached
    s.add([0.2])  # window [0, 1, 0.2]: mean 0.4
    assert not s.reached
    s.add([0.9, 0.1])  # [0.2, 0.9, 0.1] after [1.0, 0.2, 0.9] (0.7 >= 0.5) was passed on the way
    assert s.reached and s.reached_at == 4 and s.mean_at_reach == pytest.approx(0.7)
    assert s.history == [0.0, 1.0, 0.2, 0.9, 0.1]


def test_a2c_improves_and_the_threshold_stops_it(tmp_path):
    """On a fixed seed a small A2C budget raises the window mean well above the first episodes'; a
    reachable threshold stops training as soon as the window crosses it."""
    out, doc = run_train(tmp_path, "a2c", "--algo", "a2c", "--seed", "3", "--threshold", "0.7", "--max-seconds", "120")
    t = doc["train"]
    assert t["reached"] and t["stopped_by"] == "threshold" and t["window_mean_at_threshold"] >= 0.7
    assert t["window_mean_at_threshold"] > t["first_window_mean"] + 0.2
    ck = torch.load(out / "policy.pt", weights_only=True)
    assert ck["train"]["episodes_to_threshold"] == t["episodes_to_threshold"]
    # the learning curve and the TensorBoard log exist
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert any((out / "tb").iterdir())
    assert t["greedy_eval"]["mean_reward"] > 0.5


def test_checkpoint_and_onnx_decide_alike(tmp_path):
    out, doc = run_train(tmp_path, "ppo", "--algo", "ppo", "--seed", "1", "--threshold", "0.6", "--max-seconds", "120")
    assert doc["train"]["reached"]
    actor, ck = load_checkpoint(out / "policy.pt")
    assert ck["obs_order"] == ["t_a", "v", "d", "alpha", "beta"] and len(ck["actions"]) == 7
    sess = ort.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    inp, outp = sess.get_inputs()[0], sess.get_outputs()[0]
    assert (inp.name, outp.name) == ("obs", "logits") and inp.shape[1] == 5 and outp.shape[1] == 7
    rng = np.random.default_rng(0)
    obs = np.column_stack([rng.integers(0, 2, 500), rng.uniform(0, 0.35, 500), rng.uniform(-0.6, 0.6, 500),
                           rng.uniform(-3, 3, 500), rng.uniform(-3, 3, 500)]).astype(np.float32)
    logits = sess.run(None, {"obs": obs})[0]
    with torch.no_grad():
        ref = actor(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(logits, ref, atol=1e-4)
    assert np.array_equal(logits.argmax(1), ref.argmax(1))
    assert sess.get_modelmeta().custom_metadata_map["koi_policy"] == f"ppo/{ck['version']}"


def test_resume_and_bad_resume(tmp_path):
    out, _ = run_train(tmp_path, "first", "--algo", "a2c", "--seed", "2", "--max-episodes", "300")
    _, doc = run_train(tmp_path, "second", "--algo", "a2c", "--seed", "2", "--max-episodes", "300",
                       "--resume", str(out / "policy.pt"))
    assert doc["config"]["resume"].endswith("policy.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit) as e:
        train.main(["--out", str(tmp_path / "x"), "--resume", str(bad)])
    assert e.value.code == 2
