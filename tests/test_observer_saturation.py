"""The ESO's rotor-saturation model (``saturation=True``) and its coasting prediction."""
from __future__ import annotations

import pytest
import torch
from test_vjp_observer import B, DT, F64, _inputs
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.allocation import allocation_matrix, mix_quad_x
from metatune_torch.closed_loop import ClosedLoop, flight_modules, loop_settings
from metatune_torch.observer import ESOShape, ExtendedStateObserver
from metatune_torch.vehicles import SIH_QUADX

V = SIH_QUADX
K_YAW = V.max_rotor_torque / V.max_rotor_thrust


def _saturating(u: torch.Tensor, regime: str) -> torch.Tensor:
    """Commands of one mixer regime (SIH quad-X: 4 × 5 N rotors, ±1.41 N·m roll/pitch)."""
    u = u.clone()
    if regime == "roll_pitch_beyond_range":   # the mixer scales roll/pitch down, collective moves
        u[:, 1:3] = torch.tensor([1.2, -1.0], dtype=F64) * u[:, :1].sign()
        u[:, 0] = 17.5
    elif regime == "collective_cut":            # roll/pitch fit, but not with this collective
        u[:, 0], u[:, 1], u[:, 3] = 18.5, 0.5, 0.02
    elif regime == "yaw_clipped":               # roll/pitch and collective fit, yaw does not
        u[:, 0], u[:, 3] = 16.0, 0.09
    else:
        assert regime == "feasible"
    return u


REGIMES = ("feasible", "roll_pitch_beyond_range", "collective_cut", "yaw_clipped")


@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("case", ("generic", "far_outside", "fast_flight"))
def test_saturated_observer_vjp(case, regime):
    """The VJP through the mixer equals autograd (all samples) and finite differences (one)."""
    obs = ExtendedStateObserver(V, DT, saturation=True)
    xh, u, y, psi = _inputs(obs, case)
    inputs = (xh, _saturating(u, regime), y, psi)
    check_vjp(obs.step, obs.vjp, inputs, gradcheck=False)
    check_vjp(obs.step, obs.vjp, [t[:1] for t in inputs])


@pytest.mark.parametrize("regime", REGIMES)
def test_predicts_with_the_wrench_the_rotors_deliver(regime):
    """``û⁺ = lerp(û, A mix(u, T_max), a_n)``: the command itself where it is feasible, the
    mixer's cut otherwise (the same rule as the plant, allocation.mix_quad_x)."""
    obs = ExtendedStateObserver(V, DT, saturation=True)
    raw = ExtendedStateObserver(V, DT, saturation=False)
    xh, u, y, psi = _inputs(obs, "generic")
    u = _saturating(u, regime)
    A = allocation_matrix(V.arm, K_YAW, dtype=F64)
    delivered = mix_quad_x(u, V.arm, K_YAW, V.max_rotor_thrust) @ A.T
    out = obs.step(xh, u, y, psi)
    torch.testing.assert_close(out[:, L.XH_U], torch.lerp(xh[:, L.XH_U], delivered, obs.a_n), rtol=1e-14, atol=1e-14)
    same = torch.allclose(delivered, u, rtol=0, atol=1e-12)
    assert same == (regime == "feasible")
    torch.testing.assert_close(out, raw.step(xh, delivered, y, psi), rtol=1e-14, atol=1e-14)


def test_default_loop_models_saturation_and_artefacts_fly_as_trained():
    loop = ClosedLoop.default()
    assert loop.observer.saturation
    assert loop_settings(loop)["eso_saturation"] is True
    assert not ClosedLoop.default(eso_saturation=False).observer.saturation
    obs, _, _ = flight_modules(V, DT, ESOShape(), loop_settings(loop))
    assert obs.saturation
    # an artefact from before the setting was trained with an ESO that saw the raw command
    old, _, _ = flight_modules(V, DT, ESOShape(), {"motor_lag": True, "rate_limit": 0.0})
    assert not old.saturation


@pytest.mark.parametrize("saturation", (True, False))
def test_predicted_measurement_makes_the_observer_coast(saturation):
    """Stepping with ``predicted_measurement`` is the nominal model alone: zero correction,
    so position, attitude and the disturbance estimates only follow the model."""
    obs = ExtendedStateObserver(V, DT, saturation=saturation)
    xh, u, _, psi = _inputs(obs, "fast_flight")
    y = obs.predicted_measurement(xh)
    out = obs.step(xh, u, y, psi)
    torch.testing.assert_close(out[:, L.XH_P], xh[:, L.XH_P] + DT * xh[:, L.XH_V], rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(out[:, L.XH_DF], xh[:, L.XH_DF], rtol=0, atol=1e-15)
    torch.testing.assert_close(out[:, L.XH_DT], xh[:, L.XH_DT], rtol=0, atol=1e-15)
    torch.testing.assert_close(out[:, L.XH_R], (L.mat(y[:, L.Y_R])).reshape(B, 9), rtol=1e-13, atol=1e-13)
    # and a different (fresh) measurement does correct it
    y2 = y.clone()
    y2[:, L.Y_P] += 0.05
    assert not torch.allclose(obs.step(xh, u, y2, psi)[:, L.XH_DF], xh[:, L.XH_DF])
