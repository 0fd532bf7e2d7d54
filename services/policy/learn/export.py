"""ONNX export of a PolicyNet: input `obs` float32 [batch, 5] in the order [t_a, v, d, alpha, beta]
with a dynamic batch axis, output `logits` float32 [batch, 7]; the observation scaling is inside
the graph; opset 18. Deployment takes the argmax.

A net with `last_action` has a second input, `m_prev` float32 [batch or 1, 1] (the previous
step's action index, 0..6), with an initializer default [[3]] (M_PREV_DEFAULT): onnxruntime lists
only `obs` as the model's input and `m_prev` among its overridable initializers, so a caller that
knows nothing of it still runs the model (as if every step followed the straight action), and the
policy service feeds the action it sent."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import torch

from koi.services.policy.base import M_PREV_DEFAULT
from koi.services.policy.learn.nets import PolicyNet

OPSET = 18


def export_onnx(actor: PolicyNet, path: str | Path, metadata: dict | None = None) -> None:
    """Write the actor as one self-contained ONNX file (weights inside, no .data beside it).
    metadata (str -> str) goes into the model's metadata_props, e.g. the policy's version."""
    actor = actor.eval().cpu()
    batch = torch.export.Dim("batch")
    args, names, shapes = (torch.zeros(2, 5),), ["obs"], {"obs": {0: batch}}
    if actor.last_action:
        args, names = (*args, torch.full((2, 1), float(M_PREV_DEFAULT))), [*names, "m_prev"]
        shapes["m_prev"] = {0: batch}
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(actor, args, str(path), input_names=names, output_names=["logits"],
                              dynamic_shapes=shapes, opset_version=OPSET, external_data=False)
    finally:
        for lg, lvl in zip(quiet, levels):
            lg.setLevel(lvl)
    if metadata or actor.last_action:
        import numpy as np
        import onnx
        from onnx import numpy_helper

        model = onnx.load(str(path))
        if actor.last_action:
            # m_prev gets a default and its own batch symbol (a [1, 1] default beside a batch of obs);
            # the exporter's intermediate shapes assumed one batch for both and are dropped
            del model.graph.value_info[:]
            for i in model.graph.input:
                if i.name == "m_prev":
                    i.type.tensor_type.shape.dim[0].dim_param = "m_prev_batch"
            model.graph.initializer.append(numpy_helper.from_array(np.full((1, 1), M_PREV_DEFAULT, np.float32), "m_prev"))
            onnx.checker.check_model(model)
        for k, v in (metadata or {}).items():
            entry = model.metadata_props.add()
            entry.key, entry.value = str(k), str(v)
        onnx.save(model, str(path))


class OnnxPolicyRunner:
    """Runs a policy.onnx with onnxruntime: obs [B, 5] (and m_prev [B, 1], where the model has that
    overridable input: `last_action`) -> logits [B, 7] (numpy float32)."""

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
        self.last_action = any(i.name == "m_prev" for i in self.session.get_overridable_initializers())

    def __call__(self, obs, m_prev=None):
        import numpy as np

        feed = {"obs": np.asarray(obs, dtype=np.float32)}
        if m_prev is not None and self.last_action:
            feed["m_prev"] = np.asarray(m_prev, dtype=np.float32)
        return self.session.run(None, feed)[0]
