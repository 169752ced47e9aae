"""``reference.flatness_thrust``: what a reference asks of the rotors, with and without drag."""
import math

import torch

from metatune_torch.reference import flatness_thrust


def test_hover_turn_and_drag():
    g, m = 9.81, 1.2
    hover = flatness_thrust(torch.zeros(3, dtype=torch.float64), m, g)
    assert float(hover) == m * g
    # a level turn with 8 m/s² of centripetal (north) acceleration: m sqrt(g² + a²)
    a = torch.tensor([8.0, 0.0, 0.0], dtype=torch.float64)
    assert math.isclose(float(flatness_thrust(a, m, g)), m * math.hypot(g, 8.0), rel_tol=1e-14)
    # flying east at 4 m/s against 1 N/(m/s) of linear drag adds 4 N along −v to the thrust vector
    v = torch.tensor([0.0, 4.0, 0.0], dtype=torch.float64)
    with_drag = float(flatness_thrust(a, m, g, v=v, drag=1.0))
    assert math.isclose(with_drag, math.sqrt((m * 8.0) ** 2 + 4.0 ** 2 + (m * g) ** 2), rel_tol=1e-14)
    assert float(flatness_thrust(a, m, g, v=v)) == float(flatness_thrust(a, m, g))  # drag 0: v unused
    assert flatness_thrust(a.expand(5, 7, 3), m, g, v=v.expand(5, 7, 3), drag=1.0).shape == (5, 7, 1)
