"""The synthetic camera: its fast path draws what blurring the whole composed picture would, and
its noise is the look's, fresh every frame and the seed's."""

import cv2
import numpy as np

from koi.services.tracker.render import Look, Renderer, default_calibration


def _whole_picture_blurred(ren: Renderer, x, y, yaw, joints, t) -> np.ndarray:
    """The reference: floor, ripples, fish and glare composed sharp, then the whole picture blurred."""
    img = ren.base_u8.copy()
    cv2.add(img, cv2.cvtColor(ren.ripples(t), cv2.COLOR_GRAY2BGR), dst=img)
    ren._fill(img, ren._fish_polys(x, y, yaw, joints), (0, 0))
    cv2.add(img, ren.glare_u8, dst=img)
    return cv2.GaussianBlur(img, (0, 0), ren.look.blur)


def test_blurring_only_round_the_fish_draws_the_whole_blurred_picture():
    cal = default_calibration((1280, 720))
    ren = Renderer(cal, seed=3, look=Look(noise=0.0))
    # mid-tank bent, at the left wall (the patch meets the picture's edge region), half out of the tank
    for x, y, yaw, joints, t in [(1.0, 1.0, 0.3, [0.2, -0.3, 0.4], 0.5), (0.05, 1.0, 3.0, None, 1.3),
                                 (2.95, 1.95, -1.0, [0.4, 0.4, 0.4], 2.0)]:
        got = ren.render(x, y, yaw, joints, t=t).astype(int)
        want = _whole_picture_blurred(ren, x, y, yaw, joints, t).astype(int)
        diff = np.abs(got - want)
        # the ripples and glare left unblurred are smooth: a few grey levels at most, almost nowhere
        assert diff.max() <= 6 and diff.mean() < 0.05, (x, y, diff.max(), diff.mean())
        # round the fish the patch is exactly the blurred composition
        px = cal.to_image(np.array([[x, y]]))[0].astype(int)
        box = (slice(max(0, px[1] - 20), px[1] + 20), slice(max(0, px[0] - 20), px[0] + 20))
        assert (got[box] != want[box]).mean() < 0.01


def test_the_sensor_noise_is_the_looks_fresh_each_frame_and_the_seeds():
    cal = default_calibration((640, 360))
    look = Look(noise=4.0)
    a, b = Renderer(cal, seed=7, look=look), Renderer(cal, seed=7, look=look)
    f1, f2 = a.render(1.0, 1.0, 0.0), a.render(1.0, 1.0, 0.0)
    assert np.array_equal(f1, b.render(1.0, 1.0, 0.0)) and np.array_equal(f2, b.render(1.0, 1.0, 0.0))
    d = f1.astype(float) - f2.astype(float)  # the same scene twice: only the noise differs
    inside = (slice(100, 260), slice(100, 540))
    assert abs(d[inside].std() - np.sqrt(2) * look.noise) < 0.3
    assert abs(np.corrcoef(d[inside][:, :-1].ravel(), d[inside][:, 1:].ravel())[0, 1]) < 0.05  # no pattern
    clean = Renderer(cal, seed=7, look=Look(noise=0.0))
    assert np.array_equal(clean.render(1.0, 1.0, 0.0), clean.render(1.0, 1.0, 0.0))
