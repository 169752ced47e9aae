"""Vehicle parameter sets as plain data with units.

The default is PX4's SIH quad-X (DESIGN.md §4) so that what is tuned here can be flown
on PX4 SITL with the SIH simulator; ``X500`` is Holybro's x500 as PX4 models it.
Every number enters the differentiable training model too (it is the loop that flies):
the nominal plant of each task (``dynamics.plant_parameters``, randomised around these by
``tasks.DomainRandomisation``), the observer's nominal drag and lag, the controller's drag
feed-forward and limits; the evaluation plant and the PX4 bridge use the same numbers.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class VehicleParams:
    """A multirotor's physical parameters (SI units; body frame FRD).

    mass              kg
    inertia           (Jxx, Jyy, Jzz) kg·m², principal axes = body axes
    arm               m, rotor distance from the centre along roll/pitch (quad-X)
    max_rotor_thrust  N per rotor
    max_rotor_torque  N·m per rotor (yaw reaction torque at full thrust)
    drag              N/(m/s), linear translational drag
    angular_damping   N·m/(rad/s)
    motor_tau         s, first-order motor time constant
    gravity           m/s²
    """

    name: str = "sih_quadx"
    mass: float = 1.0
    inertia: tuple = (0.025, 0.025, 0.030)
    arm: float = 0.2
    max_rotor_thrust: float = 5.0
    max_rotor_torque: float = 0.1
    drag: float = 1.0
    angular_damping: float = 0.025
    motor_tau: float = 0.05
    gravity: float = 9.81

    def __post_init__(self):
        object.__setattr__(self, "inertia", tuple(float(j) for j in self.inertia))
        _positive("vehicle.mass", self.mass, "kg")
        if len(self.inertia) != 3:
            raise ValueError(f"vehicle.inertia must have 3 entries (Jxx, Jyy, Jzz) in kg·m², got {len(self.inertia)}")
        for i, j in enumerate(self.inertia):
            _positive(f"vehicle.inertia[{i}]", j, "kg·m²")
        for name in ("arm", "max_rotor_thrust", "max_rotor_torque", "gravity"):
            _positive(f"vehicle.{name}", getattr(self, name), "")
        for name in ("drag", "angular_damping", "motor_tau"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"vehicle.{name} must be finite and >= 0, got {v}")

    @property
    def hover_thrust(self) -> float:
        """Total thrust at hover, N."""
        return self.mass * self.gravity

    @property
    def max_total_thrust(self) -> float:
        """Sum of the four rotors' maximum thrust, N."""
        return 4 * self.max_rotor_thrust

    def to_dict(self) -> dict:
        return asdict(self)


def _positive(field_name: str, value, unit: str):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{field_name} must be a finite number > 0 {unit}, got {value!r}".replace("  ", " "))


SIH_QUADX = VehicleParams()
X500 = VehicleParams(name="x500", mass=2.0, inertia=(0.0217, 0.0217, 0.040), arm=0.25,
                     max_rotor_thrust=8.55, max_rotor_torque=0.12, drag=0.5)

PRESETS = {v.name: v for v in (SIH_QUADX, X500)}


def get_vehicle(name_or_params) -> VehicleParams:
    """A preset by name, a ``VehicleParams``, or a mapping of its fields."""
    if isinstance(name_or_params, VehicleParams):
        return name_or_params
    if isinstance(name_or_params, str):
        if name_or_params not in PRESETS:
            raise ValueError(f"vehicle name must be one of {sorted(PRESETS)}, got {name_or_params!r}")
        return PRESETS[name_or_params]
    return VehicleParams(**dict(name_or_params))
