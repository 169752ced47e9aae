"""Check out, build, start and stop a real PX4 v1.16.0 SITL with the SIH quad-X.

``python -m px4_bridge.sitl {checkout,build,start,stop,status} --px4 <dir>``

* ``checkout``: the PX4-Autopilot tree at tag v1.16.0 with the five submodules SITL needs at
  the commits v1.16.0 records, from local bare mirrors (``--mirrors``: a folder holding
  ``<owner>+<name>/repo`` for each repository, see :data:`MIRRORS`). Sparse: ``docs/`` and
  the CMSIS sources of ``gyro_fft`` are skipped. **With internet access, do this instead**::

      git clone --recursive -b v1.16.0 https://github.com/PX4/PX4-Autopilot <dir>

* ``build``: applies the patches in ``sitl_patches/`` in name order (idempotent: a patch
  already applied is detected with ``git apply --reverse --check``):
  ``px4-v1.16.0-sih-loopback.patch``, a ``sih.px4board`` overlay that turns off what SIH does
  not need (DDS, Gazebo, rovers, UUVs, examples...), and ``Mavlink::init_udp()`` binding
  127.0.0.1 instead of every interface; ``px4-v1.16.0-sih-wind.patch``, wind for SIH's
  multicopter (v1.16 has none): ``SIH_WIND_N``/``SIH_WIND_E`` (m/s, drag on the air-relative
  velocity, as later PX4 releases have them) and a streamed wrench, a ``DEBUG_FLOAT_ARRAY``
  named ``MT_WIND`` (force NED N, torque body FRD N·m, hold s) that the bridge sends with
  the task's wind (``px4_bridge/wind.py``). Then it makes (or
  reuses) a venv with PX4's Python build dependencies (:data:`BUILD_DEPS`, from PyPI) and runs
  ``GIT_SUBMODULES_ARE_EVIL=1 make px4_sitl_sih -jN`` (``nice``), with a timeout.
* ``start``: a fresh vehicle (``parameters.bson``, ``parameters_backup.bson`` and ``dataman``
  removed), ``PX4_SYS_AUTOSTART=10040 PX4_SIM_MODEL=sihsim_quadx PX4_SIMULATOR=sihsim``
  (``--speed-factor``: ``PX4_SIM_SPEED_FACTOR``, lockstep), ``bin/px4 -d`` in
  ``build/px4_sitl_sih/rootfs`` in its own process group; the PID goes to ``px4.pid`` and the
  output to ``px4.log`` there (kept). ``--instance i`` runs PX4 instance i (``px4 -i i``: its
  own folder ``rootfs/<i>``, lock and ports; its offboard link sends to UDP 14540 + i), so a
  second SITL, or another session's, on the same machine does not take its telemetry. Returns once PX4 is ready: "Ready for takeoff" in the
  log and a HEARTBEAT on its offboard link (UDP 14540 on 127.0.0.1), or raises after
  ``--timeout`` s (and stops what it started).
* ``stop``: SIGTERM to the process group of the PID in ``px4.pid``, SIGKILL after
  ``--timeout`` s; the log is kept. ``status``: running or not, PID, log tail.

The Python API (:class:`SitlProcess`, :func:`checkout`, :func:`build`) is what the opt-in test
(``tests/test_px4_sitl.py``) and ``benchmarks/px4_vs_stock.py`` use. Constructors do no I/O;
every wait has a timeout. Everything stays on 127.0.0.1.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

log = logging.getLogger("px4_bridge.sitl")

TAG = "v1.16.0"
TAG_COMMIT = "6ea3539157ca358c70a515878b77077af7d4611d"
MIRRORS_ENV = "PX4_MIRRORS"   # where --mirrors is read from when not given
# repository -> mirror folder name under --mirrors (``<owner>+<name>/repo`` or ``<owner>+<name>``)
MIRRORS = {
    "px4": "PX4+PX4-Autopilot",
    "mavlink": "mavlink+mavlink",
    "pymavlink": "ArduPilot+pymavlink",
    "libevents": "mavlink+libevents",
    "gpsdrivers": "PX4+PX4-GPSDrivers",
    "heatshrink": "PX4+heatshrink",
}
# other names a mirror of the same history may have (a public fork that carries tag v1.16.0)
MIRROR_ALTERNATIVES = {"px4": ("bhanuprakashjh+PX4-Autopilot-Private",)}
# what ``make px4_sitl_sih`` needs on the machine (Debian: apt-get install gcc g++ cmake ninja-build make git)
BUILD_TOOLS = ("gcc", "g++", "cmake", "ninja", "make", "git")
MIRROR_RECIPE = (
    "for r in PX4/PX4-Autopilot mavlink/mavlink ArduPilot/pymavlink mavlink/libevents PX4/PX4-GPSDrivers "
    "PX4/heatshrink; do git clone --mirror https://github.com/$r <mirrors>/${r/\\//+}/repo; done")
# submodule path -> mirror key (commits: whatever the checked-out superproject records)
SUBMODULES = [
    ("src/modules/mavlink/mavlink", "mavlink"),
    ("src/lib/events/libevents", "libevents"),
    ("src/drivers/gps/devices", "gpsdrivers"),
    ("src/lib/heatshrink/heatshrink", "heatshrink"),
]
SPARSE = "/*\n!/docs/\n!/src/modules/gyro_fft/CMSIS_5/\n"
BUILD_DEPS = ["empy==3.3.4", "kconfiglib", "jinja2", "pyros-genmsg", "jsonschema", "future", "pyyaml", "numpy",
              "packaging", "lxml"]
PATCH_DIR = Path(__file__).with_name("sitl_patches")
PATCHES = tuple(sorted(PATCH_DIR.glob("px4-v1.16.0-*.patch")))
TARGET = "px4_sitl_sih"
ENV = {"PX4_SYS_AUTOSTART": "10040", "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim"}
FRESH = ("parameters.bson", "parameters_backup.bson", "dataman")
OFFBOARD_PORT = 14540  # PX4's onboard/API link sends here on 127.0.0.1
READY_TEXT = "Ready for takeoff"


class SitlError(RuntimeError):
    """A step of checkout / build / start / stop failed."""


def _run(cmd, cwd=None, timeout: float = 600.0, env=None, what: str = "") -> str:
    log.debug("$ %s", " ".join(map(str, cmd)))
    try:
        r = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, timeout=timeout, capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        raise SitlError(f"{what or cmd[0]} timed out after {timeout:g} s") from None
    if r.returncode != 0:
        raise SitlError(f"{what or ' '.join(map(str, cmd))} failed ({r.returncode}): {(r.stderr or r.stdout)[-2000:]}")
    return r.stdout


def _git(*args, cwd=None, timeout: float = 600.0) -> str:
    return _run(["git", *args], cwd=cwd, timeout=timeout, what="git " + " ".join(map(str, args[:2])))


# -- checkout -------------------------------------------------------------------------------------
def mirror_paths(mirrors: Optional[str] = None) -> dict:
    """key -> bare git dir, for a ``--mirrors`` folder (default ``$PX4_MIRRORS``) that holds
    ``<owner>+<name>/repo`` (or ``<owner>+<name>``) for each repository of :data:`MIRRORS`
    (PX4-Autopilot itself, or a fork of it that carries tag v1.16.0: :data:`MIRROR_ALTERNATIVES`).
    Made with ``git clone --mirror`` (:data:`MIRROR_RECIPE`)."""
    mirrors = mirrors or os.environ.get(MIRRORS_ENV)
    if not mirrors:
        raise SitlError(f"--mirrors (or ${MIRRORS_ENV}) must name the folder of bare mirrors; make one with: "
                        f"{MIRROR_RECIPE}")
    root = Path(mirrors)
    out = {}
    for key, name in MIRRORS.items():
        for cand in (name, *MIRROR_ALTERNATIVES.get(key, ())):
            p = root / cand / "repo"
            if not p.is_dir():
                p = root / cand
            if p.is_dir():
                break
        else:
            p = root / name / "repo"
        out[key] = p
    return out


def missing_build_tools() -> list:
    """The programs of :data:`BUILD_TOOLS` not on PATH."""
    return [t for t in BUILD_TOOLS if shutil.which(t) is None]


def checkout(px4_dir, mirrors: Optional[str] = None, timeout: float = 1800.0) -> Path:
    """PX4-Autopilot at v1.16.0 with the submodules SITL needs, in ``px4_dir`` (must not exist
    or be empty), from local mirrors (``git clone --shared``: the objects stay in the mirrors).
    A user with internet runs ``git clone --recursive -b v1.16.0 https://github.com/PX4/PX4-Autopilot``."""
    px4 = Path(px4_dir).resolve()
    m = mirror_paths(mirrors)
    missing = [f"{k}: {p}" for k, p in m.items() if not p.is_dir()]
    if missing:
        raise SitlError("mirror(s) not found: " + "; ".join(missing))
    if px4.exists() and any(px4.iterdir()):
        raise SitlError(f"{px4} exists and is not empty (remove it, or build it as it is)")
    px4.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    log.info("cloning %s (shared) into %s", m["px4"], px4)
    log.warning("the checkout borrows the mirrors' objects (git clone --shared): moving or deleting %s breaks it "
                "(git repack -a -d in each repository, then removing .git/objects/info/alternates, detaches it)",
                Path(m["px4"]).parent.parent if m["px4"].name == "repo" else Path(m["px4"]).parent)
    _git("clone", "-q", "--no-checkout", "--shared", m["px4"], px4, timeout=timeout)
    _git("sparse-checkout", "init", "--no-cone", cwd=px4)
    (px4 / ".git" / "info" / "sparse-checkout").write_text(SPARSE)
    log.info("checking out %s (sparse: no docs/, no gyro_fft CMSIS)", TAG)
    _git("checkout", "-q", TAG, cwd=px4, timeout=timeout)
    head = _git("rev-parse", "HEAD", cwd=px4).strip()
    if head != TAG_COMMIT:
        log.warning("%s is %s here, not %s", TAG, head, TAG_COMMIT)

    def sub(path: Path, mirror: Path, commit: str):
        shutil.rmtree(path, ignore_errors=True)
        log.info("submodule %s @ %s", path.relative_to(px4), commit[:12])
        _git("clone", "-q", "--no-checkout", "--shared", mirror, path, timeout=timeout)
        _git("checkout", "-q", commit, cwd=path, timeout=timeout)

    for path, key in SUBMODULES:
        sub(px4 / path, m[key], _recorded(px4, path))
    mav = px4 / "src/modules/mavlink/mavlink"
    sub(mav / "pymavlink", m["pymavlink"], _recorded(mav, "pymavlink"))
    log.info("checkout done in %.0f s: %s", time.monotonic() - t0, px4)
    return px4


def _recorded(repo: Path, path: str) -> str:
    """The commit a (super)project records for its submodule ``path``."""
    out = _git("ls-tree", "HEAD", path, cwd=repo).split()
    if len(out) < 3 or out[1] != "commit":
        raise SitlError(f"{repo}: no submodule recorded at {path}")
    return out[2]


# -- build ----------------------------------------------------------------------------------------
def patch_state(px4_dir, patch: Path) -> str:
    """``"applied"``, ``"clean"`` (applies) or ``"conflict"`` (neither way applies)."""
    px4 = Path(px4_dir)
    ok = lambda *a: subprocess.run(["git", "apply", *a, str(patch)], cwd=px4, capture_output=True,  # noqa: E731
                                   timeout=60).returncode == 0
    if ok("--reverse", "--check"):
        return "applied"
    if ok("--check"):
        return "clean"
    return "conflict"


def apply_patch(px4_dir, patch: Path) -> bool:
    """Apply one shipped SITL patch unless it is already applied; returns whether it applied it."""
    state = patch_state(px4_dir, patch)
    if state == "applied":
        log.info("patch %s already applied", patch.name)
        return False
    if state == "conflict":
        raise SitlError(f"{patch} neither applies nor is applied in {px4_dir} (local changes? another PX4 version?)")
    _git("apply", patch, cwd=px4_dir)
    log.info("applied %s", patch.name)
    return True


def apply_patches(px4_dir) -> int:
    """Every patch of :data:`PATCHES`, in order; returns how many it applied now."""
    return sum(apply_patch(px4_dir, p) for p in PATCHES)


def build_venv(venv, timeout: float = 900.0) -> Path:
    """A venv with PX4's Python build dependencies (made once; pip from PyPI); its python."""
    venv = Path(venv)
    py = venv / "bin" / "python"
    stamp = venv / ".px4-build-deps"
    if py.exists() and stamp.exists() and stamp.read_text() == " ".join(BUILD_DEPS):
        return py
    if not py.exists():
        log.info("creating the build venv %s", venv)
        _run([sys.executable, "-m", "venv", venv], timeout=timeout, what="python -m venv")
    log.info("installing PX4's build dependencies into %s: %s", venv, " ".join(BUILD_DEPS))
    _run([py, "-m", "pip", "install", "-q", *BUILD_DEPS], timeout=timeout, what="pip install (build deps)")
    stamp.write_text(" ".join(BUILD_DEPS))
    return py


def onboard_location(px4_dir) -> Path:
    """Where ``build(onboard=...)`` writes the onboard module's tree (EXTERNAL_MODULES_LOCATION)."""
    return Path(px4_dir).resolve() / "build" / "metatune_external"


def build(px4_dir, venv=None, jobs: int = 2, timeout: float = 3600.0, nice: int = 15, onboard=None) -> Path:
    """Patch, build venv, ``make px4_sitl_sih``; returns the PX4 binary. Output goes to
    ``<px4>/build-sitl.log``; progress (ninja's ``[n/N]``) is logged every 30 s.

    ``onboard``: an artefact (path or :class:`Artefact`) whose loop the ``metatune_onboard``
    module is built with (``onboard_build.write_module`` into :func:`onboard_location`, passed
    as EXTERNAL_MODULES_LOCATION); its digest is logged. A build without it keeps whichever
    module an earlier build put in (PX4's CMake cache holds the location)."""
    px4 = Path(px4_dir).resolve()
    if not (px4 / "Makefile").exists():
        raise SitlError(f"{px4} is not a PX4-Autopilot checkout (no Makefile): run checkout first")
    missing = missing_build_tools()
    if missing:
        raise SitlError(f"the PX4 build needs {', '.join(BUILD_TOOLS)} on PATH; missing: {', '.join(missing)} "
                        f"(Debian/Ubuntu: apt-get install gcc g++ cmake ninja-build make git)")
    apply_patches(px4)
    py = build_venv(venv or px4.parent / "px4-build-venv")
    env = dict(os.environ, GIT_SUBMODULES_ARE_EVIL="1", PATH=f"{py.parent}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("PYTHONPATH", None)
    cmd = ["make", TARGET, f"-j{jobs}"]
    if onboard is not None:
        from metatune_torch.artefact import Artefact, load_artefact

        from .onboard_build import write_module
        art = onboard if isinstance(onboard, Artefact) else load_artefact(str(onboard), "--onboard")
        ext, dig = write_module(art, onboard_location(px4))
        log.info("with the onboard module (digest %d) from %s", dig, ext)
        cmd.append(f"EXTERNAL_MODULES_LOCATION={ext}")
    if nice and shutil.which("nice"):
        cmd = ["nice", "-n", str(nice), *cmd]
    logfile = px4 / "build-sitl.log"
    log.info("building: %s (log %s, timeout %g s)", " ".join(cmd), logfile, timeout)
    t0 = time.monotonic()
    with open(logfile, "wb") as out:
        proc = subprocess.Popen(cmd, cwd=px4, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            last = t0
            while proc.poll() is None:
                if time.monotonic() - t0 > timeout:
                    _kill_group(proc.pid, 10.0)
                    raise SitlError(f"build timed out after {timeout:g} s (log {logfile})")
                time.sleep(1.0)
                if time.monotonic() - last >= 30.0:
                    last = time.monotonic()
                    log.info("building... %.0f s, %s", last - t0, _progress(logfile))
        except BaseException:
            if proc.poll() is None:
                _kill_group(proc.pid, 10.0)
            raise
    if proc.returncode != 0:
        raise SitlError(f"make {TARGET} failed ({proc.returncode}); last lines of {logfile}:\n{_tail(logfile, 30)}")
    binary = px4 / "build" / TARGET / "bin" / "px4"
    if not binary.exists():
        raise SitlError(f"build finished but {binary} is missing")
    log.info("built %s in %.0f s", binary, time.monotonic() - t0)
    return binary


def _progress(logfile: Path) -> str:
    lines = [ln for ln in _tail(logfile, 40).splitlines() if ln.startswith("[")]
    return lines[-1][:100] if lines else "(no progress line yet)"


def _tail(path: Path, n: int = 20) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            f.seek(max(f.tell() - 64 * 1024, 0))
            return "\n".join(f.read().decode("utf-8", "replace").splitlines()[-n:])
    except OSError:
        return ""


# -- run ------------------------------------------------------------------------------------------
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie child of ours is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def _kill_group(pid: int, timeout: float) -> bool:
    """SIGTERM to ``pid``'s process group (its own, started with a new session), SIGKILL after
    ``timeout`` s; returns whether it ended."""
    def send(sig):
        try:
            os.killpg(pid, sig)
        except ProcessLookupError:
            pass
        except PermissionError:
            os.kill(pid, sig)

    send(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        _reap(pid)
        if not _alive(pid):
            return True
        time.sleep(0.1)
    log.warning("PID %d did not end %g s after SIGTERM: SIGKILL", pid, timeout)
    send(signal.SIGKILL)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        _reap(pid)
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return False


def _reap(pid: int):
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        pass


def heartbeat_on(port: int = OFFBOARD_PORT, timeout: float = 5.0) -> bool:
    """Whether a MAVLink HEARTBEAT from an autopilot arrives on UDP 127.0.0.1:``port`` within
    ``timeout`` s (raw socket: MAVLink 1 or 2 frame with message id 0)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            log.debug("cannot listen on %d (%s)", port, e)
            return False
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            s.settimeout(min(left, 0.5))
            try:
                data, _ = s.recvfrom(2048)
            except socket.timeout:
                continue
            i = 0
            while i < len(data):
                if data[i] == 0xFD and i + 10 <= len(data):  # v2: magic len incf cmpf seq sys comp id(3)
                    if data[i + 7:i + 10] == b"\x00\x00\x00":
                        return True
                    i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
                elif data[i] == 0xFE and i + 6 <= len(data):  # v1: magic len seq sys comp id
                    if data[i + 5] == 0:
                        return True
                    i += 8 + data[i + 1]
                else:
                    i += 1
    finally:
        s.close()


class SitlProcess:
    """One PX4 SITL SIH instance of the build in ``px4_dir``. The constructor does no I/O.

    ``start(timeout)`` / ``stop(timeout)`` / ``running`` / ``pid``; the PID file and the log are
    ``build/px4_sitl_sih/rootfs/px4.pid`` and ``px4.log`` (kept after ``stop``). Works as a
    context manager (start, then stop)."""

    def __init__(self, px4_dir, speed_factor: Optional[float] = None, extra_env: Optional[dict] = None,
                 instance: int = 0):
        if not (isinstance(instance, int) and 0 <= instance <= 9):
            raise ValueError(f"instance must be an int in 0..9, got {instance!r}")
        self.px4 = Path(px4_dir).resolve()
        self.instance = instance
        self.build_dir = self.px4 / "build" / TARGET
        # PX4 runs instance 0 in rootfs/, instance i > 0 in rootfs/<i>/ (its own parameters, log, PID file)
        self.rootfs = self.build_dir / "rootfs" if instance == 0 else self.build_dir / "rootfs" / str(instance)
        self.binary = self.build_dir / "bin" / "px4"
        self.pidfile = self.rootfs / "px4.pid"
        self.logfile = self.rootfs / "px4.log"
        # PX4's onboard/API link of instance i sends to 14540 + i (px4-rc.mavlink)
        self.offboard_port = OFFBOARD_PORT + instance
        self.url = f"udpin:127.0.0.1:{self.offboard_port}"
        if speed_factor is not None and not speed_factor > 0:
            raise ValueError(f"speed_factor must be > 0, got {speed_factor}")
        self.speed_factor = speed_factor
        self.extra_env = dict(extra_env or {})
        self._proc: Optional[subprocess.Popen] = None

    @property
    def built(self) -> bool:
        return self.binary.exists() and (self.build_dir / "rootfs").is_dir()

    @property
    def pid(self) -> Optional[int]:
        try:
            return int(self.pidfile.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return None

    @property
    def running(self) -> bool:
        pid = self.pid
        if pid is None:
            return False
        _reap(pid)
        if not _alive(pid):
            return False
        try:  # the PID file may be stale and the number reused: check it is a px4
            return "px4" in Path(f"/proc/{pid}/cmdline").read_bytes().decode("utf-8", "replace")
        except OSError:
            return True

    def env(self) -> dict:
        env = dict(os.environ, **ENV, **self.extra_env)
        if self.speed_factor is not None:
            env["PX4_SIM_SPEED_FACTOR"] = f"{self.speed_factor:g}"
        return env

    def start(self, timeout: float = 60.0, wait_heartbeat: bool = True) -> "SitlProcess":
        """A fresh vehicle: start ``bin/px4 -d`` and wait up to ``timeout`` s for it to be ready."""
        if not self.built:
            raise SitlError(f"no SITL build in {self.build_dir} (python -m px4_bridge.sitl build --px4 {self.px4})")
        if self.running:
            raise SitlError(f"PX4 SITL already running (PID {self.pid}, {self.pidfile}); stop it first")
        self.rootfs.mkdir(parents=True, exist_ok=True)
        for name in FRESH:
            p = self.rootfs / name
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists():
                p.unlink()
        if self.logfile.exists():  # keep the previous run's log next to it
            os.replace(self.logfile, self.logfile.with_suffix(".log.1"))
        env = self.env()
        cmd = [str(self.binary), "-d"] + (["-i", str(self.instance)] if self.instance else [])
        log.info("starting PX4 SITL SIH (%s%s), instance %d (offboard link -> %s) in %s",
                 " ".join(f"{k}={v}" for k, v in {**ENV, **self.extra_env}.items()),
                 f" PX4_SIM_SPEED_FACTOR={env['PX4_SIM_SPEED_FACTOR']}" if "PX4_SIM_SPEED_FACTOR" in env else "",
                 self.instance, self.url, self.rootfs)
        t0 = time.monotonic()
        with open(self.logfile, "wb") as out:
            self._proc = subprocess.Popen(cmd, cwd=self.rootfs, env=env, stdin=subprocess.DEVNULL,
                                          stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.pidfile.write_text(f"{self._proc.pid}\n")
        try:
            self._wait_ready(t0, timeout, wait_heartbeat)
        except BaseException:
            log.error("PX4 did not come up; log tail:\n%s", _tail(self.logfile, 30))
            self.stop()
            raise
        log.info("PX4 SITL ready in %.1f s (PID %d, log %s)", time.monotonic() - t0, self._proc.pid, self.logfile)
        if self.onboard_built:
            try:
                self.start_onboard()
            except BaseException:
                self.stop()
                raise
        return self

    @property
    def onboard_built(self) -> bool:
        """Whether this build has the metatune_onboard module (``build --onboard``)."""
        return (self.build_dir / "bin" / "px4-metatune_onboard").exists()

    def start_onboard(self, timeout: float = 10.0):
        """``metatune_onboard start`` in the running PX4 (its client command, this instance). The
        module stays IDLE, publishing nothing to PX4, until a companion streams to it; a
        companion-mode flight does not notice it."""
        cmd = [str(self.build_dir / "bin" / "px4-metatune_onboard"), "--instance", str(self.instance), "start"]
        res = subprocess.run(cmd, cwd=self.rootfs, capture_output=True, text=True, timeout=timeout)
        out = (res.stdout + res.stderr).strip()
        if res.returncode != 0 and "already running" not in out:
            raise SitlError(f"metatune_onboard did not start ({res.returncode}): {out[-500:]}")
        log.info("metatune_onboard started in PX4 instance %d", self.instance)

    def _wait_ready(self, t0: float, timeout: float, wait_heartbeat: bool):
        deadline = t0 + timeout
        while READY_TEXT not in _tail(self.logfile, 400):
            if self._proc.poll() is not None:
                raise SitlError(f"PX4 exited with {self._proc.returncode} while starting (log {self.logfile})")
            if time.monotonic() > deadline:
                raise SitlError(f"PX4 not ready after {timeout:g} s (no '{READY_TEXT}' in {self.logfile})")
            time.sleep(0.2)
        if wait_heartbeat and not heartbeat_on(self.offboard_port, max(deadline - time.monotonic(), 1.0)):
            raise SitlError(f"no HEARTBEAT on udp 127.0.0.1:{self.offboard_port} within {timeout:g} s of the start "
                            f"(port in use by another listener?)")

    def stop(self, timeout: float = 10.0) -> bool:
        """SIGTERM (its process group), SIGKILL after ``timeout`` s; the log is kept. Returns
        whether a process was stopped."""
        pid = self._proc.pid if self._proc is not None else self.pid
        if pid is None or not (self._proc is not None and self._proc.poll() is None or self.running):
            log.info("PX4 SITL not running")
            self._clear_pid()
            return False
        log.info("stopping PX4 SITL (PID %d)", pid)
        ended = _kill_group(pid, timeout)
        if self._proc is not None:
            try:
                self._proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
            self._proc = None
        if not ended:
            raise SitlError(f"PX4 SITL (PID {pid}) did not end after SIGKILL")
        self._clear_pid()
        log.info("PX4 SITL stopped; log kept: %s", self.logfile)
        return True

    def _clear_pid(self):
        try:
            self.pidfile.unlink()
        except FileNotFoundError:
            pass

    def status(self) -> dict:
        return {"px4": str(self.px4), "instance": self.instance, "url": self.url, "built": self.built, "running": self.running, "pid": self.pid,
                "log": str(self.logfile), "log_tail": _tail(self.logfile, 10)}

    def log_text(self) -> str:
        try:
            return self.logfile.read_text(errors="replace")
        except OSError:
            return ""

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


# -- command line ---------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m px4_bridge.sitl", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Check out, build, start and stop a real PX4 v1.16.0 SITL (SIH quad-X, no external "
                    "simulator) on 127.0.0.1.",
        epilog="examples:\n"
               "  python -m px4_bridge.sitl checkout --px4 ~/px4/PX4 --mirrors <mirrors>\n"
               "      (<mirrors>: bare mirrors, made once with\n"
               f"       {MIRROR_RECIPE};\n"
               "       the checkout shares their objects (git clone --shared): keep the mirrors where they are)\n"
               "      (with internet: git clone --recursive -b v1.16.0 https://github.com/PX4/PX4-Autopilot ~/px4/PX4)\n"
               "  python -m px4_bridge.sitl build --px4 ~/px4/PX4 -j2\n"
               "  python -m px4_bridge.sitl start --px4 ~/px4/PX4 [--speed-factor 0.5]\n"
               "  python -m px4_bridge.sitl status --px4 ~/px4/PX4\n"
               "  python -m px4_bridge.sitl stop --px4 ~/px4/PX4\n"
               "Then fly: the bridge's default URL udpin:127.0.0.1:14540 is PX4's offboard link.")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, instance=False):
        p.add_argument("--px4", required=True, help="the PX4-Autopilot checkout (e.g. ~/px4/PX4)")
        if instance:
            p.add_argument("-i", "--instance", type=int, default=0,
                           help="PX4 instance 0..9 (default 0): its offboard link sends to UDP 14540 + i, it runs in "
                                "rootfs/ (0) or rootfs/<i>/; another instance on the same machine does not clash")
        return p

    p = common(sub.add_parser("checkout", help="PX4 v1.16.0 + the submodules SITL needs, from local mirrors"))
    p.add_argument("--mirrors", default=None,
                   help=f"folder with <owner>+<name>/repo bare mirrors (git clone --mirror) of "
                        f"{', '.join(MIRRORS.values())} (default ${MIRRORS_ENV}); the checkout shares their objects "
                        f"(git clone --shared), so it breaks if the mirrors move or are deleted")
    p.add_argument("--timeout", type=float, default=1800.0, help="s per git step (default 1800)")
    p = common(sub.add_parser("build", help="apply the SITL patch, make px4_sitl_sih"))
    p.add_argument("-j", "--jobs", type=int, default=2, help="make -j (default 2)")
    p.add_argument("--venv", default=None, help="venv for PX4's Python build deps (default <px4>/../px4-build-venv)")
    p.add_argument("--timeout", type=float, default=3600.0, help="s for the whole build (default 3600)")
    p.add_argument("--nice", type=int, default=15, help="nice level of make (default 15; 0: none)")
    p.add_argument("--onboard", default=None, metavar="ARTEFACT",
                   help="also build the metatune_onboard module flying this artefact's loop (backend.mode=onboard)")
    p = common(sub.add_parser("start", help="start a fresh SIH quad-X and wait until it is ready"), True)
    p.add_argument("--speed-factor", type=float, default=None,
                   help="PX4_SIM_SPEED_FACTOR (lockstep; give the bridge the same time_scale)")
    p.add_argument("--timeout", type=float, default=60.0, help="s to wait for ready (default 60)")
    p = common(sub.add_parser("stop", help="stop it (SIGTERM, then SIGKILL); the log is kept"), True)
    p.add_argument("--timeout", type=float, default=10.0, help="s between SIGTERM and SIGKILL (default 10)")
    common(sub.add_parser("status", help="running or not, PID, log tail"), True)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if a.cmd == "checkout":
            checkout(a.px4, a.mirrors, a.timeout)
        elif a.cmd == "build":
            build(a.px4, a.venv, a.jobs, a.timeout, a.nice, a.onboard)
        elif a.cmd == "start":
            SitlProcess(a.px4, a.speed_factor, instance=a.instance).start(a.timeout)
        elif a.cmd == "stop":
            SitlProcess(a.px4, instance=a.instance).stop(a.timeout)
        else:
            st = SitlProcess(a.px4, instance=a.instance).status()
            log.info("PX4 SITL %s instance %d: built=%s running=%s pid=%s url=%s log=%s", st["px4"], st["instance"],
                     st["built"], st["running"], st["pid"], st["url"], st["log"])
            if st["log_tail"]:
                log.info("log tail:\n%s", st["log_tail"])
            return 0 if st["running"] else 3
    except (SitlError, ValueError) as e:
        log.error("%s", e)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
