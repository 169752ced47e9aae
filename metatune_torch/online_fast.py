"""The flown observer + controller step in float64 numpy: the same maths, without torch's
per-op dispatch cost.

A companion computer runs one vehicle (B = 1) at the control rate, where the torch modules
spend nearly all of their ~1 ms per tick in dispatch and small-tensor allocation, not in
arithmetic (about 200 tiny kernels per tick). :class:`FastLoop` evaluates exactly the maps of
``ExtendedStateObserver.step`` (incl. the nominal motor lag and the rotor-saturation model,
``allocation.mix_quad_x``), ``ExtendedStateObserver.predicted_measurement`` and
``GeometricController.step`` (incl. ``ControllerLimits``: drag feed-forward, thrust/tilt
limit, ``f ≥ 0``, the yaw-torque clamp), batched over B, in the same order of operations, so
it agrees with them to round-off (``tests/test_online_fast.py`` checks 1e-12 on random
states, saturated and unsaturated). It is forward-only (no VJP) and float64 on the CPU;
``OnlineController(engine="auto")`` uses it where those hold and falls back to the torch
modules otherwise (another dtype or device, or modules of other types).

Nothing here changes the model: the torch modules remain the definition; this is a second
evaluation of the same formulas for flight.
"""
from __future__ import annotations

import math

import numpy as np

from .controller import GeometricController
from .observer import ExtendedStateObserver

# so3._SERIES (A, B columns): Taylor coefficients in powers of θ² for θ² < so3._SMALL
from .so3 import _SERIES, _SMALL  # noqa: E402

_SER_A = tuple(row[0] for row in _SERIES)
_SER_B = tuple(row[1] for row in _SERIES)
# allocation._SX/_SY/_SZ: the quad-X sign rows
from .allocation import _SPREAD_FLOOR, _SX, _SY, _SZ  # noqa: E402

_SXa, _SYa, _SZa = (np.array(s, dtype=np.float64) for s in (_SX, _SY, _SZ))
_UP = _SZa > 0
_EYE = np.eye(3)


def supported(observer, controller) -> bool:
    """Whether :class:`FastLoop` reproduces these modules (the built-in types exactly)."""
    return type(observer) is ExtendedStateObserver and type(controller) is GeometricController


def _hat(w):
    """(B,3) -> (B,3,3) as ``so3.hat``."""
    B = w.shape[0]
    K = np.zeros((B, 3, 3))
    x, y, z = w[:, 0], w[:, 1], w[:, 2]
    K[:, 0, 1], K[:, 0, 2] = -z, y
    K[:, 1, 0], K[:, 1, 2] = z, -x
    K[:, 2, 0], K[:, 2, 1] = -y, x
    return K


def _vee_skew(M):
    """``vee(M − Mᵀ)`` (B,3) with vee = (M32, M13, M21), as ``so3.attitude_error`` builds it."""
    D = M - M.transpose(0, 2, 1)
    return np.stack((D[:, 2, 1], D[:, 0, 2], D[:, 1, 0]), axis=-1)


def exp_so3(phi):
    """``so3.exp_so3`` for (B,3): Rodrigues with the same Taylor series below θ² < 1e-2."""
    t2 = np.einsum("bi,bi->b", phi, phi)
    small = t2 < _SMALL
    A, Bc = np.empty_like(t2), np.empty_like(t2)
    if small.any():
        x = t2[small]
        a, b = _SER_A[-1], _SER_B[-1]
        for k in range(len(_SERIES) - 2, -1, -1):  # Horner as so3._coeffs (addcmul(C[k], ser, x))
            a, b = _SER_A[k] + a * x, _SER_B[k] + b * x
        A[small], Bc[small] = a, b
    big = ~small
    if big.any():
        t2b = t2[big]
        t = np.sqrt(t2b)
        A[big], Bc[big] = np.sin(t) / t, (1 - np.cos(t)) / t2b
    K = _hat(phi)
    return _EYE + A[:, None, None] * K + Bc[:, None, None] * (K @ K)


def _cross(a, b):
    return np.stack((a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), axis=-1)


def mix_quad_x(cmd, arm: float, k_yaw: float, t_max: float):
    """``allocation.mix_quad_x`` for (B,4) and a number ``t_max`` (N)."""
    f, tx, ty, tz = cmd[:, 0], cmd[:, 1], cmd[:, 2], cmd[:, 3]
    rp = (tx / (4 * arm))[:, None] * _SXa + (ty / (4 * arm))[:, None] * _SYa
    coll = (f / 4)[:, None]
    yaw = (tz / (4 * k_yaw))[:, None]
    spread = rp.max(-1, keepdims=True) - rp.min(-1, keepdims=True)
    rp = rp * np.minimum(np.reciprocal(np.maximum(spread, _SPREAD_FLOOR)) * t_max, 1.0)
    lo, hi = -rp.min(-1, keepdims=True), t_max - rp.max(-1, keepdims=True)
    coll = np.minimum(np.maximum(coll, lo), hi)
    base = coll + rp
    y_hi = np.where(_UP, t_max - base, base).min(-1, keepdims=True)
    y_lo = -np.where(_UP, base, t_max - base).min(-1, keepdims=True)
    yaw = np.minimum(np.maximum(yaw, y_lo), y_hi)
    return np.clip(base + yaw * _SZa, 0.0, t_max)


# -- one vehicle (B = 1) in plain Python floats ----------------------------------------------------
# The same formulas once more on Python floats: at B = 1 even numpy's per-call overhead (~1 µs
# for a 3-vector op) dominates; scalar arithmetic is ~30 ns an operation. Matrices are
# row-major 9-lists, vectors 3-lists. ``FastLoop.observe1`` / ``control1`` /
# ``predicted_measurement1`` take and return flat lists in the layouts of ``layout.py``.

def _exp1(w0, w1, w2):
    """``so3.exp_so3`` of one rotation vector: row-major 9-list."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    if t2 < _SMALL:
        a, b = _SER_A[-1], _SER_B[-1]
        for k in range(len(_SERIES) - 2, -1, -1):
            a, b = _SER_A[k] + a * t2, _SER_B[k] + b * t2
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1 - math.cos(t)) / t2
    # K = hat(w), K² = w wᵀ − |w|² I
    return [1 + b * (w0 * w0 - t2), -a * w2 + b * w0 * w1, a * w1 + b * w0 * w2,
            a * w2 + b * w1 * w0, 1 + b * (w1 * w1 - t2), -a * w0 + b * w1 * w2,
            -a * w1 + b * w2 * w0, a * w0 + b * w2 * w1, 1 + b * (w2 * w2 - t2)]


def _mm1(A, B):
    """A B for row-major 9-lists."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return [a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8]


def _tmm1(A, B):
    """Aᵀ B for row-major 9-lists."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = A
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = B
    return [a0 * b0 + a3 * b3 + a6 * b6, a0 * b1 + a3 * b4 + a6 * b7, a0 * b2 + a3 * b5 + a6 * b8,
            a1 * b0 + a4 * b3 + a7 * b6, a1 * b1 + a4 * b4 + a7 * b7, a1 * b2 + a4 * b5 + a7 * b8,
            a2 * b0 + a5 * b3 + a8 * b6, a2 * b1 + a5 * b4 + a8 * b7, a2 * b2 + a5 * b5 + a8 * b8]


def _att_err1(M):
    """½ vee(M − Mᵀ) of a row-major 9-list (so3.attitude_error with M = R_dᵀ R)."""
    return 0.5 * (M[7] - M[5]), 0.5 * (M[2] - M[6]), 0.5 * (M[3] - M[1])


def _mix1(f, tx, ty, tz, arm, k_yaw, t_max):
    """``allocation.mix_quad_x`` for one command: the 4 rotor thrusts."""
    cx, cy = tx / (4 * arm), ty / (4 * arm)
    rp = [cx * sx + cy * sy for sx, sy in zip(_SX, _SY)]
    spread = max(rp) - min(rp)
    sc = min((1.0 / max(spread, _SPREAD_FLOOR)) * t_max, 1.0)
    rp = [x * sc for x in rp]
    coll = min(max(f / 4, -min(rp)), t_max - max(rp))
    base = [coll + x for x in rp]
    y_hi = min((t_max - b) if s > 0 else b for b, s in zip(base, _SZ))
    y_lo = -min(b if s > 0 else (t_max - b) for b, s in zip(base, _SZ))
    yaw = min(max(tz / (4 * k_yaw), y_lo), y_hi)
    return [min(max(b + yaw * s, 0.0), t_max) for b, s in zip(base, _SZ)]


def _observe1(self, xh, u, y, psi):
    """``observe`` for one vehicle on flat lists (28, 4, 15, 6) -> list (28)."""
    dt, m, a_n = self.dt, self.m, self.a_n
    if self.saturation:
        T = _mix1(u[0], u[1], u[2], u[3], self.arm, self.k_yaw, self.t_max)
        us = [sum(a * t for a, t in zip(row, T)) for row in self.A_rows]
    else:
        us = list(u)
    uh = xh[24:28]
    if a_n < 0.5:
        uh_n = [h + a_n * (s - h) for h, s in zip(uh, us)]
    else:
        uh_n = [s - (s - h) * (1 - a_n) for h, s in zip(uh, us)]
    f = uh_n[0]
    p0, p1, p2, v0, v1, v2, d0, d1, d2 = xh[0:9]
    R = xh[9:18]
    W0, W1, W2, q0, q1, q2 = xh[18:24]
    b1, b2, b3, b4, b5, b6 = psi
    ep = (p0 + dt * v0 - y[0], p1 + dt * v1 - y[1], p2 + dt * v2 - y[2])
    R_bar = _mm1(R, _exp1(dt * W0, dt * W1, dt * W2))
    eR = _att_err1(_tmm1(y[3:12], R_bar))
    e = ep + eR
    dl, x1, x2 = self.delta1, self.ex1, self.ex2
    fal1, fal2 = [], []
    for ei, di in zip(e, dl):
        base = 1 + (ei / di) ** 2
        fal1.append(ei * base ** x1)
        fal2.append(ei * base ** x2)
    R_n = _mm1(R, _exp1(dt * (W0 - b4 * eR[0]), dt * (W1 - b4 * eR[1]), dt * (W2 - b4 * eR[2])))
    J0, J1, J2 = self.J1
    g, cv, cW = self.g1, self.c_v, self.c_W
    JW0, JW1, JW2 = J0 * W0, J1 * W1, J2 * W2
    c0, c1, c2 = W1 * JW2 - W2 * JW1, W2 * JW0 - W0 * JW2, W0 * JW1 - W1 * JW0
    return [p0 + dt * (v0 - b1 * ep[0]), p1 + dt * (v1 - b1 * ep[1]), p2 + dt * (v2 - b1 * ep[2]),
            v0 + dt * (0.0 + (d0 - f * R[2] - cv * v0) / m - b2 * fal1[0]),
            v1 + dt * (0.0 + (d1 - f * R[5] - cv * v1) / m - b2 * fal1[1]),
            v2 + dt * (g + (d2 - f * R[8] - cv * v2) / m - b2 * fal1[2]),
            d0 - dt * m * b3 * fal2[0], d1 - dt * m * b3 * fal2[1], d2 - dt * m * b3 * fal2[2],
            *R_n,
            W0 + dt * ((uh_n[1] + q0 - c0 - cW * W0) / J0 - b5 * fal1[3]),
            W1 + dt * ((uh_n[2] + q1 - c1 - cW * W1) / J1 - b5 * fal1[4]),
            W2 + dt * ((uh_n[3] + q2 - c2 - cW * W2) / J2 - b5 * fal1[5]),
            q0 - dt * b6 * J0 * fal2[3], q1 - dt * b6 * J1 * fal2[4], q2 - dt * b6 * J2 * fal2[5],
            *uh_n]


def _predicted1(self, xh):
    dt = self.dt
    W0, W1, W2 = xh[18:21]
    return [xh[0] + dt * xh[3], xh[1] + dt * xh[4], xh[2] + dt * xh[5],
            *_mm1(xh[9:18], _exp1(dt * W0, dt * W1, dt * W2)), W0, W1, W2]


def _control1(self, xh, r, th):
    """``control`` for one vehicle on flat lists (28, 25, 12) -> (u 4-list, R_d 9-list)."""
    m = self.cm
    J0, J1, J2 = self.cJ1
    g = self.cg1
    F = [th[i] * (xh[i] - r[i]) + th[3 + i] * (xh[3 + i] - r[3 + i]) + m * ((g if i == 2 else 0.0) - r[6 + i])
         + xh[6 + i] for i in range(3)]
    if self.limits:
        if self.cc_v:
            F = [F[i] - self.cc_v * r[3 + i] for i in range(3)]
        Fz = F[2] if F[2] > self.f_min else self.f_min
        c = self.tan_tilt * Fz
        n2 = F[0] * F[0] + F[1] * F[1]
        sh = c / math.sqrt(n2) if n2 > c * c else 1.0
        F1 = (sh * F[0], sh * F[1], Fz)
        n1 = math.sqrt(F1[0] * F1[0] + F1[1] * F1[1] + F1[2] * F1[2])
        sm = self.f_max / n1 if n1 > self.f_max else 1.0
        F = [sm * F1[0], sm * F1[1], sm * F1[2]]
    nF = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    z0, z1, z2 = F[0] / nF, F[1] / nF, F[2] / nF
    yaw = r[9]
    c0, c1 = math.cos(yaw), math.sin(yaw)
    x0, x1, x2 = -z2 * c1, z2 * c0, z0 * c1 - z1 * c0          # b3 × b1c (b1c_z = 0)
    nc = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    y0, y1, y2 = x0 / nc, x1 / nc, x2 / nc
    a0, a1, a2 = y1 * z2 - y2 * z1, y2 * z0 - y0 * z2, y0 * z1 - y1 * z0  # b1 = b2 × b3
    Rd = [a0, y0, z0, a1, y1, z1, a2, y2, z2]
    R = xh[9:18]
    eR = _att_err1(_tmm1(Rd, R))
    A = _tmm1(R, Rd)
    Wd, dWd = r[10:13], r[13:16]
    Wc = [A[3 * i] * Wd[0] + A[3 * i + 1] * Wd[1] + A[3 * i + 2] * Wd[2] for i in range(3)]
    dWc = [A[3 * i] * dWd[0] + A[3 * i + 1] * dWd[1] + A[3 * i + 2] * dWd[2] for i in range(3)]
    W0, W1, W2 = xh[18:21]
    JW0, JW1, JW2 = J0 * W0, J1 * W1, J2 * W2
    g0, g1, g2 = W1 * JW2 - W2 * JW1, W2 * JW0 - W0 * JW2, W0 * JW1 - W1 * JW0
    h0, h1, h2 = W1 * Wc[2] - W2 * Wc[1], W2 * Wc[0] - W0 * Wc[2], W0 * Wc[1] - W1 * Wc[0]
    tau = [-th[6] * eR[0] - th[9] * (W0 - Wc[0]) + g0 - J0 * (h0 - dWc[0]) - xh[21],
           -th[7] * eR[1] - th[10] * (W1 - Wc[1]) + g1 - J1 * (h1 - dWc[1]) - xh[22],
           -th[8] * eR[2] - th[11] * (W2 - Wc[2]) + g2 - J2 * (h2 - dWc[2]) - xh[23]]
    f = F[0] * R[2] + F[1] * R[5] + F[2] * R[8]
    if self.limits:
        f = f if f > 0 else 0.0
        tau[2] = min(max(tau[2], -self.tau_z_max), self.tau_z_max)
    return [f, *tau], Rd


class FastLoop:
    """``observe`` / ``predicted_measurement`` / ``control``: the maps of ``observer`` and
    ``controller`` (see the module docstring) on float64 numpy arrays of their layouts."""

    def __init__(self, observer: ExtendedStateObserver, controller: GeometricController):
        if not supported(observer, controller):
            raise TypeError("FastLoop reproduces ExtendedStateObserver and GeometricController only, got "
                            f"{type(observer).__name__} and {type(controller).__name__}")
        o, c = observer, controller
        self.dt, self.m, self.a_n = o.dt, o.m, o.a_n
        self.J = np.array(o.J, dtype=np.float64)
        self.ge3 = np.array((0.0, 0.0, o.g))
        s = o.shape
        self.delta = np.array((s.delta_p,) * 3 + (s.delta_R,) * 3)
        self.ex1, self.ex2 = 0.5 * (s.alpha1 - 1), 0.5 * (s.alpha2 - 1)
        self.c_v, self.c_W = o.c_v, o.c_W
        self.saturation, self.arm, self.k_yaw, self.t_max = o.saturation, o.arm, o.k_yaw, o.t_max
        a, k = o.arm, o.k_yaw  # allocation.allocation_matrix
        self.A = np.array(((1.0,) * 4, tuple(a * v for v in _SX), tuple(a * v for v in _SY),
                           tuple(k * v for v in _SZ)))
        # controller
        self.cm, self.cJ, self.cge3 = c.m, np.array(c.J, dtype=np.float64), np.array((0.0, 0.0, c.g))
        self.limits = c.limits is not None
        if self.limits:
            self.f_min, self.f_max, self.tan_tilt = c.f_min, c.f_max, c.tan_tilt
            self.tau_z_max, self.cc_v = c.tau_z_max, c.c_v
        # the same constants as Python floats for the one-vehicle path (no numpy scalar in it: a
        # diverging vehicle then overflows to inf or raises, never warns; OnlineController catches it)
        self.g1, self.cg1 = float(o.g), float(c.g)
        self.A_rows = [tuple(row) for row in self.A.tolist()]
        self.J1, self.cJ1, self.delta1 = tuple(self.J.tolist()), tuple(self.cJ.tolist()), tuple(self.delta.tolist())

    observe1, predicted_measurement1, control1 = _observe1, _predicted1, _control1

    # -- observer -------------------------------------------------------------------------------
    def observe(self, xh, u, y, psi):
        """``ExtendedStateObserver.step``: (B,28), (B,4), (B,15), (B,6) -> (B,28)."""
        dt, m, a_n = self.dt, self.m, self.a_n
        B = xh.shape[0]
        p, v, df = xh[:, 0:3], xh[:, 3:6], xh[:, 6:9]
        R, W, dtau = xh[:, 9:18].reshape(B, 3, 3), xh[:, 18:21], xh[:, 21:24]
        uh = xh[:, 24:28]
        us = mix_quad_x(u, self.arm, self.k_yaw, self.t_max) @ self.A.T if self.saturation else u
        # torch.lerp(start, end, w): start + w (end − start) for w < 0.5, else end − (end − start)(1 − w)
        diff = us - uh
        uh_n = uh + a_n * diff if a_n < 0.5 else us - diff * (1 - a_n)
        f, tau = uh_n[:, 0:1], uh_n[:, 1:4]
        R_m = y[:, 3:12].reshape(B, 3, 3)
        b1, b2, b3, b4, b5, b6 = (psi[:, i:i + 1] for i in range(6))
        e_p = p + dt * v - y[:, 0:3]
        R_bar = R @ exp_so3(dt * W)
        e_R = 0.5 * _vee_skew(R_m.transpose(0, 2, 1) @ R_bar)
        e = np.concatenate((e_p, e_R), axis=-1)
        q1 = 1 + (e / self.delta) ** 2
        fal1, fal2 = e * q1 ** self.ex1, e * q1 ** self.ex2
        R_n = R @ exp_so3(dt * (W - b4 * e_R))
        J = self.J
        out = np.empty((B, 28))
        out[:, 0:3] = p + dt * (v - b1 * e_p)
        out[:, 3:6] = v + dt * (self.ge3 + (df - f * R[:, :, 2] - self.c_v * v) / m - b2 * fal1[:, :3])
        out[:, 6:9] = df - dt * m * b3 * fal2[:, :3]
        out[:, 9:18] = R_n.reshape(B, 9)
        out[:, 18:21] = W + dt * ((tau + dtau - _cross(W, J * W) - self.c_W * W) / J - b5 * fal1[:, 3:])
        out[:, 21:24] = dtau - dt * b6 * J * fal2[:, 3:]
        out[:, 24:28] = uh_n
        return out

    def predicted_measurement(self, xh):
        """``ExtendedStateObserver.predicted_measurement``: (B,28) -> (B,15)."""
        B, dt = xh.shape[0], self.dt
        W = xh[:, 18:21]
        R_bar = xh[:, 9:18].reshape(B, 3, 3) @ exp_so3(dt * W)
        return np.concatenate((xh[:, 0:3] + dt * xh[:, 3:6], R_bar.reshape(B, 9), W), axis=-1)

    # -- controller -----------------------------------------------------------------------------
    def _limit(self, F0):
        F0_xy, F0_z = F0[:, :2], F0[:, 2:]
        F_z = np.where(F0_z > self.f_min, F0_z, self.f_min)
        c = self.tan_tilt * F_z
        n2 = (F0_xy * F0_xy).sum(-1, keepdims=True)
        lt = n2 > c * c
        nxy = np.sqrt(np.where(lt, n2, 1.0))
        sh = np.where(lt, c / nxy, 1.0)
        F1 = np.concatenate((sh * F0_xy, F_z), axis=-1)
        n1 = np.sqrt((F1 * F1).sum(-1, keepdims=True))
        return np.where(n1 > self.f_max, self.f_max / n1, 1.0) * F1

    def control(self, xh, r, theta):
        """``GeometricController.step``: (B,28), (B,25), (B,12) -> ``u`` (B,4), and the
        desired attitude ``R_d`` (B,3,3) it steered to (``GeometricController.desired``)."""
        B, m, J = xh.shape[0], self.cm, self.cJ
        p, v, df = xh[:, 0:3], xh[:, 3:6], xh[:, 6:9]
        R, W, dtau = xh[:, 9:18].reshape(B, 3, 3), xh[:, 18:21], xh[:, 21:24]
        kp, kv, kR, kW = theta[:, 0:3], theta[:, 3:6], theta[:, 6:9], theta[:, 9:12]
        yaw = r[:, 9]
        F = kp * (p - r[:, 0:3]) + kv * (v - r[:, 3:6]) + m * (self.cge3 - r[:, 6:9]) + df
        if self.limits:
            if self.cc_v:
                F = F - self.cc_v * r[:, 3:6]
            F = self._limit(F)
        b3 = F / np.sqrt((F * F).sum(-1, keepdims=True))
        b1c = np.stack((np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)), axis=-1)
        cb = _cross(b3, b1c)
        b2 = cb / np.sqrt((cb * cb).sum(-1, keepdims=True))
        b1 = _cross(b2, b3)
        Rd = np.stack((b1, b2, b3), axis=-1)
        e_R = 0.5 * _vee_skew(Rd.transpose(0, 2, 1) @ R)
        RtRd = R.transpose(0, 2, 1) @ Rd
        W_cc = RtRd @ r[:, 10:16].reshape(B, 2, 3).transpose(0, 2, 1)
        W_c, dW_c = W_cc[..., 0], W_cc[..., 1]
        u = np.empty((B, 4))
        f = (F * R[:, :, 2]).sum(-1)
        tau = (-kR * e_R - kW * (W - W_c) + _cross(W, J * W) - J * (_cross(W, W_c) - dW_c) - dtau)
        if self.limits:
            f = np.where(f > 0, f, 0.0)
            tau[:, 2] = np.clip(tau[:, 2], -self.tau_z_max, self.tau_z_max)
        u[:, 0], u[:, 1:4] = f, tau
        return u, Rd


def as_array(t) -> np.ndarray:
    """A float64 numpy view (CPU torch tensor) or copy of ``t``."""
    if hasattr(t, "numpy"):
        return t.detach().numpy()
    return np.asarray(t, dtype=np.float64)


__all__ = ["FastLoop", "supported", "exp_so3", "mix_quad_x", "as_array"]
