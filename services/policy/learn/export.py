"""ONNX export of a PolicyNet: input `obs` float32 [batch, 5] in the order [t_a, v, d, alpha, beta]
with a dynamic batch axis, output `logits` float32 [batch, 7]; the observation scaling is inside
the graph; opset 18. Deployment takes the argmax.

A net with `last_action` has a second input, `m_prev` float32 [batch or 1, 1] (the previous
step's action index, 0..6), with an initializer default [[3]] (M_PREV_DEFAULT): onnxruntime lists
only `obs` as the model's input and `m_prev` among its overridable initializers, so a caller that
knows nothing of it still runs the model (as if every step followed the straight action), and the
policy service feeds the action it sent. A net with `last_obs` has likewise `obs_delta` float32
[batch or 1, 5] (s_k - s_{k-1}), default zeros [1, 5] (no change: a run's first step), and a net
with `see_end` `s_left` float32 [batch or 1, 1] (the arc length from P to the path's end, m),
default [[S_LEFT_FAR]] (an end too far ahead to matter)."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import numpy as np
import torch

from koi.services.policy.base import M_PREV_DEFAULT
from koi.services.policy.learn.nets import S_LEFT_FAR, PolicyNet

OPSET = 18


def export_onnx(actor: PolicyNet, path: str | Path, metadata: dict | None = None) -> None:
    """Write the actor as one self-contained ONNX file (weights inside, no .data beside it).
    metadata (str -> str) goes into the model's metadata_props, e.g. the policy's version."""
    actor = actor.eval().cpu()
    batch = torch.export.Dim("batch")
    args, names, shapes = (torch.zeros(2, 5),), ["obs"], {"obs": {0: batch}}
    extra = {}  # the inputs beyond obs: their defaults (each gets an initializer of that value)
    if actor.last_action:
        extra["m_prev"] = np.full((1, 1), M_PREV_DEFAULT, np.float32)
    if actor.last_obs:
        extra["obs_delta"] = np.zeros((1, 5), np.float32)
    if actor.see_end:
        extra["s_left"] = np.full((1, 1), S_LEFT_FAR, np.float32)
    kwargs = {name: torch.from_numpy(np.repeat(v, 2, axis=0)) for name, v in extra.items()}
    for name in extra:
        names.append(name)
        shapes[name] = {0: batch}
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(actor, args, str(path), kwargs=kwargs, input_names=names, output_names=["logits"],
                              dynamic_shapes=shapes, opset_version=OPSET, external_data=False)
    finally:
        for lg, lvl in zip(quiet, levels):
            lg.setLevel(lvl)
    if metadata or extra:
        import onnx
        from onnx import numpy_helper

        model = onnx.load(str(path))
        if extra:
            # each extra input gets its default and its own batch symbol (a [1, ...] default beside a
            # batch of obs); the exporter's intermediate shapes assumed one batch for all and are dropped
            del model.graph.value_info[:]
            for i in model.graph.input:
                if i.name in extra:
                    i.type.tensor_type.shape.dim[0].dim_param = f"{i.name}_batch"
            for name, value in extra.items():
                model.graph.initializer.append(numpy_helper.from_array(value, name))
            onnx.checker.check_model(model)
        for k, v in (metadata or {}).items():
            entry = model.metadata_props.add()
            entry.key, entry.value = str(k), str(v)
        onnx.save(model, str(path))


class OnnxPolicyRunner:
    """Runs a policy.onnx with onnxruntime: obs [B, 5] (and m_prev [B, 1], obs_delta [B, 5], s_left
    [B, 1], where the model has those overridable inputs: `last_action`, `last_obs`, `see_end`) ->
    logits [B, 7] (numpy float32)."""

    def __init__(self, source):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.log_severity_level = 3  # not the warning that an input with a default blocks constant folding
        data = source if isinstance(source, (bytes, bytearray)) else Path(source).read_bytes()
        self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in ins] != ["obs"] or [o.name for o in outs] != ["logits"]:
            raise ValueError(f"ONNX policy must map 'obs' to 'logits', has {[i.name for i in ins]} -> {[o.name for o in outs]}")
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        overridable = {i.name for i in self.session.get_overridable_initializers()}
        self.last_action, self.last_obs = "m_prev" in overridable, "obs_delta" in overridable
        self.see_end = "s_left" in overridable

    def __call__(self, obs, m_prev=None, obs_delta=None, s_left=None):
        feed = {"obs": np.asarray(obs, dtype=np.float32)}
        if m_prev is not None and self.last_action:
            feed["m_prev"] = np.asarray(m_prev, dtype=np.float32)
        if obs_delta is not None and self.last_obs:
            feed["obs_delta"] = np.asarray(obs_delta, dtype=np.float32)
        if s_left is not None and self.see_end:
            feed["s_left"] = np.asarray(s_left, dtype=np.float32)
        return self.session.run(None, feed)[0]
