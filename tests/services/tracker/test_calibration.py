"""The calibration: homography round trip, the axes' directions, the file's checks, the outline."""

import json

import numpy as np
import pytest

from koi.services.tracker.calibration import TANK_CORNERS, Calibration, CalibrationError, order_outline
from koi.services.tracker.render import default_calibration


def test_the_homography_round_trips_and_puts_the_tank_the_right_way_up():
    cal = default_calibration((1280, 720), tilt=0.03)
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [3, 2], (50, 2))
    np.testing.assert_allclose(cal.to_tank(cal.to_image(xy)), xy, atol=1e-9)
    np.testing.assert_allclose(cal.to_tank(cal.corners_px), TANK_CORNERS, atol=1e-9)
    o, ex, ey = cal.to_image(np.array([[1.5, 1.0], [1.6, 1.0], [1.5, 1.1]]))
    assert ex[0] > o[0] + 10 and abs(ex[1] - o[1]) < 1  # tank +x: image right
    assert ey[1] < o[1] - 10 and abs(ey[0] - o[0]) < 1  # tank +y (up): image v decreasing (up the image)
    assert cal.to_image(np.array([0.0, 0.0]))[1] > 600  # tank (0, 0) at the image's bottom-left


def test_a_file_round_trips_and_bad_files_say_what_is_wrong(tmp_path):
    cal = default_calibration()
    p = tmp_path / "cal.json"
    cal.save(p)
    back = Calibration.load(p)
    np.testing.assert_allclose(back.homography, cal.homography)
    d = json.loads(p.read_text())
    cases = {
        "missing": None,
        "schema": {**d, "schema": 2},
        "corners": {**d, "corners_px": [[1, 2], [3, 4]]},
        "disagree": {**d, "homography": np.eye(3).tolist()},
        "markers": {**d, "markers": {"head": d["markers"]["head"]}},
        "hsv": {**d, "markers": {"head": {"hsv_lo": [0, 0, 0], "hsv_hi": [200, 255, 255]}, "tail": d["markers"]["tail"]}},
        "cog": {**d, "cog_behind_head_marker_m": -1},
        "typo": {**d, "homograhpy": d["homography"]},
    }
    words = {"missing": "cannot read", "schema": "schema", "corners": "corners_px", "disagree": "disagree",
             "markers": "markers", "hsv": "HSV", "cog": "cog_behind", "typo": "unknown key"}
    for name, content in cases.items():
        f = tmp_path / f"{name}.json"
        if content is not None:
            f.write_text(json.dumps(content))
        with pytest.raises(CalibrationError, match=words[name]):
            Calibration.load(f)
    (tmp_path / "text.json").write_text("{ not json")
    with pytest.raises(CalibrationError, match="not JSON"):
        Calibration.load(tmp_path / "text.json")


def test_the_outline_order_starts_bottom_left_along_the_longer_side():
    # a landscape tank as the camera sees it (v down), corners given in a scrambled order
    quad = np.array([[1100, 50], [100, 650], [1100, 650], [100, 50]], dtype=float)
    np.testing.assert_allclose(order_outline(quad), [[100, 650], [1100, 650], [1100, 50], [100, 50]])
    np.testing.assert_allclose(order_outline(quad, rotate180=True), [[1100, 50], [100, 50], [100, 650], [1100, 650]])
    # upright: the longer side is vertical; (0, 0) at the bottom-right, x up the right side
    tall = np.array([[100, 50], [500, 50], [500, 650], [100, 650]], dtype=float)
    np.testing.assert_allclose(order_outline(tall), [[500, 650], [500, 50], [100, 50], [100, 650]])
    cal = Calibration.from_corners(order_outline(tall), (600, 700))
    o, ex = cal.to_image(np.array([[1.5, 1.0], [1.6, 1.0]]))
    assert ex[1] < o[1] - 5  # x runs up the image


def grid_error_mm(truth: Calibration, cal: Calibration) -> np.ndarray:
    """How far `cal` puts tank points that `truth`'s camera sees (mm), over a grid of the tank."""
    g = np.stack(np.meshgrid(np.linspace(0.05, 2.95, 30), np.linspace(0.05, 1.95, 20)), -1).reshape(-1, 2)
    return np.hypot(*(cal.to_tank(truth.to_pixels(g)) - g).T) * 1000


def test_a_lens_distortion_round_trips_and_survives_the_file(tmp_path):
    cal = default_calibration((1280, 720), tilt=0.03, k1=-0.2)
    rng = np.random.default_rng(1)
    px = rng.uniform([0, 0], [1279, 719], (100, 2))
    np.testing.assert_allclose(cal.distort(cal.undistort(px)), px, atol=1e-6)
    xy = rng.uniform([0, 0], [3, 2], (50, 2))
    np.testing.assert_allclose(cal.to_tank(cal.to_pixels(xy)), xy, atol=1e-9)
    np.testing.assert_allclose(cal.to_tank(cal.corners_px), TANK_CORNERS, atol=1e-9)
    # the corners are where the camera sees them: barrel distortion pulls them toward the centre
    straight = default_calibration((1280, 720), tilt=0.03)
    assert np.all(np.hypot(*(cal.corners_px - [639.5, 359.5]).T) < np.hypot(*(straight.corners_px - [639.5, 359.5]).T))
    d = cal.to_dict()
    del d["homography"]  # solved from the undistorted corners when left out
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(d))
    np.testing.assert_allclose(Calibration.load(p).homography, cal.homography, atol=1e-9)
    d["distortion"] = {"K": d["distortion"]["K"], "dist": ["a", 0, 0, 0]}
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="distortion.dist"):
        Calibration.load(p)


def test_calibrate_estimates_the_lens_distortion_from_the_outline():
    from koi.services.tracker.calibrate import find_outline
    from koi.services.tracker.render import Renderer

    truth = default_calibration((1280, 720), tilt=0.03, k1=-0.15)
    frame = Renderer(truth, seed=9).render(0, 0, 0, fish=False)
    found = find_outline(frame)
    assert found.distortion is not None and found.rms_px < 0.5 < found.rms_straight_px
    cal = Calibration.from_corners(order_outline(found.corners_px), (1280, 720), distortion=found.distortion)
    err = grid_error_mm(truth, cal)
    assert np.median(err) < 2.5 and err.max() < 6, err
    plain = find_outline(frame, distortion=False)
    assert plain.distortion is None
    flat = grid_error_mm(truth, Calibration.from_corners(order_outline(plain.corners_px), (1280, 720)))
    assert np.median(flat) > 2 * np.median(err)
    # a straight lens: no distortion is made up
    straight = default_calibration((1280, 720), tilt=0.03)
    assert find_outline(Renderer(straight, seed=9).render(0, 0, 0, fish=False)).distortion is None


def test_calibrate_from_aruco_markers_at_known_places(tmp_path):
    from koi.services.tracker.calibrate import OutlineError, aruco_calibration
    from koi.services.tracker.render import ARUCO_LAYOUT, Renderer

    truth = default_calibration((1280, 720), tilt=0.04)
    frame = Renderer(truth, seed=8, aruco=ARUCO_LAYOUT).render(0, 0, 0, fish=False)
    layout = tmp_path / "aruco.json"
    layout.write_text(json.dumps({k: ARUCO_LAYOUT[k] for k in ("dictionary", "markers")}))
    cal, ids, rms, loo = aruco_calibration(frame, str(layout))
    assert sorted(ids) == list(range(8)) and rms < 0.002 and loo < 0.004
    err = grid_error_mm(truth, cal)
    assert np.median(err) < 1.5 and err.max() < 4, err
    # a layout file that is wrong says so
    bad = {"few": {"dictionary": "DICT_4X4_50", "markers": {"0": [0.3, 0.3]}},
           "dict": {"dictionary": "DICT_9X9", "markers": ARUCO_LAYOUT["markers"]},
           "place": {"dictionary": "DICT_4X4_50", "markers": {**ARUCO_LAYOUT["markers"], "9": [1.0]}}}
    words = {"few": "at least 4", "dict": "unknown dictionary", "place": "marker '9'"}
    for name, content in bad.items():
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps(content))
        with pytest.raises(ValueError, match=words[name]):
            aruco_calibration(frame, str(f))
    # markers that are not in the picture
    with pytest.raises(OutlineError, match="found 0 of the layout's 8"):
        aruco_calibration(Renderer(truth, seed=8).render(0, 0, 0, fish=False), str(layout))
