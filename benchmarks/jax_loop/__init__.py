"""A JAX port of ``metatune_torch``'s default closed loop (``ClosedLoop.default()``), for
``benchmarks/vs_jax.py``.

Written per task (unbatched arrays: a plant state is ``(95,)``, a rotation ``(3, 3)``) and
batched with ``jax.vmap``; the same flat layouts as the torch package (``metatune_torch.layout``,
which is plain Python and imported here), the same frames (world NED, body FRD) and SI units.
Each module says which torch module it mirrors:

    so3.py          metatune_torch/so3.py
    plant.py        metatune_torch/allocation.py + dynamics.py
    measurement.py  metatune_torch/measurement.py
    observer.py     metatune_torch/observer.py
    controller.py   metatune_torch/controller.py
    loss.py         metatune_torch/loss.py (+ CrashCriteria of closed_loop.py)
    loop.py         closed_loop.closed_loop_step, rollout.simulate, adjoint.adjoint_loss
    constants.py    the numbers the torch modules derive from their configuration

The gradient is JAX's reverse mode (``jax.value_and_grad``) through a ``lax.scan`` over
steps whose body is ``jax.checkpoint``-ed, not a hand-written adjoint: that is the point of
the comparison. Float64 needs ``jax.config.update("jax_enable_x64", True)`` before any
array is made; float32 inputs stay float32 (every constant takes the input's dtype).
"""
from .constants import LoopConstants
from .loop import JaxLoop, schedule_index

__all__ = ["LoopConstants", "JaxLoop", "schedule_index"]
