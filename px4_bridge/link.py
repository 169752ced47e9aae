"""The MAVLink link to PX4 (pymavlink): handshake, GCS heartbeat, commands, telemetry.

``MavLink(url)`` only stores settings; :meth:`MavLink.connect` opens the connection,
starts a receive thread and a 1 Hz GCS heartbeat thread, and waits (with a timeout) for
the autopilot's HEARTBEAT. Every wait takes a timeout in vehicle seconds (see
``clock.py``) and raises :class:`LinkTimeout` when it runs out; nothing blocks forever.

PX4's offboard/API link sends to UDP 14540 on the companion's host, so the default URL
listens there (``udpin:127.0.0.1:14540``); any pymavlink URL works (``udpout:``, ``tcp:``,
a serial device for HIL). The link speaks MAVLink 2 (ODOMETRY has no MAVLink 1 form).

Decoding: on a UDP server URL (``udpin:``) the receive path reads the datagrams itself and,
with ``decode="used"`` (default), drops every packet whose message id is not in ``WANTED``
on its header (``keep_wanted``): PX4 sends ~520 messages/s of ~29 types, the bridge reads
~7 of them. Dropped packets are counted by type in ``counts``; ``decode="all"`` decodes
everything. Other URL kinds decode everything.

Threads: the receive thread parses under the I/O lock and updates the telemetry and the
tables of acks and parameters; every send goes through the same lock (pymavlink's
connection objects are not thread-safe). Waiters sleep on one condition variable.

One autopilot: the link locks onto the first autopilot HEARTBEAT's (sysid, compid) and, on
a UDP server URL (``udpin:``), onto the address it came from. Everything from any other
(sysid, compid) or address is dropped before it is used, and every send goes to the locked
address only (pymavlink's UDP server would otherwise send to every address it has heard
from); each stranger is logged once and counted in ``foreign``. Two autopilots that both
call themselves system 1 therefore never both get commands.
"""
from __future__ import annotations

import errno
import logging
import os
import socket
import threading
import time
from collections import defaultdict
from typing import Callable, Optional

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink picks its dialect module
from pymavlink import mavutil  # noqa: E402

from . import px4  # noqa: E402
from .clock import Clock  # noqa: E402
from .telemetry import StateSample, TruthFrame, from_lpn_att, from_odometry  # noqa: E402

log = logging.getLogger(__name__)

DEFAULT_URL = "udpin:127.0.0.1:14540"
if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
    mavutil.set_dialect(mavutil.current_dialect)  # imported earlier without MAVLINK20: switch to v2
M = mavutil.mavlink

MSG_IDS = {"HEARTBEAT": 0, "ATTITUDE": 30, "ATTITUDE_QUATERNION": 31, "LOCAL_POSITION_NED": 32,
           "GPS_GLOBAL_ORIGIN": 49, "ATTITUDE_TARGET": 83, "HIL_STATE_QUATERNION": 115,
           "EXTENDED_SYS_STATE": 245, "ODOMETRY": 331, "AUTOPILOT_VERSION": 148, "DEBUG_FLOAT_ARRAY": 350}

# The message types ``MavLink._handle`` uses; on a UDP server link (``udpin:``, PX4's offboard
# port) every other type is dropped on its header before pymavlink decodes it (``decode="used"``):
# PX4 v1.16 sends ~520 messages/s of ~29 types on that link, of which the bridge reads a
# handful, and decoding them all cost 9-16 % of a core in Python. Dropped types are still
# counted (``MavLink.counts``, from the header), so ``message_rates`` sees them.
WANTED = frozenset(MSG_IDS[n] for n in ("HEARTBEAT", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GPS_GLOBAL_ORIGIN",
                                        "HIL_STATE_QUATERNION", "EXTENDED_SYS_STATE", "ODOMETRY",
                                        "AUTOPILOT_VERSION", "DEBUG_FLOAT_ARRAY")) | frozenset(
    (22, 77, 253))  # PARAM_VALUE, COMMAND_ACK, STATUSTEXT


def keep_wanted(data: bytes, wanted=WANTED, skipped: Optional[dict] = None) -> bytes:
    """``data`` (one datagram of MAVLink 1/2 packets) without the packets whose message id is
    not in ``wanted``; ``skipped[msgid]`` counts those. Anything that does not parse as whole
    packets (garbage, a truncated packet) is passed on from there unchanged, for pymavlink's
    own parser to deal with. Returns ``data`` itself when nothing is dropped."""
    n, i, keep, dropped = len(data), 0, [], False
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 10 <= n:
            size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        elif magic == 0xFE and i + 6 <= n:
            size, msgid = 8 + data[i + 1], data[i + 5]
        else:
            break
        if i + size > n:
            break
        if msgid in wanted:
            keep.append(data[i:i + size])
        else:
            dropped = True
            if skipped is not None:
                skipped[msgid] = skipped.get(msgid, 0) + 1
        i += size
    if not dropped:
        return data
    if i < n:
        keep.append(data[i:])
    return b"".join(keep)


class LinkError(RuntimeError):
    """The vehicle refused or the link failed."""


class LinkTimeout(LinkError, TimeoutError):
    """A wait ran out of time."""


class VehicleStuck(LinkError):
    """The vehicle is still armed (landing, or failed safe) when a flight is to start and did not
    disarm within its wait: a SITL in that state is restarted by ``px4_bridge.hil``."""


class CommandFailed(LinkError):
    def __init__(self, command: int, result: Optional[int], what: str = ""):
        self.command, self.result = command, result
        super().__init__(f"command {what or command} answered with MAV_RESULT {result}")


class MavLink:
    """One MAVLink connection to one PX4 autopilot (see the module docstring)."""

    ACK_GRACE = 0.5  # s after an acked mode/arming change in which older HEARTBEATs are ignored

    def __init__(self, url: str = DEFAULT_URL, *, source_system: int = 255, source_component: int = 190,
                 heartbeat_hz: float = 1.0, clock: Optional[Clock] = None, estimate_source: str = "auto",
                 decode: str = "used"):
        if decode not in ("used", "all"):
            raise ValueError(f"decode must be 'used' or 'all', got {decode!r}")
        self.decode = decode
        if estimate_source not in ("auto", "odometry", "lpn+att"):
            raise ValueError(f"estimate_source must be auto, odometry or lpn+att, got {estimate_source!r}")
        if not heartbeat_hz > 0:
            raise ValueError(f"heartbeat_hz must be > 0, got {heartbeat_hz}")
        self.url, self.source_system, self.source_component = url, source_system, source_component
        self.heartbeat_period = 1.0 / heartbeat_hz
        self.clock = clock or Clock()
        self.estimate_source = estimate_source
        self.conn = None
        self.target_system = self.target_component = None
        self.peer_address = None              # (host, port) of the locked autopilot on a UDP server link
        self.foreign = {}                     # (address or None, sysid, compid) -> messages/datagrams ignored
        self._rx_address = None
        self._io = threading.Lock()
        self._cv = threading.Condition()
        self._stop = threading.Event()
        self._threads = []
        self._reset_state()

    def _reset_state(self):
        self.base_mode = self.custom_mode = 0
        self.armed = False
        self.landed_state = 0
        self.last_heartbeat = None            # bridge clock, s
        self.estimate: Optional[StateSample] = None
        self.truth: Optional[StateSample] = None
        self.truth_frame = TruthFrame()
        self.params = {}                      # name -> (value, bridge time, PARAM_VALUE count)
        self.acks = {}                        # command -> (result, bridge time, seq)
        self.counts = defaultdict(int)
        self._skipped = {}                    # msgid -> packets dropped undecoded since the last count
        self._seq = 0
        self._last = {}                       # latest raw message by type
        self._odom_t = None
        self._listeners = []
        self._acked_at = -float("inf")

    # -- lifecycle -----------------------------------------------------------------------
    def connect(self, timeout: float = 10.0) -> "MavLink":
        """Open the connection and wait up to ``timeout`` s for the autopilot's HEARTBEAT."""
        if self.conn is not None:
            return self
        self._reset_state()
        self.target_system = self.target_component = None  # found again from the first HEARTBEAT
        self.peer_address, self._rx_address, self.foreign = None, None, {}
        self._stop.clear()
        self.conn = mavutil.mavlink_connection(self.url, source_system=self.source_system,
                                               source_component=self.source_component, autoreconnect=False)
        self._filter_udp(self.conn)
        for fn, name in ((self._rx_loop, "mavlink-rx"), (self._heartbeat_loop, "gcs-heartbeat")):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        try:
            self.wait_for(lambda: self.target_system, timeout, "autopilot HEARTBEAT on " + self.url)
        except BaseException:
            self.close()
            raise
        log.info("connected to system %d component %d on %s (mode %s, %s)", self.target_system,
                 self.target_component, self.url, self.mode_name, "armed" if self.armed else "disarmed")
        return self

    def _filter_udp(self, conn):
        """On a UDP server connection, read datagrams ourselves: once locked, drop those from
        any address but the autopilot's before pymavlink parses them, and keep the send list
        (``conn.clients``) to that address alone."""
        if not (isinstance(conn, mavutil.mavudp) and conn.udp_server):
            return

        def recv(n=None):
            try:
                data, addr = conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
            except socket.error as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    return ""
                raise
            if self.peer_address is not None and addr != self.peer_address:
                self._note_foreign(addr, None, None)
                return ""
            self._rx_address = addr
            if self.decode == "used":
                data = keep_wanted(data, WANTED, self._skipped)
                if self._skipped:
                    self._count_skipped()
            if self.peer_address is None or addr == self.peer_address:
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
            return data

        conn.recv = recv

    def _count_skipped(self):
        with self._cv:
            for msgid, k in self._skipped.items():
                cls = M.mavlink_map.get(msgid)
                self.counts[cls.msgname if cls is not None else f"MSG_{msgid}"] += k
            self._skipped.clear()

    def _note_foreign(self, addr, sysid, compid):
        key = (addr, sysid, compid)
        n = self.foreign.get(key, 0)
        self.foreign[key] = n + 1
        if n == 0:
            who = (f"address {addr[0]}:{addr[1]}" if addr else "") + \
                  (f" system {sysid} component {compid}" if sysid is not None else "")
            log.warning("ignoring a second MAVLink source (%s): locked onto system %s component %s%s",
                        who.strip(), self.target_system, self.target_component,
                        f" at {self.peer_address[0]}:{self.peer_address[1]}" if self.peer_address else "")

    def close(self):
        """Stop both threads and close the connection (idempotent)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
            self.conn = None
        with self._cv:
            self._cv.notify_all()

    def __enter__(self):
        return self.connect()

    def __exit__(self, *exc):
        self.close()

    @property
    def connected(self) -> bool:
        return self.conn is not None and self.target_system is not None

    # -- threads ---------------------------------------------------------------------------
    def _rx_loop(self):
        conn = self.conn
        while not self._stop.is_set():
            try:
                if not conn.select(0.05):
                    continue
                while True:
                    with self._io:
                        msg = conn.recv_match(blocking=False)
                    if msg is None:
                        break
                    self._handle(msg)
            except (OSError, ValueError) as e:  # socket closed under us at shutdown
                if not self._stop.is_set():
                    log.warning("receive error: %s", e)
                    self._stop.wait(0.05)
            except Exception:  # one bad message must not end the telemetry (the loop would land)
                log.exception("error handling a MAVLink message")

    def _heartbeat_loop(self):
        while True:
            try:
                self.send("heartbeat", M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
            except (OSError, LinkError) as e:
                log.debug("heartbeat send failed: %s", e)
            if self.clock.wait(self._stop, self.heartbeat_period):
                return

    def _handle(self, msg):
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN_"):  # pymavlink gives these system 0
            return
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self.target_system is None:
            if mtype != "HEARTBEAT" or msg.type in (M.MAV_TYPE_GCS, M.MAV_TYPE_ONBOARD_CONTROLLER) \
                    or msg.autopilot == M.MAV_AUTOPILOT_INVALID:
                return
            with self._io:  # lock onto this autopilot (and its address on a UDP server link)
                self.target_system, self.target_component = sysid, compid
                if self._rx_address is not None and isinstance(self.conn, mavutil.mavudp):
                    self.peer_address = self._rx_address
                    self.conn.clients = {self.peer_address}
        elif (sysid, compid) != (self.target_system, self.target_component):
            self._note_foreign(None, sysid, compid)
            return
        now = self.clock.now()
        with self._cv:
            self.counts[mtype] += 1
            self._seq += 1
            self._last[mtype] = msg
            if mtype == "HEARTBEAT":
                if compid == self.target_component:
                    self.last_heartbeat = now
                    # a HEARTBEAT sent before an acked transition may arrive after its ack
                    if now - self._acked_at > self.ACK_GRACE:
                        self.base_mode, self.custom_mode = msg.base_mode, msg.custom_mode
                        self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            elif mtype == "COMMAND_ACK":
                self.acks[msg.command] = (msg.result, now, self._seq)
            elif mtype == "PARAM_VALUE":
                name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
                self.params[name] = (_param_value(msg), now, self._seq)
            elif mtype == "ODOMETRY":
                self._odom_t = now
                if self.estimate_source != "lpn+att" and _newer(msg.time_usec * 1e-6, self.estimate):
                    self.estimate = from_odometry(msg, now)
            elif mtype in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
                if self.estimate_source == "lpn+att" or (self.estimate_source == "auto" and (
                        self._odom_t is None or now - self._odom_t > 0.5)):
                    lpn, att = self._last.get("LOCAL_POSITION_NED"), self._last.get("ATTITUDE_QUATERNION")
                    if lpn is not None and att is not None and _newer(
                            max(lpn.time_boot_ms, att.time_boot_ms) * 1e-3, self.estimate):
                        self.estimate = from_lpn_att(lpn, att, now)
            elif mtype == "GPS_GLOBAL_ORIGIN":
                if self.truth_frame.how != "gps_global_origin":
                    self.truth_frame.set_origin(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            elif mtype == "HIL_STATE_QUATERNION":
                if self.truth_frame.ready and _newer(msg.time_usec * 1e-6, self.truth):
                    self.truth = self.truth_frame.sample(msg, now)
            elif mtype == "EXTENDED_SYS_STATE":
                self.landed_state = msg.landed_state
            elif mtype == "STATUSTEXT":
                log.info("PX4: %s", msg.text)
            listeners = list(self._listeners)
            self._cv.notify_all()
        for fn in listeners:
            fn(msg)

    # -- waiting ---------------------------------------------------------------------------
    def wait_for(self, predicate: Callable, timeout: float, what: str):
        """Block until ``predicate()`` (called under the state lock) returns something
        truthy, and return it; raise :class:`LinkTimeout` after ``timeout`` vehicle s."""
        deadline = self.clock.now() + timeout
        with self._cv:
            while True:
                value = predicate()
                if value:
                    return value
                left = deadline - self.clock.now()
                if left <= 0 or self._stop.is_set():
                    raise LinkTimeout(f"timed out after {timeout:.3g} s waiting for {what}")
                self._cv.wait(self.clock.wall(min(left, 0.1)))

    def add_listener(self, fn: Callable):
        """``fn(msg)`` on the receive thread for every message from the autopilot (keep it short)."""
        with self._cv:
            self._listeners.append(fn)

    def remove_listener(self, fn: Callable):
        with self._cv:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def wait_estimate(self, timeout: float = 2.0, newer_than: float = None) -> StateSample:
        t0 = self.clock.now() if newer_than is None else newer_than
        return self.wait_for(lambda: self.estimate if self.estimate and self.estimate.t_rx >= t0 else None,
                             timeout, "a state estimate (ODOMETRY or LOCAL_POSITION_NED + ATTITUDE_QUATERNION)")

    def estimate_age(self) -> float:
        e = self.estimate
        return float("inf") if e is None else self.clock.now() - e.t_rx

    def heartbeat_age(self) -> float:
        return float("inf") if self.last_heartbeat is None else self.clock.now() - self.last_heartbeat

    def message_rates(self, duration: float) -> dict:
        """Messages per vehicle second of each type, counted over ``duration`` s."""
        with self._cv:
            c0 = dict(self.counts)
        t0 = self.clock.now()
        self.clock.sleep(duration)
        dt = self.clock.now() - t0
        with self._cv:
            return {k: (v - c0.get(k, 0)) / dt for k, v in self.counts.items() if v - c0.get(k, 0) > 0}

    # -- sending ---------------------------------------------------------------------------
    def send(self, name: str, *args):
        """``conn.mav.<name>_send(*args)`` under the I/O lock."""
        if self.conn is None:
            raise LinkError("link is not connected")
        with self._io:
            if self.peer_address is not None:
                self.conn.clients = {self.peer_address}
            getattr(self.conn.mav, name + "_send")(*args)

    @property
    def mav(self):
        """pymavlink's encoder of this connection (``mav.<name>_encode``), for :meth:`send_message`."""
        if self.conn is None:
            raise LinkError("link is not connected")
        return self.conn.mav

    def send_message(self, msg):
        """Send an encoded pymavlink message (``link.mav.<name>_encode(...)``) under the I/O lock."""
        if self.conn is None:
            raise LinkError("link is not connected")
        with self._io:
            if self.peer_address is not None:
                self.conn.clients = {self.peer_address}
            self.conn.mav.send(msg)

    def time_boot_ms(self) -> int:
        return int(self.clock.now() * 1e3) & 0xFFFFFFFF

    def command_long(self, command: int, params=(), *, timeout: float = 1.0, retries: int = 3,
                     accept=(0,), what: str = "") -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK, resending (confirmation + 1) on
        timeout; IN_PROGRESS keeps waiting. Returns the MAV_RESULT, raises
        :class:`CommandFailed` if it is not in ``accept`` and :class:`LinkTimeout` if no
        ack came after ``retries`` + 1 tries."""
        p = (list(params) + [0.0] * 7)[:7]
        for attempt in range(retries + 1):
            with self._cv:
                seq0 = self._seq
            self.send("command_long", self.target_system, self.target_component, command, attempt, *p)
            try:
                result = self.wait_for(lambda: self._ack_after(command, seq0), timeout, f"COMMAND_ACK {command}")
            except LinkTimeout:
                log.debug("no ack for command %s (try %d/%d)", what or command, attempt + 1, retries + 1)
                continue
            if result[0] in accept:
                return result[0]
            raise CommandFailed(command, result[0], what)
        raise LinkTimeout(f"no COMMAND_ACK for {what or command} after {retries + 1} tries of {timeout:.3g} s")

    def _ack_after(self, command, seq0):
        a = self.acks.get(command)
        if a is None or a[2] <= seq0 or a[0] == M.MAV_RESULT_IN_PROGRESS:
            return None
        return a

    def set_message_interval(self, message: str, rate_hz: float, *, timeout: float = 1.0, retries: int = 3):
        """MAV_CMD_SET_MESSAGE_INTERVAL; ``rate_hz`` > 0, 0 for PX4's default, < 0 to stop it."""
        interval = -1.0 if rate_hz < 0 else (0.0 if rate_hz == 0 else 1e6 / rate_hz)
        self.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, (MSG_IDS[message], interval), timeout=timeout,
                          retries=retries, what=f"SET_MESSAGE_INTERVAL({message}, {rate_hz} Hz)")

    def request_message(self, message: str, *, timeout: float = 1.0, retries: int = 2):
        self.command_long(M.MAV_CMD_REQUEST_MESSAGE, (MSG_IDS[message],), timeout=timeout, retries=retries,
                          what=f"REQUEST_MESSAGE({message})")

    # -- modes and arming -------------------------------------------------------------------
    @property
    def mode(self) -> tuple:
        return px4.unpack_custom_mode(self.custom_mode)

    @property
    def mode_name(self) -> str:
        return px4.mode_name(*self.mode)

    def set_mode(self, name: str, *, timeout: float = 1.0, retries: int = 3):
        """MAV_CMD_DO_SET_MODE(base 1, main, sub) for a PX4 mode name, e.g. ``"OFFBOARD"``."""
        if name not in px4.MODE_BY_NAME:
            raise ValueError(f"mode must be one of {sorted(px4.MODE_BY_NAME)}, got {name!r}")
        main, sub = px4.MODE_BY_NAME[name]
        self.command_long(M.MAV_CMD_DO_SET_MODE, (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub),
                          timeout=timeout, retries=retries, what=f"DO_SET_MODE({name})")
        # PX4 acks ACCEPTED after the transition is made; the next HEARTBEAT (≤ 1 s) confirms
        with self._cv:
            self.custom_mode, self._acked_at = px4.pack_custom_mode(main, sub), self.clock.now()
            self._cv.notify_all()

    def wait_mode(self, name: str, timeout: float = 2.0):
        self.wait_for(lambda: self.mode_name == name, timeout, f"mode {name} in HEARTBEAT")

    def arm(self, *, timeout: float = 1.0, retries: int = 3):
        self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout=timeout, retries=retries, what="ARM")
        self._set_armed(True)

    def disarm(self, *, force: bool = False, timeout: float = 1.0, retries: int = 3):
        self.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0 if force else 0.0), timeout=timeout,
                          retries=retries, what="DISARM")
        self._set_armed(False)

    def _set_armed(self, armed: bool):
        with self._cv:  # as for modes: the ack follows the transition, the next HEARTBEAT confirms it
            self.armed, self._acked_at = armed, self.clock.now()
            self._cv.notify_all()

    def wait_armed(self, armed: bool = True, timeout: float = 2.0):
        self.wait_for(lambda: self.armed == armed or None, timeout, "armed" if armed else "disarmed")

    # -- setpoints ----------------------------------------------------------------------------
    def send_attitude_target(self, type_mask: int, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), thrust: float = 0.0):
        """SET_ATTITUDE_TARGET: ``q`` (w, x, y, z) body FRD -> NED, ``rates`` body FRD rad/s,
        ``thrust`` normalised collective 0..1 (see ``params.thrust_to_normalised``)."""
        self.send("set_attitude_target", self.time_boot_ms(), self.target_system, self.target_component,
                  int(type_mask), [float(c) for c in q], float(rates[0]), float(rates[1]), float(rates[2]),
                  float(thrust))

    def send_position_target(self, p, v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), yaw: float = 0.0,
                             type_mask: int = 0b0000_1100_0000_0000):
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (m, m/s, m/s², rad); the
        default mask uses position, velocity, acceleration and yaw (ignores yaw rate)."""
        self.send("set_position_target_local_ned", self.time_boot_ms(), self.target_system, self.target_component,
                  M.MAV_FRAME_LOCAL_NED, int(type_mask), *map(float, p), *map(float, v), *map(float, a),
                  float(yaw), 0.0)


def _newer(t_vehicle: float, current: Optional[StateSample]) -> bool:
    """Whether a sample valid at ``t_vehicle`` s may replace ``current``: a reordered (older)
    packet must not, but a vehicle clock that jumped back by over 1 s (reboot) may."""
    return current is None or t_vehicle >= current.t_vehicle or t_vehicle < current.t_vehicle - 1.0


def _param_value(msg) -> float:
    """PARAM_VALUE's value; PX4 encodes integer parameters bytewise in the float field."""
    if msg.param_type in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_UINT32, M.MAV_PARAM_TYPE_INT16,
                          M.MAV_PARAM_TYPE_UINT16, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT8):
        import struct
        return float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
    return float(msg.param_value)


class SetpointStreamer:
    """Sends ``fn()``'s setpoint (a callable doing the send) at ``rate_hz`` from a thread.

    Used to keep the offboard signal alive where the control loop is not running (before
    OFFBOARD is entered, while a mode change is pending); ``stop`` joins the thread.
    """

    def __init__(self, link: MavLink, fn: Callable[[], None], rate_hz: float = 50.0):
        if not rate_hz >= 2.0:
            raise ValueError(f"rate_hz must be >= 2 (PX4's offboard minimum), got {rate_hz}")
        self.link, self.fn, self.period = link, fn, 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = None
        self.sent = 0

    def start(self) -> "SetpointStreamer":
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="setpoint-streamer", daemon=True)
        self._thread.start()
        return self

    def _run(self):
        clock = self.link.clock
        t = clock.now()
        while not self._stop.is_set():
            try:
                self.fn()
                self.sent += 1
            except (OSError, LinkError) as e:
                log.warning("setpoint send failed: %s", e)
            t += self.period
            if clock.wait(self._stop, t - clock.now()):
                return

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
