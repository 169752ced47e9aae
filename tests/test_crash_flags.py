"""``CrashCriteria.flags`` in both storage layouts (batch-first, and the compiled engine's
feature-major view) against the definition written plainly: a non-finite rigid-body entry,
tilt beyond the limit, position error beyond the limit."""
import math

import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.closed_loop import CrashCriteria


def _plain(c: CrashCriteria, x, ref):
    B, N1 = x.shape[:2]
    out = torch.zeros(B, N1, dtype=torch.bool)
    for b in range(B):
        for k in range(N1):
            r = ref[b, min(k, ref.shape[1] - 1), L.R_P]
            body = x[b, k, :L.X_BODY_DIM]
            out[b, k] = (not bool(torch.isfinite(body).all())) \
                or float(x[b, k, 14]) < math.cos(math.radians(c.max_tilt_deg)) \
                or float((x[b, k, L.X_P] - r).norm()) > c.max_pos_error
    return out


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("feature_major", [False, True])
def test_flags_match_the_definition(dtype, feature_major):
    g = torch.Generator().manual_seed(3)
    B, N, n = 7, 9, 40
    x = torch.randn(N + 1, n, B, generator=g, dtype=dtype).permute(2, 0, 1) if feature_major \
        else torch.randn(B, N + 1, n, generator=g, dtype=dtype)
    x[..., 14] = 1.0                      # level unless planted otherwise
    ref = torch.randn(B, N, 25, generator=g, dtype=dtype) * 0.1
    x[..., L.X_P] = torch.cat((ref[..., L.R_P], ref[:, -1:, L.R_P]), 1)
    plant = [(0, 2, 1, float("nan")), (1, 3, 17, float("inf")), (2, 4, 5, -float("inf")),
             (3, 5, 14, -0.5),             # tilted beyond 90 deg
             (4, 6, 0, 11.0),              # 11 m off
             (5, 7, 30, float("nan")),     # outside the rigid body: not a crash by itself
             (6, 8, 2, torch.finfo(dtype).max)]  # finite but huge: off by far
    for b, k, i, v in plant:
        x[b, k, i] = v
    c = CrashCriteria(max_tilt_deg=80.0, max_pos_error=10.0)
    got = c.flags(x, ref)
    want = _plain(c, x, ref)
    assert torch.equal(got, want)
    assert int(want.sum()) == 6
    crashed, first = c.summarise(x, ref)
    assert crashed.tolist() == [True] * 5 + [False, True]
    assert first.tolist()[:5] == [2, 3, 4, 5, 6]
