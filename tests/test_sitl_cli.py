"""``python -m px4_bridge.sitl`` as a user on another machine meets it: no folder of the machine
it was written on, mirrors named as the user has them, the build's prerequisites checked."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from px4_bridge import sitl
from px4_bridge.testing import ROOT


def _run(*args, env=None, timeout=120):
    e = dict(os.environ)
    e.pop(sitl.MIRRORS_ENV, None)
    e.update(env or {})
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, env=e, timeout=timeout)


@pytest.mark.parametrize("cmd", [["-m", "px4_bridge.sitl", "--help"], ["-m", "px4_bridge.sitl", "checkout", "--help"],
                                 ["-m", "px4_bridge.sitl", "build", "--help"], ["-m", "px4_bridge.hil", "--help"],
                                 ["benchmarks/px4_vs_stock.py", "--help"]])
def test_help_names_no_folder_of_this_machine(cmd):
    r = _run(*cmd)
    assert r.returncode == 0, r.stderr
    assert "/work" not in r.stdout and "/work" not in r.stderr


def test_checkout_without_mirrors_says_where_they_come_from(tmp_path):
    r = _run("-m", "px4_bridge.sitl", "checkout", "--px4", str(tmp_path / "PX4"))
    assert r.returncode == 1
    assert "--mirrors (or $PX4_MIRRORS) must name the folder of bare mirrors" in r.stderr
    assert "git clone --mirror https://github.com/$r <mirrors>/${r/\\//+}/repo" in r.stderr
    assert not (tmp_path / "PX4").exists()


@pytest.mark.parametrize("px4_name", ["PX4+PX4-Autopilot", "bhanuprakashjh+PX4-Autopilot-Private"])
def test_checkout_takes_an_upstream_or_a_fork_mirror_and_names_what_is_missing(tmp_path, px4_name):
    mirrors = tmp_path / "mirrors"
    (mirrors / px4_name / "repo").mkdir(parents=True)
    (mirrors / "mavlink+mavlink").mkdir()          # without /repo: also a mirror folder
    r = _run("-m", "px4_bridge.sitl", "checkout", "--px4", str(tmp_path / "PX4"), env={sitl.MIRRORS_ENV: str(mirrors)})
    assert r.returncode == 1
    assert "mirror(s) not found:" in r.stderr
    missing = r.stderr.split("mirror(s) not found:")[1]
    for key in ("pymavlink", "libevents", "gpsdrivers", "heatshrink"):
        assert f"{key}: " in missing
    assert "px4: " not in missing and "mavlink: " not in missing.replace("pymavlink: ", "")
    paths = sitl.mirror_paths(str(mirrors))
    assert paths["px4"] == mirrors / px4_name / "repo" and paths["mavlink"] == mirrors / "mavlink+mavlink"


def test_build_names_the_tools_it_needs_that_are_missing(tmp_path):
    px4 = tmp_path / "PX4"
    px4.mkdir()
    (px4 / "Makefile").write_text("all:\n")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("git", "make"):   # a PATH with only these two of the six
        real = subprocess.run(["which", tool], capture_output=True, text=True).stdout.strip()
        if real:
            os.symlink(real, bin_dir / tool)
    r = _run("-m", "px4_bridge.sitl", "build", "--px4", str(px4), env={"PATH": str(bin_dir)})
    assert r.returncode == 1
    assert "the PX4 build needs gcc, g++, cmake, ninja, make, git on PATH; missing: gcc, g++, cmake, ninja" in r.stderr
    assert "apt-get install gcc g++ cmake ninja-build make git" in r.stderr
    assert not (tmp_path / "px4-build-venv").exists()   # refused before anything was made
