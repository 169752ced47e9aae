"""The peer's UDP endpoint: MAVLink 2 over loopback only, with optional loss, delay, reordering.

Bound to ``127.0.0.1:local_port`` and sending to ``127.0.0.1:remote_port`` (PX4's offboard
link: it listens on 14580 and sends to 14540), then to whoever last wrote to it, as PX4
does; any address other than 127.0.0.1 is refused, both when configured and when a packet
arrives. Faults, for tests, are applied per datagram in both directions from a seeded RNG:
``loss`` (probability), ``delay`` (s) and ``jitter`` (extra uniform delay in [0, jitter] s,
which reorders packets); ``mute_downlink`` / ``mute_uplink`` drop everything one way.
Times are vehicle seconds of the peer's clock.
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
        self.loss, self.delay, self.jitter = loss, delay, jitter
        self.rng = random.Random(seed)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, local_port))
        self.sock.setblocking(False)
        self.dest = (HOST, remote_port)
        self.enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True
        self._in, self._out, self._n = [], [], 0
        self.mute_downlink = self.mute_uplink = False
        self.stats = {"sent": 0, "received": 0, "dropped_out": 0, "dropped_in": 0, "foreign": 0}

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def _lag(self) -> float:
        return self.delay + (self.rng.uniform(0.0, self.jitter) if self.jitter else 0.0)

    def send(self, msg, now: float):
        """Queue ``msg`` (a pymavlink message object) for sending."""
        buf = msg.pack(self.enc)
        self.enc.seq = (self.enc.seq + 1) % 256  # pack() leaves it to send(); a lost packet leaves a gap
        if self.mute_downlink or (self.loss and self.rng.random() < self.loss):
            self.stats["dropped_out"] += 1
            return
        self._n += 1
        heapq.heappush(self._out, (now + self._lag(), self._n, buf))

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
            if self.mute_uplink or (self.loss and self.rng.random() < self.loss):
                self.stats["dropped_in"] += 1
                continue
            self.dest = addr  # answer whoever writes to us, like PX4
            self._n += 1
            heapq.heappush(self._in, (now + self._lag(), self._n, data))
        msgs = []
        while self._in and self._in[0][0] <= now:
            data = heapq.heappop(self._in)[2]
            try:
                got = self.dec.parse_buffer(data)
            except mavlink.MAVError as e:
                log.debug("bad packet: %s", e)
                continue
            for m in got or ():
                if m.get_type() != "BAD_DATA":
                    self.stats["received"] += 1
                    msgs.append(m)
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
