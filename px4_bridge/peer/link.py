"""The peer's UDP endpoint: MAVLink 2 over loopback only, with optional loss, delay, reordering.

Bound to ``127.0.0.1:local_port`` and sending to ``127.0.0.1:remote_port`` (PX4's offboard
link: it listens on 14580 and sends to 14540), then to whoever last wrote to it, as PX4
does; any address other than 127.0.0.1 is refused, both when configured and when a packet
arrives. Faults, for tests, are applied per message in both directions: ``loss``
(probability), ``delay`` (s) and ``jitter`` (extra uniform delay in [0, jitter] s, which
reorders packets); ``mute_downlink`` / ``mute_uplink`` drop everything one way. Every
(direction, message type) draws its losses from its own RNG seeded from ``seed``, and the
jitter from another, so whether the k-th PARAM_SET is lost depends only on ``seed`` and k,
never on how much telemetry the timing of the run let through before it. :meth:`drop`
removes chosen messages exactly (e.g. "the first PARAM_SET of MC_ROLL_P"; from the command
line ``--drop out,PARAM_VALUE,skip=1,param_id=MC_ROLLRATE_P``: :meth:`drop_spec`), for tests
that must not depend on chance at all; each message a rule drops is logged. Times are vehicle seconds of the peer's clock.
"""
from __future__ import annotations

import heapq
import logging
import random
import socket

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

HOST = "127.0.0.1"


class PeerEndpoint:
    def __init__(self, remote_port: int, local_port: int = 0, *, loss: float = 0.0, delay: float = 0.0,
                 jitter: float = 0.0, seed: int = 0, sysid: int = 1, compid: int = 1, host: str = HOST):
        if host != HOST:
            raise ValueError(f"the peer only speaks on {HOST}, got host {host!r}")
        if not 0.0 <= loss < 1.0 or delay < 0 or jitter < 0:
            raise ValueError(f"need 0 <= loss < 1, delay >= 0, jitter >= 0; got {loss}, {delay}, {jitter}")
        for name, port in (("remote_port", remote_port), ("local_port", local_port)):
            if not (isinstance(port, int) and 0 <= port < 65536) or (name == "remote_port" and port == 0):
                raise ValueError(f"{name} must be a UDP port number, got {port!r}")
        self.loss, self.delay, self.jitter, self.seed = loss, delay, jitter, seed
        self.rng = random.Random(f"{seed}/jitter")
        self._loss_rngs = {}
        self.rules = []
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, local_port))
        self.sock.setblocking(False)
        self.dest = (HOST, remote_port)
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True
        self._in, self._out, self._n = [], [], 0
        self.mute_downlink = self.mute_uplink = False
        self.stats = {"sent": 0, "received": 0, "dropped_out": 0, "dropped_in": 0, "foreign": 0, "dropped_rule": 0}

    def drop_spec(self, spec: str):
        """:meth:`drop` from a command-line ``spec`` (:meth:`check_drop_spec`)."""
        direction, msg_type, count, skip, fields = self.check_drop_spec(spec)
        self.drop(direction, msg_type, count, skip, **fields)

    @staticmethod
    def check_drop_spec(spec: str) -> tuple:
        """``(direction, type, count, skip, fields)`` of ``spec`` =
        ``DIR,TYPE[,skip=N][,count=N][,FIELD=VALUE...]``, e.g. ``out,PARAM_VALUE,skip=1,param_id=MC_ROLLRATE_P``
        (the first PARAM_VALUE of that name after one goes through); a VALUE that reads as a
        number is compared as one. ``ValueError`` naming the spec."""
        parts = [p.strip() for p in str(spec).split(",")]
        if len(parts) < 2 or not all("=" in p for p in parts[2:]):
            raise ValueError(f"--drop takes DIR,TYPE[,skip=N][,count=N][,FIELD=VALUE...], got {spec!r}")
        kw = {}
        for p in parts[2:]:
            k, v = p.split("=", 1)
            kw[k] = _number(v)
        count, skip = kw.pop("count", 1), kw.pop("skip", 0)
        if not (isinstance(count, int) and count >= 1 and isinstance(skip, int) and skip >= 0):
            raise ValueError(f"--drop: count must be an integer >= 1 and skip >= 0, got {spec!r}")
        if parts[0] not in ("in", "out") or not parts[1]:
            raise ValueError(f"--drop: DIR must be in or out and TYPE a message type, got {spec!r}")
        return parts[0], parts[1], count, skip, kw

    def drop(self, direction: str, msg_type: str, count: int = 1, skip: int = 0, **fields):
        """Drop ``count`` messages of ``msg_type`` going ``direction`` ("in": from the companion,
        "out": to it) whose ``fields`` match (e.g. ``param_id="MC_ROLL_P"``), after letting
        ``skip`` matching ones through."""
        if direction not in ("in", "out"):
            raise ValueError(f"direction must be 'in' or 'out', got {direction!r}")
        self.rules.append({"dir": direction, "type": msg_type.upper(), "fields": fields, "skip": int(skip),
                           "count": int(count), "dropped": 0})

    def _ruled(self, direction: str, msg) -> bool:
        for r in self.rules:
            if r["dir"] != direction or r["type"] != msg.get_type() or r["dropped"] >= r["count"]:
                continue
            if all(_field(msg, k) == v for k, v in r["fields"].items()):
                if r["skip"] > 0:
                    r["skip"] -= 1
                    return False
                r["dropped"] += 1
                self.stats["dropped_rule"] += 1
                log.info("peer: dropped %s %s %s (rule %d of %d)", "to the companion" if direction == "out" else
                         "from the companion", msg.get_type(), " ".join(f"{k}={v}" for k, v in r["fields"].items()),
                         r["dropped"], r["count"])
                return True
        return False

    def _lost(self, direction: str, mtype: str) -> bool:
        if not self.loss:
            return False
        rng = self._loss_rngs.get((direction, mtype))
        if rng is None:
            rng = self._loss_rngs[direction, mtype] = random.Random(f"{self.seed}/{direction}/{mtype}")
        return rng.random() < self.loss

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def _lag(self) -> float:
        return self.delay + (self.rng.uniform(0.0, self.jitter) if self.jitter else 0.0)

    def send(self, msg, now: float):
        """Queue ``msg`` (a pymavlink message object) for sending."""
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256  # pack() leaves it to send(); a lost packet leaves a gap
        if self.mute_downlink or self._ruled("out", msg) or self._lost("out", msg.get_type()):
            self.stats["dropped_out"] += 1
            return
        self._n += 1
        heapq.heappush(self._out, (now + self._lag(), self._n, buf))

    def send_raw(self, frame: bytes, msg_type: str, now: float):
        """Queue an already framed packet (a type pymavlink cannot encode) of ``msg_type``."""
        self.enc.seq = (self.enc.seq + 1) % 256
        if self.mute_downlink or self._lost("out", msg_type):
            self.stats["dropped_out"] += 1
            return
        self._n += 1
        heapq.heappush(self._out, (now + self._lag(), self._n, frame))

    def poll(self, now: float) -> list:
        """Read every waiting datagram, apply the faults, return the messages now due."""
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a later recv
                break
            if addr[0] != HOST:
                self.stats["foreign"] += 1
                continue
            try:
                got = self.dec.parse_buffer(data)
            except mavlink.MAVError as e:
                log.debug("bad packet: %s", e)
                continue
            kept = 0
            for m in got or ():
                if m.get_type() == "BAD_DATA":
                    continue
                if self.mute_uplink or self._ruled("in", m) or self._lost("in", m.get_type()):
                    self.stats["dropped_in"] += 1
                    continue
                kept += 1
                self._n += 1
                heapq.heappush(self._in, (now + self._lag(), self._n, m))
            if kept:
                self.dest = addr  # answer whoever writes to us, like PX4
        msgs = []
        while self._in and self._in[0][0] <= now:
            msgs.append(heapq.heappop(self._in)[2])
            self.stats["received"] += 1
        return msgs

    def flush(self, now: float):
        while self._out and self._out[0][0] <= now:
            data = heapq.heappop(self._out)[2]
            try:
                self.sock.sendto(data, self.dest)
                self.stats["sent"] += 1
            except OSError:
                self.stats["dropped_out"] += 1

    def close(self):
        self.sock.close()


def _number(v: str):
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return v


def _field(msg, name: str):
    v = getattr(msg, name, None)
    if isinstance(v, (bytes, bytearray)):
        v = v.decode(errors="replace")
    return v.rstrip("\x00") if isinstance(v, str) else v
