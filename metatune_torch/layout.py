"""Flat layouts of every vector that crosses a module boundary.

Inside the model every quantity is a flat tensor of shape ``(B, n)`` (batch first);
these slices name the parts. Frames and units (DESIGN.md §3): world frame NED
(z down, gravity ``+g e3``), body frame FRD, SI units. Rotation matrices are stored
row-major, ``R.reshape(B, 9)``; ``R`` maps body to world coordinates.

Plant state ``x`` (108): the rigid body, the actuators, a measurement delay line, the
plant's own physical parameters (constant in time, one set per task: domain randomisation
needs per-task plants, and carrying them as constant states gives their gradient, i.e.
system identification, from the same adjoint sweep) and the state of PX4's rate loop (used
only by ``px4_rate_loop.PX4RatePlant``; every other plant carries it through unchanged)
    p    [0:3]   position, world NED, m
    v    [3:6]   velocity, world NED, m/s
    R    [6:15]  attitude, body FRD -> world NED, row-major
    W    [15:18] body rate Omega, body FRD, rad/s
                 (the rigid body proper is the first 18 entries, ``X_BODY_DIM``)
    U    [18:22] actuated wrench after allocation, rotor saturation and the motor lag:
                 thrust f (N) and torque tau (N·m, body FRD)
    BUF  [22:82] delay line of ``MAX_DELAY`` slots; slot i (``X_BUF_SLOT(i)``, 15 each)
                 holds the measured part (p, R, W, in ``y``'s layout) of the body state
                 i + 1 control steps before this one
    PAR  [82:108] per-task block, built by ``dynamics.plant_parameters`` (so a task's
                 initial state is ``[body, U, BUF, PAR]`` whatever PAR holds):
        mass      [82]     kg
        inertia   [83:86]  (Jxx, Jyy, Jzz) kg·m²
        drag      [86]     linear translational drag c_v, N/(m/s) (force −c_v v, world)
        ang_damp  [87]     angular damping c_W, N·m/(rad/s) (torque −c_W Ω, body)
        lag       [88]     motor lag per control step a = 1 − exp(−dt/τ_m) (1: no lag)
        t_max     [89]     maximum thrust per rotor, N
        delay_w   [90:95]  weights of delays 0..MAX_DELAY steps (sum 1; one-hot for an
                           integer latency): y measures Σ_i w_i (state i steps ago)
      PX4  [95:108] PX4's rate loop (``px4_rate_loop.py``); constant outside PX4RatePlant:
        rate_gain [95:98]  K = S∘P_rate, N·m/(rad/s), body FRD: the rate P gain PX4 holds
                           (set from the first step's k_Ω, then held; 0 before)
        rate_set  [98]     1 once K is set (0 in a task's initial state)
        gyro_f    [99:102] PX4's low-passed gyro Ω_f, rad/s, body FRD (its filter's output)
        gyro_s1   [102:105], gyro_s2 [105:108]  the filter's two delay elements (scaled to
                           rad/s: both equal Ω_f at rest), rad/s

Observer state ``xh`` (28)
    p, v, d_f (world, N), R, W, d_tau (body, N·m), U (4: the estimated actuated wrench
    f N, tau N·m, the command passed through the nominal motor lag)   in that order

Control ``u`` (4)
    f [0] total thrust along -b3, N;  tau [1:4] body torque, FRD, N·m

Measurement ``y`` (15)
    p [0:3], R [3:12], W [12:15]   (same frames as the state)

Sensor noise ``n`` (9)
    n_p [0:3] m (added to p), n_R [3:6] rad (rotation vector, ``R_m = R exp(n_R^)``),
    n_W [6:9] rad/s (added to W)

Disturbance ``d`` (6)
    d_f [0:3] force, world NED, N;  d_tau [3:6] torque, body FRD, N·m

Reference ``r`` (25), from differential flatness of the desired trajectory
    p_d [0:3], v_d [3:6], a_d [6:9] (world), yaw [9] rad,
    W_d [10:13] rad/s and dW_d [13:16] rad/s² (desired body rate and its derivative,
    in the reference body frame), R_ref [16:25] (the reference attitude, row-major)

Gains ``Theta`` (18): controller theta (12) then observer psi (6), see ``gains.py``.
"""
from __future__ import annotations

MAX_DELAY = 4  # control steps the delay line holds (20 ms at the default 5 ms)
U_DIM, Y_DIM, NOISE_DIM, DIST_DIM, REF_DIM, GAIN_DIM = 4, 15, 9, 6, 25, 18
X_BODY_DIM = 18
X_PX4_DIM = 13
X_PAR_DIM = 8 + MAX_DELAY + 1 + X_PX4_DIM
X_DIM = X_BODY_DIM + U_DIM + MAX_DELAY * Y_DIM + X_PAR_DIM   # 108
XH_DIM = 28

# plant state
X_P, X_V, X_R, X_W, X_U = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18), slice(18, 22)
X_BUF = slice(22, 22 + MAX_DELAY * Y_DIM)
X_PAR = slice(X_BUF.stop, X_DIM)
_p = X_PAR.start
X_MASS, X_INERTIA, X_DRAG, X_ANGDAMP, X_LAG, X_TMAX, X_DELAY_W = (
    slice(_p, _p + 1), slice(_p + 1, _p + 4), slice(_p + 4, _p + 5), slice(_p + 5, _p + 6),
    slice(_p + 6, _p + 7), slice(_p + 7, _p + 8), slice(_p + 8, _p + 9 + MAX_DELAY))
# PX4's rate loop (px4_rate_loop.py), the tail of PAR
X_PX4 = slice(X_DELAY_W.stop, X_DIM)
_q = X_PX4.start
X_RATE_GAIN, X_RATE_SET, X_GYRO_F, X_GYRO_S1, X_GYRO_S2 = (
    slice(_q, _q + 3), slice(_q + 3, _q + 4), slice(_q + 4, _q + 7), slice(_q + 7, _q + 10), slice(_q + 10, _q + 13))
assert X_GYRO_S2.stop == X_DIM


def X_BUF_SLOT(i: int) -> slice:
    """Delay-line slot ``i`` (0-based): the measured part of the state ``i + 1`` steps ago."""
    if not 0 <= i < MAX_DELAY:
        raise IndexError(f"delay slot must lie in [0, {MAX_DELAY}), got {i}")
    return slice(X_BUF.start + i * Y_DIM, X_BUF.start + (i + 1) * Y_DIM)


# observer state
XH_P, XH_V, XH_DF, XH_R, XH_W, XH_DT, XH_U = (
    slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 18), slice(18, 21), slice(21, 24), slice(24, 28))
# control
U_F, U_TAU = slice(0, 1), slice(1, 4)
# measurement
Y_P, Y_R, Y_W = slice(0, 3), slice(3, 12), slice(12, 15)
# noise
N_P, N_R, N_W = slice(0, 3), slice(3, 6), slice(6, 9)
# disturbance
D_F, D_TAU = slice(0, 3), slice(3, 6)
# reference
R_P, R_V, R_A, R_YAW, R_W, R_DW, R_RREF = (
    slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 10), slice(10, 13), slice(13, 16), slice(16, 25))
# gains
G_KP, G_KV, G_KR, G_KW, G_ESO_T, G_ESO_R = (
    slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18))
G_THETA, G_PSI = slice(0, 12), slice(12, 18)


def mat(flat):
    """``(B, 9)`` row-major -> ``(B, 3, 3)`` view."""
    return flat.reshape(*flat.shape[:-1], 3, 3)
