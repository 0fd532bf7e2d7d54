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
