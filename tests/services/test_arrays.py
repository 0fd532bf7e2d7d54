"""services/arrays.py: which namespace the pure math runs on."""

import array_api_compat
import numpy as np
import torch

from koi.services import arrays
from koi.services.arrays import SCALAR, array_namespace


def test_each_kind_of_argument_gets_its_namespace():
    assert array_namespace(np.zeros(2), np.ones(3)) is np
    assert array_namespace(1.0, 2, True) is SCALAR
    t = torch.zeros(2)
    assert array_namespace(t) is array_api_compat.array_namespace(t)
    assert array_namespace(t, torch.ones(1, dtype=torch.float64)) is array_api_compat.array_namespace(t)
    # a mix goes to array_api_compat, which decides (torch with a float: torch's)
    assert array_namespace(t, 1.0) is array_api_compat.array_namespace(t, 1.0)


def test_a_types_namespace_is_asked_for_once(monkeypatch):
    asked = []

    def compat(*xs):
        asked.append(xs)
        return array_api_compat.array_namespace(*xs)

    monkeypatch.setattr(arrays, "_BY_TYPE", {})
    monkeypatch.setattr(arrays, "_compat_namespace", compat)
    first = array_namespace(torch.zeros(2), torch.zeros(3))
    for _ in range(3):
        assert array_namespace(torch.ones(4)) is first
    assert len(asked) == 1
    array_namespace(torch.zeros(1), 2.0)  # mixed types: not remembered
    array_namespace(torch.zeros(1), 2.0)
    assert len(asked) == 3
