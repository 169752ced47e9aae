"""Issue 14, finding 12: a CI guard. The core of the bridge tests (parameters with the chosen
lost packets, the link, the offboard-loss failsafe, the one-autopilot lock; none flies the
model) runs in a child pytest while four busy processes load the two cores of a CI-sized
machine (load 5–8, issue 24): it must pass there as it does on a quiet one. The busy
processes end by themselves after 10 minutes at most and are stopped by PID in a
``finally``."""
from __future__ import annotations

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BUSY_PROCESSES = 4
BUSY = "import time\nt = time.monotonic()\nwhile time.monotonic() - t < 600.0:\n    pass\n"
CORE = ["tests/test_px4_params.py", "tests/test_px4_link.py",
        "tests/test_px4_offboard.py::test_peer_failsafe_when_setpoints_stop",
        "tests/test_trust_bridge.py::test_two_autopilots_with_sysid_1_only_the_first_is_flown"]


def test_bridge_core_passes_while_both_cores_are_busy():
    busy = [subprocess.Popen([sys.executable, "-c", BUSY], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(BUSY_PROCESSES)]
    try:
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *CORE], cwd=ROOT,
                           capture_output=True, text=True, timeout=540)
        assert all(p.poll() is None for p in busy)  # the load was on for the whole run
    finally:
        for p in busy:
            p.kill()
            p.wait(10)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and "failed" not in r.stdout
