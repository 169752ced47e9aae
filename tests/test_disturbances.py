"""Disturbance profiles: exact constants, reproducible gusts/noise, shapes, frames, validation."""
from __future__ import annotations

import math

import pytest
import torch

from metatune_torch.disturbances import WindProfile, _gauss_markov, sample_disturbance

F64 = torch.float64


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def test_constant_only_is_exactly_constant_without_generator():
    p = WindProfile(force=2.0, force_dir=(3.0, 4.0, 0.0), torque=0.05, torque_dir=(0.0, 0.0, -1.0))
    d = sample_disturbance(p, 50, 0.01, batch=3)
    assert d.shape == (3, 50, 6) and d.dtype == F64
    assert torch.equal(d, d[:, :1].expand_as(d))
    expect = torch.tensor([1.2, 1.6, 0.0, 0.0, 0.0, -0.05], dtype=F64)
    assert torch.allclose(d[0, 0], expect, rtol=0, atol=1e-15)


def test_constant_task_stays_exact_next_to_random_tasks():
    calm = WindProfile(force=1.0, force_dir=(0.0, 1.0, 0.0))
    gusty = WindProfile(force=1.0, gust_force=2.0, gust_count=3, noise_force=0.3, gust_torque=0.1,
                        noise_torque=0.01)
    d = sample_disturbance([calm, gusty], 200, 0.01, _gen(0))
    assert torch.equal(d[0], d[0, :1].expand(200, 6))
    assert torch.equal(d[0, 0], torch.tensor([0.0, 1.0, 0, 0, 0, 0], dtype=F64))
    assert float(d[1].std(0).min()) > 0


def test_gusts_reproducible_for_same_seed_and_differ_otherwise():
    p = WindProfile(force=0.5, gust_force=3.0, gust_count=4, noise_force=0.2, torque=0.01,
                    gust_torque=0.05, noise_torque=0.005)
    a = sample_disturbance(p, 300, 0.01, _gen(7), batch=4)
    b = sample_disturbance(p, 300, 0.01, _gen(7), batch=4)
    c = sample_disturbance(p, 300, 0.01, _gen(8), batch=4)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    f32 = sample_disturbance(p, 300, 0.01, _gen(7), dtype=torch.float32, batch=4)
    assert f32.dtype == torch.float32 and torch.equal(f32, a.float())  # seed -> same profile any dtype


def test_single_gust_shape_peak_and_frames():
    dt = 1e-3
    p = WindProfile(gust_force=2.0, gust_count=1, gust_duration=(0.5, 1.0), gust_vertical=0.0)
    d = sample_disturbance(p, 3001, dt, _gen(1), batch=16)
    f = d[..., :3]
    assert torch.equal(d[..., 3:], torch.zeros_like(d[..., 3:]))  # no torque asked for
    assert torch.equal(f[..., 2], torch.zeros_like(f[..., 2]))  # gust_vertical = 0: horizontal
    mag = f.norm(dim=-1)
    peak = mag.max(dim=1).values
    assert bool(((peak >= 1.0 - 1e-3) & (peak <= 2.0 + 1e-12)).all())  # u·gust_force, u ∈ [½, 1]
    on = (mag > 0).sum(dim=1).double() * dt  # support = duration, inside the horizon
    assert bool(((on >= 0.5 - 2 * dt) & (on <= 1.0 + dt)).all())
    dirs = f / mag.clamp_min(1e-300)[..., None]  # one direction per gust
    active = mag > 1e-9
    for b in range(16):
        u = dirs[b][active[b]]
        assert torch.allclose(u, u[:1].expand_as(u), atol=1e-9)
    assert torch.equal(mag[:, 0], torch.zeros(16, dtype=F64))


def test_noise_matches_recursion_and_std():
    g = _gen(3)
    xi = torch.randn(2, 300, 3, generator=g, dtype=F64)
    a = torch.tensor([0.9, 0.999], dtype=F64)
    sigma = torch.tensor([1.0, 2.0], dtype=F64)
    x = torch.empty_like(xi)
    x[:, 0] = xi[:, 0]
    for k in range(1, 300):
        x[:, k] = a[:, None] * x[:, k - 1] + torch.sqrt(1 - a * a)[:, None] * xi[:, k]
    assert torch.allclose(_gauss_markov(xi, sigma, a), x * sigma[:, None, None], atol=1e-12)
    d = sample_disturbance(WindProfile(noise_force=0.4, noise_tau=0.05), 2000, 0.01, g, batch=32)
    assert abs(float(d[..., :3].std()) / 0.4 - 1) < 0.05


def test_random_constant_direction_is_horizontal_unit():
    d = sample_disturbance(WindProfile(force=3.0), 5, 0.1, _gen(0), batch=8)
    assert torch.equal(d, d[:, :1].expand_as(d))
    assert torch.allclose(d[:, 0, :3].norm(dim=-1), torch.full((8,), 3.0, dtype=F64))
    assert torch.equal(d[:, 0, 2], torch.zeros(8, dtype=F64))


@pytest.mark.parametrize("kw, field", [
    (dict(force=-1.0), "WindProfile.force"), (dict(gust_force=float("nan")), "WindProfile.gust_force"),
    (dict(gust_count=-1), "WindProfile.gust_count"), (dict(gust_count=1.5), "WindProfile.gust_count"),
    (dict(gust_duration=(2.0, 1.0)), "WindProfile.gust_duration"),
    (dict(gust_duration=(0.0, 1.0)), r"WindProfile.gust_duration\[0\]"),
    (dict(noise_tau=0.0), "WindProfile.noise_tau"), (dict(noise_torque=-0.1), "WindProfile.noise_torque"),
    (dict(force_dir=(0.0, 0.0, 0.0)), "WindProfile.force_dir"), (dict(torque_dir=(1.0, 2.0)), "WindProfile.torque_dir"),
    (dict(gust_vertical=1.5), "WindProfile.gust_vertical"),
])
def test_profile_validation_names_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        WindProfile(**kw)


def test_sampling_validation():
    with pytest.raises(ValueError, match="generator"):
        sample_disturbance(WindProfile(gust_force=1.0, gust_count=1), 10, 0.01)
    with pytest.raises(ValueError, match="dt"):
        sample_disturbance(WindProfile(), 10, 0.0)
    with pytest.raises(ValueError, match="n_steps"):
        sample_disturbance(WindProfile(), 0, 0.01)
    with pytest.raises(ValueError, match="batch"):
        sample_disturbance([WindProfile(), WindProfile()], 10, 0.01, batch=3)
    assert torch.equal(sample_disturbance(WindProfile(), 4, 0.01), torch.zeros(1, 4, 6, dtype=F64))
    assert math.isclose(float(sample_disturbance(WindProfile(torque=0.2, torque_dir=(1, 0, 0)), 2, 0.1)[0, 1, 3]), 0.2)
