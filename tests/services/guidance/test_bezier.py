"""The Bezier evaluation (eq. 3) on numpy batches and torch, and the Taylor form the projection
evaluates near a sample (batches and one fish on floats): the definition's power form, its
derivatives, and the same numbers whichever form and namespace runs it."""

import math

import numpy as np
import pytest
import torch

from koi.services.guidance.bezier import LocalCurve, evaluate, evaluate_local
from koi.services.guidance.path import taylor_coefficients


def power_form(P, w):
    n = P.shape[0] - 1
    i = np.arange(n + 1)
    basis = np.array([math.comb(n, j) for j in i]) * w[:, None] ** i * (1 - w[:, None]) ** (n - i)
    return basis @ P


@pytest.mark.parametrize("n", [1, 2, 6, 10, 31])
@pytest.mark.parametrize("size", [101, 5001])  # the basis by one power and by repeated products
def test_evaluate_is_the_definition_with_its_derivatives(n, size):
    rng = np.random.default_rng(n)
    P = rng.uniform(0, 3, (n + 1, 2))
    w = np.linspace(0.0, 1.0, size)
    B, dB, ddB = evaluate(P, w, 2)
    np.testing.assert_allclose(B, power_form(P, w), rtol=0, atol=1e-12)
    eps = 1e-6  # central differences of the definition
    num = (power_form(P, w[1:-1] + eps) - power_form(P, w[1:-1] - eps)) / (2 * eps)
    np.testing.assert_allclose(dB[1:-1], num, rtol=1e-6, atol=1e-6 * n)
    num2 = (evaluate(P, w[1:-1] + eps, 1)[1] - evaluate(P, w[1:-1] - eps, 1)[1]) / (2 * eps)
    np.testing.assert_allclose(ddB[1:-1], num2, rtol=1e-5, atol=1e-5 * n * n)


def test_floats_torch_and_numpy_batches_give_the_same_numbers():
    rng = np.random.default_rng(3)
    P = rng.uniform(0, 3, (4, 9, 2))  # 4 curves of degree 8
    w = rng.uniform(0, 1, 4)
    ref = evaluate(P, w, 2)
    got_t = evaluate(torch.from_numpy(P), torch.from_numpy(w), 2)
    for r, t in zip(ref, got_t):
        np.testing.assert_allclose(t.numpy(), r, rtol=0, atol=1e-12)
    for f in range(4):  # one curve alone ([n+1, 2]: one matrix product) gives its batch row's numbers
        for got in (evaluate(P[f], w[f:f + 1], 2), evaluate(torch.from_numpy(P[f]), torch.from_numpy(w[f:f + 1]), 2)):
            for g, r in zip(got, ref):
                np.testing.assert_allclose(np.asarray(g)[0], r[f], rtol=0, atol=1e-12)
    for f in range(4):  # one fish on plain floats, as guidance's one-fish path runs it (about a nearby w0)
        w0 = float(w[f]) - 0.004
        c = taylor_coefficients(P[f], np.array([w0]), 8)[0]
        out = evaluate_local(LocalCurve([complex(cx, cy) for cx, cy in c], w0), float(w[f]), 2)
        for (bx, by), r in zip(out, ref):
            assert isinstance(bx, float)
            np.testing.assert_allclose([bx, by], r[f], rtol=0, atol=1e-12)
    # a line's derivatives keep the batch's shape
    line = np.array([[0.0, 0.0], [1.0, 2.0]])
    B, dB, ddB = evaluate(line, np.linspace(0, 1, 5), 2)
    assert B.shape == dB.shape == ddB.shape == (5, 2) and np.all(ddB == 0) and np.allclose(dB, [1.0, 2.0])


@pytest.mark.parametrize("n", [1, 2, 6, 10])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_taylor_form_gives_the_bernstein_numbers(n, backend):
    """The batch's curve about a parameter of its own (Taylor coefficients, Horner's rule) gives
    B, B' and B'' of the Bernstein sum to 1e-9 in float64: near its own parameter, as the
    projection uses it, and across the whole curve (a degree-n curve stored at a higher degree
    too, as a table of mixed degrees stores it); one fish on plain floats gives the batch's numbers."""
    rng = np.random.default_rng(10 + n)
    P = rng.uniform(0, 3, (n + 1, 2))
    m = 256
    w0 = rng.uniform(0, 1, m)
    for degree in (n, n + 3):
        c = taylor_coefficients(P, w0, degree).transpose(1, 2, 0)  # [degree+1, 2, m], as the table holds it
        for spread in (0.01, 1.0):
            w = np.clip(w0 + rng.uniform(-spread, spread, m), 0.0, 1.0)
            ref = evaluate(np.broadcast_to(P, (m, n + 1, 2)), w, 2)
            if backend == "torch":
                got = evaluate_local(LocalCurve(torch.from_numpy(c), torch.from_numpy(w0)), torch.from_numpy(w), 2)
                got = [(bx.numpy(), by.numpy()) for bx, by in got]
            else:
                got = evaluate_local(LocalCurve(c, w0), w, 2)
            for (bx, by), r in zip(got, ref):
                np.testing.assert_allclose(np.stack([bx, by], axis=-1), r, rtol=1e-9, atol=1e-9)
            for f in range(0, m, 37):  # one fish on floats: the batch's numbers, coordinate by coordinate
                one = LocalCurve([complex(cx, cy) for cx, cy in c[:, :, f]], float(w0[f]))
                for (fx, fy), (bx, by) in zip(evaluate_local(one, float(w[f]), 2), got):
                    assert abs(fx - bx[f]) <= 1e-12 * (1 + abs(bx[f])) and abs(fy - by[f]) <= 1e-12 * (1 + abs(by[f]))
