"""Packaging: the folders proto/ and services/ install as koi.proto and koi.services, and nothing
else lands at the top of site-packages (a top-level `proto` collides with proto-plus)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_package_list_names_every_package_folder():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"koi." + ".".join(p.parent.relative_to(ROOT).parts)
             for top in ("proto", "services") for p in (ROOT / top).rglob("__init__.py")}
    assert listed == found


def test_wheel_installs_only_koi(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("koi-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"koi"}
    assert "koi/proto/README.md" in names
    assert "koi/services/sim/surrogate.json" in names
    assert "koi/services/sim/physics_fish.json" in names
    assert "koi/services/record/foxglove_schemas/PoseInFrame.json" in names
    entry = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    assert "koi = koi.services.cli:main" in entry


def test_readme_and_ci_use_the_constraints_file():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "-c constraints.txt" in readme.splitlines()[3] and "-c constraints.txt" in readme.splitlines()[6]
    assert "-c constraints.txt" in ci
    pins = {line.split("==")[0].lower() for line in (ROOT / "constraints.txt").read_text().splitlines()
            if line and not line.startswith("#")}
    for dep in ("eclipse-zenoh", "torch", "msgpack", "mcap", "numpy", "rsl-rl-lib", "gymnasium"):
        assert dep in pins
