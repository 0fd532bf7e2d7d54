"""ONNX export of a PolicyNet: input `obs` float32 [batch, 5] in the order [t_a, v, d, alpha, beta]
with a dynamic batch axis, output `logits` float32 [batch, 7]; the observation scaling is inside
the graph; opset 18. Deployment takes the argmax."""

from __future__ import annotations

import contextlib
import io
import logging
import warnings
from pathlib import Path

import torch

from koi.services.policy.learn.nets import PolicyNet

OPSET = 18


def export_onnx(actor: PolicyNet, path: str | Path, metadata: dict | None = None) -> None:
    """Write the actor as one self-contained ONNX file (weights inside, no .data beside it).
    metadata (str -> str) goes into the model's metadata_props, e.g. the policy's version."""
    actor = actor.eval().cpu()
    quiet = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._dynamo", "onnxscript")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            torch.onnx.export(actor, (torch.zeros(1, 5),), str(path), input_names=["obs"], output_names=["logits"],
                              dynamic_shapes={"obs": {0: torch.export.Dim("batch")}}, opset_version=OPSET,
                              external_data=False)
    finally:
        for lg, lvl in zip(quiet, levels):
            lg.setLevel(lvl)
    if metadata:
        import onnx

        model = onnx.load(str(path))
        for k, v in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = str(k), str(v)
        onnx.save(model, str(path))


class OnnxPolicyRunner:
    """Runs a policy.onnx with onnxruntime: obs [B, 5] -> logits [B, 7] (numpy float32)."""

    def __init__(self, source):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        data = source if isinstance(source, (bytes, bytearray)) else Path(source).read_bytes()
        self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        ins, outs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in ins] != ["obs"] or [o.name for o in outs] != ["logits"]:
            raise ValueError(f"ONNX policy must map 'obs' to 'logits', has {[i.name for i in ins]} -> {[o.name for o in outs]}")
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)

    def __call__(self, obs):
        import numpy as np

        return self.session.run(None, {"obs": np.asarray(obs, dtype=np.float32)})[0]
