"""Bad input fails at once with an error that names the field and the accepted range."""
from __future__ import annotations

import pytest

from conftest import make_inputs
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.gains import GainBounds, default_gains
from metatune_torch.loss import LossWeights
from metatune_torch.reference import flat_reference
from metatune_torch.rollout import rollout
from metatune_torch.tasks import TaskDistribution, make_tasks
from metatune_torch.trajectories import sample_trajectory
from metatune_torch.vehicles import VehicleParams


@pytest.mark.parametrize("field,value,match", [
    ("mass", 0.0, r"vehicle\.mass must be a finite number > 0"),
    ("mass", -1.0, r"vehicle\.mass"),
    ("inertia", (0.02, 0.0, 0.03), r"vehicle\.inertia\[1\] must be a finite number > 0"),
    ("inertia", (0.02, 0.03), r"vehicle\.inertia must have 3 entries"),
    ("drag", -0.1, r"vehicle\.drag must be finite and >= 0"),
])
def test_bad_vehicle(field, value, match):
    with pytest.raises(ValueError, match=match):
        VehicleParams(**{field: value})


def test_gain_bounds_lo_ge_hi_names_the_gain():
    lo, hi = list(GainBounds.default().lo), list(GainBounds.default().hi)
    lo[7] = hi[7]
    with pytest.raises(ValueError, match=r"gain_bounds\[kR_y\]: lo must be < hi"):
        GainBounds(tuple(lo), tuple(hi))
    with pytest.raises(ValueError, match=r"gain_bounds\.lo must have 18 entries"):
        GainBounds(tuple(lo[:5]), tuple(hi))


def test_gain_bounds_check_names_field_and_range():
    g = default_gains(1, 1)
    g[0, 0, 12] = 1e6
    with pytest.raises(ValueError, match=r"gains\[eso_b1\] must lie in \[3\.0, 150\.0\]"):
        GainBounds.default().check(g)


def test_nan_in_reference():
    tr = sample_trajectory("circle_2d", 2.0, 0.005, 10)
    tr.pos[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"reference\.pos contains NaN"):
        flat_reference(tr)
    x0, xh0, ref, dist, noise = make_inputs(B=1, N=10)
    ref[0, 4, 2] = float("nan")
    with pytest.raises(ValueError, match=r"ref contains NaN"):
        rollout(None, default_gains(1, 1), x0, xh0, ref, dist, noise)


@pytest.mark.parametrize("name,bad,match", [
    ("x0", lambda t: t[:, :17], r"x0 must have shape \(2, 108\)"),
    ("dist", lambda t: t[:, :-1], r"dist must have shape \(2, 10, 6\)"),
    ("noise", lambda t: t[:, :-1], r"noise must have shape \(2, 11, 9\)"),
])
def test_wrong_input_shapes(name, bad, match):
    inputs = dict(zip(("x0", "xh0", "ref", "dist", "noise"), make_inputs(B=2, N=10)))
    inputs[name] = bad(inputs[name])
    with pytest.raises(ValueError, match=match):
        adjoint_loss(None, default_gains(2, 1), **inputs)


def test_wrong_gain_shapes():
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=10)
    with pytest.raises(ValueError, match=r"gains must have shape \(B, J, 18\) with B = 2"):
        rollout(None, default_gains(3, 1), x0, xh0, ref, dist, noise)
    with pytest.raises(ValueError, match=r"number of gain intervals J must lie in \[1, N = 10\]"):
        rollout(None, default_gains(2, 11), x0, xh0, ref, dist, noise)


def test_bad_loss_weights_and_tasks():
    with pytest.raises(ValueError, match=r"loss\.w_x must have 12 entries"):
        LossWeights(w_x=(1.0,) * 3)
    with pytest.raises(ValueError, match=r"loss\.lambda_u must be finite and >= 0"):
        LossWeights(lambda_u=-1.0)
    with pytest.raises(ValueError, match=r"task\.kinds: each must be one of"):
        TaskDistribution(kinds=("spiral",))
    with pytest.raises(ValueError, match=r"task\.speed must be \[lo, hi\]"):
        TaskDistribution(speed=(3.0, 2.0))
    with pytest.raises(ValueError, match=r"task\.speed must be finite and >= 0"):
        make_tasks(["circle_2d"], [-1.0], [None], 10)
