"""Layering: a pose's way through guidance never climbs into the sim (shared math lives below both)."""

import subprocess
import sys


def test_guidance_imports_nothing_of_the_sim():
    code = ("import sys, koi.services.guidance.service, koi.services.guidance.follower, koi.services.policy.los; "
            "print(sorted(m for m in sys.modules if m.startswith('koi.services.sim')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60).stdout
    guidance_only = subprocess.run([sys.executable, "-c", code.replace(", koi.services.policy.los", "")],
                                   capture_output=True, text=True, check=True, timeout=60).stdout
    assert guidance_only.strip() == "[]"
    assert "koi.services.sim.surrogate" in out  # LOS uses the table as its actuator model, which is right


def test_one_wrap_angle():
    from koi.services import angles
    from koi.services.guidance import geometry
    from koi.services.sim import camera

    assert geometry.wrap_angle is angles.wrap_angle is camera.wrap_angle
