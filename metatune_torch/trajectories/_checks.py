"""Input checks shared by the trajectory generators (every error names the offending field)."""
from __future__ import annotations

import math

import torch


def check_dt(field: str, dt) -> float:
    """``dt`` must be a finite number > 0 (s)."""
    if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"{field} must be a finite number > 0 s, got {dt!r}")
    return float(dt)


def check_n_steps(field: str, n_steps) -> int:
    """``n_steps`` must be an int >= 1."""
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"{field} must be an int >= 1, got {n_steps!r}")
    return n_steps


def check_finite(field: str, t: torch.Tensor):
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{field} contains NaN or inf")


def per_task(field: str, value, device, *, min_value=None, strict=False, unit="") -> torch.Tensor:
    """A per-task scalar (python number, 0-d or (B,) tensor) as a float64 (B',) tensor, B' in {1, B}.

    Work is done in float64 internally; callers cast to the requested dtype at the end.
    """
    t = torch.as_tensor(value, dtype=torch.float64, device=device)
    if t.dim() == 0:
        t = t.reshape(1)
    if t.dim() != 1 or t.numel() == 0:
        raise ValueError(f"{field} must be a number or a (B,) tensor, got shape {tuple(t.shape)}")
    check_finite(field, t)
    if min_value is not None:
        bad = (t <= min_value) if strict else (t < min_value)
        if bool(bad.any()):
            op = ">" if strict else ">="
            raise ValueError(f"{field} must be {op} {min_value} {unit}".rstrip()
                             + f", got min {float(t.min())}")
    return t


def broadcast_tasks(fields: dict) -> tuple:
    """Broadcast named (1,) / (B,) tensors to a common batch size; mismatches name the fields."""
    sizes = {name: t.shape[0] for name, t in fields.items() if t.shape[0] != 1}
    distinct = set(sizes.values())
    if len(distinct) > 1:
        raise ValueError("per-task parameters have mismatched batch sizes: "
                         + ", ".join(f"{n}={s}" for n, s in sizes.items()))
    B = distinct.pop() if distinct else 1
    return B, {name: t.expand(B) for name, t in fields.items()}
