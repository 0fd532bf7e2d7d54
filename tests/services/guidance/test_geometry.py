"""Projection, signed distance, alpha and beta: closed forms on lines and circles, brute force on
random Bezier curves, and progress tracking on a path that passes near itself."""

import math

import numpy as np
import pytest

from koi.services.guidance import geometry, path, task
from koi.services.guidance.bezier import elevate, evaluate
from koi.services.guidance.curves import random_curve
from koi.services.guidance.geometry import R_E


def circle_bezier(c, rc, theta0, span, degree=14):
    """A Bezier curve through a circular arc (CCW), interpolated at Chebyshev nodes: radial error
    below a micrometre for these spans."""
    w = 0.5 - 0.5 * np.cos(np.pi * (2 * np.arange(degree + 1) + 1) / (2 * degree + 2))
    w = (w - w.min()) / (w.max() - w.min())
    M = np.array([[math.comb(degree, i) * wi**i * (1 - wi) ** (degree - i) for i in range(degree + 1)] for wi in w])
    pts = np.stack([c[0] + rc * np.cos(theta0 + span * w), c[1] + rc * np.sin(theta0 + span * w)], axis=1)
    return np.linalg.solve(M, pts)


def obs_of(table, x, y, yaw):
    x, y, yaw = (np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in (x, y, yaw))
    n = len(x)
    return task.observe(table, x, y, yaw, np.zeros(n, dtype=np.int64), x, y, np.zeros(n, dtype=np.int64))


def test_line_closed_form():
    table = path.build([np.array([[0.0, 1.0], [3.0, 1.0]])])
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, y, yaw = rng.uniform(0.5, 2.0), rng.uniform(0.5, 1.5), rng.uniform(-3, 3)
        o = obs_of(path.build([np.array([[0.0, 1.0], [3.0, 1.0]])]), x, y, yaw)
        assert o.d[0] == pytest.approx(1.0 - y, abs=1e-12)  # right of a +x path is below it
        assert o.alpha[0] == pytest.approx(yaw, abs=1e-12)
        expected_beta = math.atan2(1.0 - y, math.sqrt(R_E**2 - (1.0 - y) ** 2))
        assert o.beta[0] == pytest.approx(expected_beta, abs=1e-9)
        assert o.proj.px[0] == pytest.approx(x, abs=1e-12)
    assert table.length[0] == pytest.approx(3.0)


@pytest.mark.parametrize("rc", [0.7, 1.0])
def test_circle_closed_form(rc):
    c = np.array([1.5, 1.0])
    P = circle_bezier(c, rc, -math.pi / 2, 1.5 * math.pi)
    w = np.linspace(0, 1, 1001)
    (B,) = evaluate(P, w)
    assert np.max(np.abs(np.hypot(*(B - c).T) - rc)) < 1e-6
    table = path.build([P])
    rng = np.random.default_rng(1)
    for _ in range(40):
        phi = rng.uniform(-math.pi / 2 + 0.3, 0.4 * math.pi)  # well before the end, so q is on the arc
        rho = rc + rng.uniform(-0.4, 0.4)
        x, y = c[0] + rho * math.cos(phi), c[1] + rho * math.sin(phi)
        yaw = rng.uniform(-3, 3)
        o = obs_of(table, x, y, yaw)
        tangent = phi + math.pi / 2
        assert o.d[0] == pytest.approx(rho - rc, abs=1e-6)  # CCW circle: its right side is outside
        wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
        assert wrap(o.alpha[0] - (yaw - tangent)) == pytest.approx(0.0, abs=1e-6)
        delta = math.acos((rc**2 + rho**2 - R_E**2) / (2 * rc * rho))
        q = c + rc * np.array([math.cos(phi + delta), math.sin(phi + delta)])
        beta = math.atan2(q[1] - y, q[0] - x) - tangent
        assert wrap(o.beta[0] - beta) == pytest.approx(0.0, abs=1e-6)


def test_random_bezier_against_brute_force():
    """|d| equals the distance to the nearest of 400 001 curve points to within 10 micrometres."""
    rng = np.random.default_rng(2)
    worst = 0.0
    for deg in (6, 8, 10):
        P = random_curve(rng, deg)
        table = path.build([P])
        (dense,) = evaluate(P, np.linspace(0, 1, 400001))
        for w0 in rng.uniform(0.05, 0.95, 8):
            (b,) = evaluate(P, np.array(w0))
            x, y = b + rng.uniform(-0.3, 0.3, 2)
            o = obs_of(table, x, y, 0.0)
            brute = np.min(np.hypot(dense[:, 0] - x, dense[:, 1] - y))
            worst = max(worst, abs(abs(o.d[0]) - brute))
            (on_curve,) = evaluate(P, np.array(o.proj.w[0]))
            assert np.allclose(on_curve, [o.proj.px[0], o.proj.py[0]], atol=1e-12)
    assert worst < 1e-5


def test_progress_tracking_does_not_jump_to_a_nearby_part():
    """A hairpin whose legs are about 0.3 m apart: a fish walking along the first leg, drifting
    0.2 m toward the second, keeps its projection on the first leg, although the globally nearest
    point is on the second."""
    P = np.array([[0.3, 0.5], [3.9, 0.5], [3.9, 0.8], [0.3, 0.8]])
    table = path.build([P])
    jumped_globally = 0
    i = None
    for step, w_true in enumerate(np.linspace(0.0, 0.25, 10)):
        b, db = evaluate(P, np.array(w_true), 1)
        n_left = np.array([-db[1], db[0]]) / np.hypot(*db)
        offset = 0.02 if step == 0 else 0.2
        x, y = np.array([b[0] + offset * n_left[0]]), np.array([b[1] + offset * n_left[1]])
        proj = geometry.locate(table, x, y) if i is None else geometry.project(table, x, y, i)
        i = proj.i
        assert proj.w[0] == pytest.approx(w_true, abs=1e-6), f"projection jumped at step {step}"
        assert geometry.signed_distance(x, y, proj)[0] == pytest.approx(-offset, abs=1e-6)
        jumped_globally += geometry.locate(table, x, y).w[0] > 0.5
    assert jumped_globally >= 5  # the test means something: a global search would have jumped


def test_q_is_the_end_point_near_the_end():
    table = path.build([np.array([[0.0, 1.0], [3.0, 1.0]])])
    o = obs_of(table, 2.8, 0.9, 0.0)
    assert o.beta[0] == pytest.approx(math.atan2(0.1, 0.2), abs=1e-9)


def test_torch_batch_equals_numpy():
    torch = pytest.importorskip("torch")
    import array_api_compat.torch as xt

    rng = np.random.default_rng(4)
    curves = [random_curve(rng, d) for d in (6, 8, 10, 6)]
    table = path.build(curves)
    n = len(curves)
    w = rng.uniform(0.1, 0.9, n)
    pts = np.stack([evaluate(c, np.array(wi))[0] for c, wi in zip(curves, w)]) + rng.uniform(-0.2, 0.2, (n, 2))
    yaw = rng.uniform(-3, 3, n)
    k = np.array([0, 3, 5, 0])
    prev = pts - 0.1
    i0 = geometry.locate(table, pts[:, 0], pts[:, 1]).i
    a = task.observe(table, pts[:, 0], pts[:, 1], yaw, k, prev[:, 0], prev[:, 1], i0)
    tt = table.to(xt)
    b = task.observe(tt, *(torch.tensor(v) for v in (pts[:, 0], pts[:, 1], yaw, k, prev[:, 0], prev[:, 1], i0)))
    np.testing.assert_allclose(b.vector().numpy(), a.vector(), atol=1e-12)
    np.testing.assert_allclose(b.reward.numpy(), a.reward, atol=1e-12)
    np.testing.assert_array_equal(b.done.numpy(), a.done)


def test_line_closed_form_agrees_with_the_sampled_search():
    """A straight segment as a degree-1 path (closed form) and as a degree-2 curve (sampled search
    and Newton) give the same observation, also behind the start, past the end and off the path."""
    a = np.array([[0.5, 0.4], [2.5, 1.6]])
    line, curve = path.build([a]), path.build([elevate(a, 2)])
    rng = np.random.default_rng(7)
    n = 200
    w = rng.uniform(-0.2, 1.2, n)
    base = a[0] + w[:, None] * (a[1] - a[0])
    pts = base + rng.uniform(-0.8, 0.8, (n, 2))
    yaw = rng.uniform(-3, 3, n)
    A, B = obs_of(line, pts[:, 0], pts[:, 1], yaw), obs_of(curve, pts[:, 0], pts[:, 1], yaw)
    np.testing.assert_allclose(A.d, B.d, atol=1e-9)
    np.testing.assert_allclose(A.alpha, B.alpha, atol=1e-9)
    np.testing.assert_allclose(A.beta, B.beta, atol=1e-7)
    np.testing.assert_array_equal(A.done, B.done)


def test_a_line_tables_constants_are_its_start_direction_and_length():
    """PathTable.line holds each straight path's start, unit direction and length, in the table's
    own arrays and dtype after `to`; curves have none."""
    import torch
    from array_api_compat import torch as xt

    a = np.array([[0.5, 0.4], [2.5, 1.6]])
    b = np.array([[-1.0, 2.0], [-1.0, -3.0]])
    table = path.build([a, b])
    L = np.hypot(*(a[1] - a[0])), 5.0
    expected = [[0.5, 0.4, 2.0 / L[0], 1.2 / L[0], L[0]], [-1.0, 2.0, 0.0, -1.0, 5.0]]
    np.testing.assert_allclose(table.line, expected, rtol=1e-12)
    t32 = table.to(xt, dtype=torch.float32)
    assert t32.line.dtype == torch.float32
    P, length = t32.P, t32.length
    assert torch.equal(t32.line[:, 2], (P[:, 1, 0] - P[:, 0, 0]) / length)  # computed in float32, not rounded to it
    assert table.row0.line == tuple(table.line[0].tolist())  # one fish on floats reads path 0's row
    curve = path.build([elevate(a, 2)])
    assert curve.line is None and curve.row0.line is None


def test_one_fish_on_floats_gives_the_batchs_numbers():
    """The one-fish fast path (the Newton refinements on plain floats) and the batched arrays give
    the same observation to 1e-9, pose by pose, on curves of several degrees, windowed and whole."""
    rng = np.random.default_rng(21)
    curves = [random_curve(rng, d) for d in (6, 8, 10, 6)]
    table = path.build(curves)
    n = 64
    rows = rng.integers(0, len(curves), n)
    w = rng.uniform(0, 1, n)
    pts = np.stack([evaluate(curves[r], np.array([wi]))[0][0] for r, wi in zip(rows, w)]) + rng.uniform(-0.3, 0.3, (n, 2))
    yaw = rng.uniform(-3, 3, n)
    k = rng.integers(0, 4, n)
    prev = pts - rng.uniform(-0.1, 0.1, (n, 2))
    i0 = geometry.locate(table, pts[:, 0], pts[:, 1], rows).i
    batch = task.observe(table, pts[:, 0], pts[:, 1], yaw, k, prev[:, 0], prev[:, 1], i0, rows=rows)
    for f in range(n):
        one = path.build([curves[rows[f]]])
        s = task.observe(one, pts[f:f + 1, 0], pts[f:f + 1, 1], yaw[f:f + 1], k[f:f + 1], prev[f:f + 1, 0],
                         prev[f:f + 1, 1], i0[f:f + 1])
        np.testing.assert_allclose(s.vector()[0], batch.vector()[f], rtol=0, atol=1e-9)
        assert s.proj.i[0] == batch.proj.i[f] and s.done[0] == batch.done[f]
        np.testing.assert_allclose([s.proj.px[0], s.proj.py[0], s.proj.w[0]],
                                   [batch.proj.px[f], batch.proj.py[f], batch.proj.w[f]], rtol=0, atol=1e-9)


@pytest.mark.parametrize("degree", [1, 3, 6, 10])
def test_one_fish_as_plain_floats_gives_the_batchs_numbers(degree):
    """Guidance's one-fish path (task.observe given floats: every step on Python numbers, the
    window and look-ahead searches over the path's sample lists) equals the numpy batch to 1e-9,
    sample index and termination included: on lines and curves, near and far (P outside the
    look-ahead circle), before the start and past the end (no crossing ahead), windowed and whole."""
    rng = np.random.default_rng(40 + degree)
    curves = [random_curve(rng, degree) if degree > 1 else np.array([[0.4, 0.5], [2.6, 1.5]]) for _ in range(3)]
    for c in curves:
        table = path.build([c])
        n = 80
        w = rng.uniform(-0.1, 1.1, n)
        base = np.stack([evaluate(c, np.array([min(max(wi, 0.0), 1.0)]))[0][0] for wi in w])
        pts = base + rng.uniform(-0.8, 0.8, (n, 2))
        yaw = rng.uniform(-3, 3, n)
        k = rng.integers(0, 4, n)
        prev = pts - rng.uniform(-0.1, 0.1, (n, 2))
        i0 = geometry.locate(table, base[:, 0], base[:, 1]).i
        for first in (True, False):
            batch = task.observe(table, pts[:, 0], pts[:, 1], yaw, k, prev[:, 0], prev[:, 1], i0, first=first)
            for f in range(n):
                s = task.observe(table, float(pts[f, 0]), float(pts[f, 1]), float(yaw[f]), int(k[f]), float(prev[f, 0]),
                                 float(prev[f, 1]), int(i0[f]), first=first)
                got = [s.t_a, s.v, s.d, s.alpha, s.beta, s.reward, s.proj.px, s.proj.py, s.proj.w, s.s_left]
                assert all(type(v) in (int, float) for v in got)
                want = [batch.t_a[f], batch.v[f], batch.d[f], batch.alpha[f], batch.beta[f], batch.reward[f],
                        batch.proj.px[f], batch.proj.py[f], batch.proj.w[f], batch.s_left[f]]
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
                assert s.proj.i == batch.proj.i[f] and s.done == batch.done[f] and s.proj.at_end == batch.proj.at_end[f]


@pytest.mark.parametrize("degree", [1, 8])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_one_fish_on_floats_follows_any_path_of_a_table(degree, dtype):
    """One fish on floats on path r of a many-path table (rows=r, an int: the env's start of a few
    fish) gives the batch's numbers for fish on that path, s_k as a list of 5 included: to 1e-9 in
    float64; from a float32 table (read in place, not copied to lists) to float32's rounding, the
    same nearest sample, windowed and whole."""
    rng = np.random.default_rng(60 + degree)
    curves = [random_curve(rng, degree) if degree > 1 else np.array([[0.1 * r, 0.5], [2.6, 1.5 - 0.2 * r]])
              for r in range(4)]
    table = path.build(curves).to(np, dtype=dtype)
    n = 48
    rows = rng.integers(0, len(curves), n)
    w = rng.uniform(0, 1, n)
    base = np.stack([evaluate(curves[r], np.array([wi]))[0][0] for r, wi in zip(rows, w)])
    pts = (base + rng.uniform(-0.5, 0.5, (n, 2))).astype(dtype)
    yaw, k = rng.uniform(-3, 3, n).astype(dtype), rng.integers(0, 4, n)
    prev = (pts - rng.uniform(-0.1, 0.1, (n, 2))).astype(dtype)
    i0 = geometry.locate(table, pts[:, 0], pts[:, 1], rows).i
    tol = 1e-9 if dtype == np.float64 else 2e-5
    for first in (True, False):
        batch = task.observe(table, pts[:, 0], pts[:, 1], yaw, k, prev[:, 0], prev[:, 1], i0, first=first, rows=rows)
        for f in range(n):
            s = task.observe(table, float(pts[f, 0]), float(pts[f, 1]), float(yaw[f]), int(k[f]), float(prev[f, 0]),
                             float(prev[f, 1]), int(i0[f]), first=first, rows=int(rows[f]))
            vec = s.vector()
            assert type(vec) is list and all(type(v) is float for v in vec)
            np.testing.assert_allclose(vec, batch.vector()[f], rtol=0, atol=tol)
            np.testing.assert_allclose([s.proj.px, s.proj.py, s.proj.w, s.s_left],
                                       [batch.proj.px[f], batch.proj.py[f], batch.proj.w[f], batch.s_left[f]],
                                       rtol=0, atol=tol)
            assert s.proj.i == batch.proj.i[f] and s.done == batch.done[f]
    assert table.row(0) is table.row0


@pytest.mark.parametrize("degree", [3, 6, 10])
def test_one_fish_skips_only_look_ahead_samples_inside_the_circle(degree, monkeypatch):
    """One fish's search for q on floats starts past the samples it can prove inside the circle:
    its q is exactly the q of the search that tests every sample from P on (INSIDE_MARGIN so large
    that nothing is skipped), near the path (where most are skipped), off it and by the end."""
    rng = np.random.default_rng(80 + degree)
    c = random_curve(rng, degree)
    table = path.build([c])
    n = 300
    w = rng.uniform(0, 1.05, n)
    base = np.stack([evaluate(c, np.array([min(wi, 1.0)]))[0][0] for wi in w])
    off = rng.uniform(-1, 1, (n, 2)) * rng.choice([0.002, 0.05, 0.3, 0.6], (n, 1))
    pts = base + off
    span = int(round(geometry.LOOKAHEAD_SPAN / (table.ds * geometry.LOOKAHEAD_STRIDE)))
    skipped = 0
    for x, y in pts.tolist():
        proj = geometry.locate(table, x, y)
        q = geometry.lookahead(table, x, y, proj)
        ex, ey, cx, cy = proj.px - x, proj.py - y, table.row0.px_list[proj.i] - proj.px, table.row0.py_list[proj.i] - proj.py
        reach = R_E - math.hypot(ex, ey) - math.hypot(cx, cy) - geometry.INSIDE_MARGIN
        skipped += min(max(1, int(reach / (geometry.LOOKAHEAD_STRIDE * table.ds))), span) > 1
        with monkeypatch.context() as m:
            m.setattr(geometry, "INSIDE_MARGIN", 10.0)
            assert geometry.lookahead(table, x, y, proj) == q
    assert skipped > n // 3


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_search_windows_read_the_clamped_samples(backend):
    """A batch's search window, a view of the padded sample rows, holds exactly the samples
    clip(start + step * j, 0, last) of each fish's own path: before the start, inside, past the last
    valid sample of a short path (padding to the longest) and past the table's end; and a window
    wider than the padding is refused, not read from a neighbouring row."""
    rng = np.random.default_rng(30)
    curves = [random_curve(rng, d) for d in (6, 8, 10)]
    table = path.build(curves)
    n = 400
    rows = rng.integers(0, len(curves), n)
    last = table.n_valid[rows] - 1
    for width, step in ((111, 1), (60, 5), (40, 3), (table.n_samples, 1)):  # 5: the decimated rows
        reach = table.pad_after - step * (width - 1)
        start = rng.integers(-table.pad, table.n_samples + reach, n) if width < table.n_samples else np.zeros(n, int)
        want_x = table.px[rows[:, None], np.clip(start[:, None] + step * np.arange(width), 0, last[:, None])]
        want_y = table.py[rows[:, None], np.clip(start[:, None] + step * np.arange(width), 0, last[:, None])]
        if backend == "torch":
            import array_api_compat.torch as xt
            import torch

            got = geometry._samples(table.to(xt), torch.from_numpy(start), width, torch.from_numpy(rows), xt, step)
            got = [g.numpy() for g in got]
        else:
            got = geometry._samples(table, start, width, rows, np, step)
        np.testing.assert_array_equal(got[0], want_x)
        np.testing.assert_array_equal(got[1], want_y)
    with pytest.raises(ValueError, match="padding"):
        geometry.project(table, np.zeros(2), np.zeros(2), np.zeros(2, dtype=np.int64), None, back=1.0)


def test_the_compiled_float32_argmin_is_argmins_index():
    """`_argmin_rows` compiled in float32 (an integer min over bits and index) gives torch.argmin's
    index: the first of equal smallest values (ties made on purpose, zeros, a whole row equal),
    rows of inf, a NaN row, and widths of a window (111) and of a whole path's search (311)."""
    torch = pytest.importorskip("torch")
    import array_api_compat.torch as xp

    compiled = torch.compile(lambda a: geometry._argmin_rows(a, xp), dynamic=False)
    gen = torch.Generator().manual_seed(0)
    for width in (111, 311):
        a = torch.rand(256, width, generator=gen, dtype=torch.float32) ** 2 * 4.0
        for r in range(0, 200, 2):  # a tie of the row's minimum at a later index, or at an earlier one
            j, k = sorted(torch.randint(0, width, (2,), generator=gen).tolist())
            a[r, k] = a[r, j] = a[r].min() * (0.5 if r % 4 else 1.0)
        a[201] = 0.0
        a[202] = 1.25
        a[203] = math.inf
        a[204, 7:] = math.inf
        a[205] = math.nan
        a[206, :5] = 0.0
        got, want = compiled(a), torch.argmin(a, dim=1)
        assert torch.equal(got, want), (got != want).nonzero()[:5]
        assert int(got[201]) == 0 and int(got[206]) == 0 and int(got[204]) < 7 and int(got[205]) == 0


def test_a_compiled_float32_projection_gives_the_eager_samples():
    """project and locate compiled in float32 pick the eager batch's nearest samples (argmin) on
    random curves, poses up to 0.3 m off, windows reaching past both ends."""
    torch = pytest.importorskip("torch")
    import array_api_compat.torch as xp

    rng = np.random.default_rng(4)
    table = path.build([random_curve(rng, d) for d in (6, 8, 10)]).to(xp, dtype=torch.float32)
    n = 3 * 400
    rows = torch.arange(n) % 3
    i_prev = torch.as_tensor(rng.integers(0, table.n_samples, n))
    at = torch.minimum(i_prev, table.n_valid[rows] - 1)
    x = table.px[rows, at] + torch.as_tensor(rng.uniform(-0.3, 0.3, n), dtype=torch.float32)
    y = table.py[rows, at] + torch.as_tensor(rng.uniform(-0.3, 0.3, n), dtype=torch.float32)

    def both(x, y, i_prev, rows):
        return geometry.project(table, x, y, i_prev, rows).i, geometry.locate(table, x, y, rows).i

    eager = both(x, y, i_prev, rows)
    compiled = torch.compile(both, dynamic=False)(x, y, i_prev, rows)
    for e, c in zip(eager, compiled):
        assert torch.equal(e, c)
