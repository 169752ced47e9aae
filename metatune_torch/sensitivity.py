"""Forward sensitivity of the closed loop: the DiffTune-style baselines (paper §III-B, §IV-A).

The augmented state ``z = [x (95), x̂ (28)]`` (123 numbers, layouts in ``layout.py``)
evolves by the one step of :func:`~metatune_torch.closed_loop.closed_loop_step`,
``z_{k+1} = F(z_k, Θ_{j(k)})``. Forward sensitivity carries ``S_k = ∂z_k/∂Θ`` (123 × P,
P tangent columns) along the rollout::

    S_{k+1} = A_k S_k + B_k,        A_k = ∂F/∂z_k (123×123),   B_k = ∂F/∂Θ (123×18)
    dL/dΘ   = (1/N) Σ_k  ∂ℓ_k/∂z_k S_k + ∂ℓ_k/∂Θ            (ℓ_k reads Θ through u_k = h(x̂_k; θ))

Each step's Jacobians come from the modules' hand-written ``vjp`` (the same products the
adjoint uses; ``torch.func.vjp`` of ``step`` for a module without one), applied to the 123
unit cotangents of ``z_{k+1}`` at once, plus the controller's 4 rows ``∂u_k/∂(x̂_k, θ)``
and the loss row ``∂ℓ_k/∂(z_k, Θ)`` — see :func:`step_jacobians`. Chosen by measurement
(shared 2-core CPU, one thread, float64, 18 columns): ``torch.func.vmap`` over the tangent
columns of ``torch.func.jvp(closed_loop_step)`` cost ≈ 51–70 ms per step (B = 2…32),
these Jacobians plus one ``baddbmm`` ≈ 10–21 ms (the adjoint, forward + backward:
≈ 8 ms). Both are per-op-overhead bound at these sizes. Nothing of the model is
re-derived here.

Sensitivities are propagated step by step *alongside* the simulation, as DiffTune does
(no stored Jacobians, memory O(B·N·n) only for the returned trajectory) — the same
per-step structure as the adjoint's backward sweep, so their timings compare like for like.

Variants (paper §IV-A, Table I), chosen by ``variant=``:

``dt_base``
    DiffTune as published: the 12 controller gains θ only (P = 12), observer gains ψ
    held, and the loss of :func:`difftune_loop` (the estimation weights ``w_x̂`` zero,
    :meth:`~metatune_torch.loss.LossWeights.without_observer_terms`). Fixed gains
    (J = 1). The gradient's ψ columns are zero; the returned loss is that DiffTune loss.
``dt_fixed``
    All 18 gains, fixed in time (J = 1), the full loss: exactly the adjoint's gradient.
``dt_adaptive_history``
    Time-varying gains Θ_j (J intervals), ONE forward pass with P = 18 columns whose
    sensitivity is *reset* at the start of each interval: on interval j,
    ``S_{s_j} = 0`` and ``S`` then tracks ``∂z_k/∂Θ_j``; the gradient of Θ_j collects
    ``(1/N) Σ_{k ∈ interval j} dℓ_k/dΘ_j`` only. The loss incurred after the interval
    ends — the cost-to-go through which Θ_j keeps acting on the state — is never credited
    to Θ_j: the paper's temporal-credit failure mode. For J = 1 it equals ``dt_fixed``.
``dt_adaptive_ctg``
    Time-varying gains, one separate sensitivity pass per interval j, from its start
    ``s_j`` to the horizon's end (the pass re-simulates from the stored state ``z_{s_j}``
    alongside its sensitivity; ``B_k`` enters only while k is inside interval j). Exact
    cost-to-go gradient ``(1/N) Σ_{k ≥ s_j} dℓ_k/dΘ_j``, equal to the adjoint's, at a cost
    of ``Σ_j (N − s_j) ≈ J N / 2`` step linearisations — quadratic in the horizon when
    the update rate is fixed (J ∝ N).

Gauss–Newton matrix (``gauss_newton=True``, paper §III-A): for the quadratic loss
``ℓ_k = e_kᵀ diag(w) e_k`` of :class:`~metatune_torch.loss.TrackingLoss`, residuals
``e = (e_x (12), e_x̂ (18), e_u (4))`` and weights ``w = (w_x, w_x̂, λ_u·1₄)``, the
residual sensitivity is ``E_k = ∂e_k/∂(z_k, u_k) · [S_k; du_k/dΘ]`` (34 × P) and::

    H = (2/N) Σ_k E_kᵀ diag(w) E_k   =   (1/N) Σ_k S̃_kᵀ W_k S̃_k,
    S̃_k = [S_k; du_k/dΘ] (46 × P),   W_k = 2 C_kᵀ diag(w) C_k,   C_k = ∂e_k/∂(z_k, u_k)

— the Hessian of the per-task loss ``L_b`` with the second-order terms of the residuals
dropped (so it is PSD and has the same scale as the gradient). ``E_k`` is the
``torch.func.jvp`` of the loss module's ``errors`` along the P columns. For the
time-varying variants H is the per-interval diagonal block: the sum runs over the same
steps as that interval's gradient (history: its own interval; ctg: ``k ≥ s_j``).
:func:`attenuate` then damps a gradient along H's weakly excited directions.

Units: the gradient is in units of the loss per unit of each gain (``gains.py``); H in
loss per (gain unit)². Both live in raw gain coordinates — transform them with
:func:`to_log_coordinates` before attenuating when optimising log-gains.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple, Optional

import torch

from . import layout as L
from .closed_loop import ClosedLoop, CrashCriteria, Rollout, closed_loop_step, module_vjp
from .gain_sources import schedule_index, validate_schedule
from .rollout import validate_inputs

VARIANTS = ("dt_base", "dt_fixed", "dt_adaptive_history", "dt_adaptive_ctg")
Z_DIM = L.X_DIM + L.XH_DIM  # 123


class StepJacobians(NamedTuple):
    """Jacobians of one control step at ``(z_k, Θ)``, batched over B tasks.

    A      (B,123,123)  ∂z_{k+1}/∂z_k (rotation blocks w.r.t. the 9 raw matrix entries)
    B      (B,123,18)  ∂z_{k+1}/∂Θ
    du_dz  (B,4,123)   ∂u_k/∂z_k   (zero in the x columns: the controller reads x̂ only)
    du_dth (B,4,18)   ∂u_k/∂Θ     (zero in the ψ columns)
    dl_dz  (B,123)     dℓ_k/dz_k, total (through u_k as well)
    dl_dth (B,18)     dℓ_k/dΘ, total (through u_k; zero in the ψ columns)
    """

    A: torch.Tensor
    B: torch.Tensor
    du_dz: torch.Tensor
    du_dth: torch.Tensor
    dl_dz: torch.Tensor
    dl_dth: torch.Tensor


def _rows(t: torch.Tensor, R: int) -> torch.Tensor:
    """Repeat each task's row R times: (B, …) -> (B·R, …), task-major."""
    return t[:, None].expand(t.shape[0], R, *t.shape[1:]).reshape(t.shape[0] * R, *t.shape[1:])


def step_jacobians(loop: ClosedLoop, x, xh, u, y_next, x_next, r, d, n_next, gains) -> StepJacobians:
    """The Jacobians of step k (see :class:`StepJacobians`) from its stored values.

    Inputs as :func:`closed_loop_step` takes and returns them: ``x`` (B,95), ``xh`` (B,28),
    ``u`` (B,4), ``y_next`` (B,15), ``x_next`` (B,95), ``r`` (B,25), ``d`` (B,6),
    ``n_next`` (B,9), ``gains`` (B,18). Rows of a Jacobian are transposed-Jacobian products
    with unit cotangents, so each module's ``vjp`` runs once on a batch of B·(rows).
    """
    B_, dtype, dev = x.shape[0], x.dtype, x.device
    f_vjp = module_vjp(loop.dynamics, 3)
    g_vjp = module_vjp(loop.measurement, 2)
    o_vjp = module_vjp(loop.observer, 4)
    h_vjp = module_vjp(loop.controller, 3)
    l_vjp = module_vjp(loop.loss, 5)
    nx, nxh = L.X_DIM, L.XH_DIM
    psi, theta = gains[:, L.G_PSI], gains[:, L.G_THETA]

    # rows of ∂x̂_{k+1}/∂(·): x̂⁺ = o(x̂, u, g(x⁺, n⁺); ψ) reaches x only through y⁺ = g(x⁺)
    G_xh = torch.eye(nxh, dtype=dtype, device=dev).expand(B_, nxh, nxh).reshape(B_ * nxh, nxh)
    gxh_o, gu_o, gy_o, gpsi = o_vjp(_rows(xh, nxh), _rows(u, nxh), _rows(y_next, nxh), _rows(psi, nxh), G_xh)
    gx_m, _ = g_vjp(_rows(x_next, nxh), _rows(n_next, nxh), gy_o)
    # rows of ∂x_{k+1}/∂(·) (unit cotangents) and of ∂x̂_{k+1}/∂(·) through x_{k+1}, in one call
    G_x = torch.cat((torch.eye(nx, dtype=dtype, device=dev).expand(B_, nx, nx),
                     gx_m.reshape(B_, nxh, nx)), dim=1).reshape(B_ * Z_DIM, nx)
    gx_f, gu_f, _ = f_vjp(_rows(x, Z_DIM), _rows(u, Z_DIM), _rows(d, Z_DIM), G_x)
    gx_l, gxh_l, gu_l, _, _ = l_vjp(x, xh, u, r, d, x.new_ones(B_))

    # one controller call serves the 123 state rows, the 4 rows of ∂u/∂(x̂, θ) and the loss row
    gu_z = gu_f.reshape(B_, Z_DIM, 4)
    gu_z = torch.cat((gu_z[:, :nx], gu_z[:, nx:] + gu_o.reshape(B_, nxh, 4)), dim=1)
    gu = torch.cat((gu_z, torch.eye(4, dtype=dtype, device=dev).expand(B_, 4, 4), gu_l[:, None]), dim=1)
    R_ = Z_DIM + 5
    gxh_h, _, gth = h_vjp(_rows(xh, R_), _rows(r, R_), _rows(theta, R_), gu.reshape(B_ * R_, 4))
    gxh_h, gth = gxh_h.reshape(B_, R_, nxh), gth.reshape(B_, R_, 12)

    gxh_z = torch.cat((x.new_zeros(B_, nx, nxh), gxh_o.reshape(B_, nxh, nxh)), dim=1)
    A = torch.cat((gx_f.reshape(B_, Z_DIM, nx), gxh_z + gxh_h[:, :Z_DIM]), dim=-1)
    zero_psi = x.new_zeros(B_, nx, 6)
    Bm = torch.cat((gth[:, :Z_DIM], torch.cat((zero_psi, gpsi.reshape(B_, nxh, 6)), dim=1)), dim=-1)
    du_dz = torch.cat((x.new_zeros(B_, 4, nx), gxh_h[:, Z_DIM:Z_DIM + 4]), dim=-1)
    du_dth = torch.cat((gth[:, Z_DIM:Z_DIM + 4], x.new_zeros(B_, 4, 6)), dim=-1)
    dl_dz = torch.cat((gx_l, gxh_l + gxh_h[:, -1]), dim=-1)
    dl_dth = torch.cat((gth[:, -1], x.new_zeros(B_, 6)), dim=-1)
    return StepJacobians(A, Bm, du_dz, du_dth, dl_dz, dl_dth)


def difftune_loop(loop: ClosedLoop) -> ClosedLoop:
    """``loop`` with the DiffTune baseline's loss: the estimation weights ``w_x̂`` zero.

    Needs a loss module with ``weights`` (a :class:`~metatune_torch.loss.LossWeights`) and
    ``vehicle``, like :class:`~metatune_torch.loss.TrackingLoss`.
    """
    loss = loop.loss
    weights = getattr(loss, "weights", None)
    if weights is None or not hasattr(weights, "without_observer_terms") or not hasattr(loss, "vehicle"):
        raise TypeError("dt_base needs a TrackingLoss-like loss module (with .weights.without_observer_terms() "
                        f"and .vehicle), got {type(loss).__name__}")
    return replace(loop, loss=type(loss)(loss.vehicle, weights.without_observer_terms()))


class SensitivityResult(NamedTuple):
    """What :func:`forward_sensitivity` returns.

    loss          (B,)        per-task loss ``L_b = (1/N) Σ ℓ_k`` (dt_base: its DiffTune loss)
    grad          (B,J,18)    the variant's ``dL_b/dΘ`` (zero for crashed tasks, like the adjoint)
    rollout       Rollout     the trajectory (no graph), ``crashed`` flags included
    gauss_newton  (B,J,18,18) or None; per-interval Gauss–Newton block (zero for crashed tasks)
    """

    loss: torch.Tensor
    grad: torch.Tensor
    rollout: Rollout
    gauss_newton: Optional[torch.Tensor]


@dataclass
class _Pass:
    """Sensitivity state of one forward pass: ``S`` (B,123,P) w.r.t. the P chosen gain columns
    of one interval, and that interval's accumulated gradient and Gauss–Newton block."""

    S: torch.Tensor
    grad: torch.Tensor          # (B,P)
    H: Optional[torch.Tensor]   # (B,P,P)


def _gn_weights(loss, like):
    w = loss.weights
    return like.new_tensor(tuple(w.w_x) + tuple(w.w_xh) + (w.lambda_u,) * 4)


def _accumulate(p: _Pass, jac: StepJacobians, cols: slice, direct: bool, gn_args) -> None:
    """Add step k's loss gradient (and GN term) to ``p`` and advance ``S_k -> S_{k+1}``.

    ``cols``: the gain columns tracked; ``direct``: whether Θ_{j(k)} is this pass's
    interval (only then do ∂F/∂Θ and ∂ℓ/∂Θ enter; otherwise Θ_j acts through S_k alone).
    ``gn_args``: ``(loss module, x, x̂, u, r, d, w)`` of step k, or None for no GN term.
    """
    S = p.S
    p.grad += (jac.dl_dz[:, None] @ S)[:, 0]
    if direct:
        p.grad += jac.dl_dth[:, cols]
    if gn_args is not None:
        loss, x, xh, u, r, d, w = gn_args
        U = jac.du_dz @ S
        if direct:
            U = U + jac.du_dth[:, :, cols]

        def errors(tx, txh, tu):
            return torch.cat(loss.errors(tx, txh, tu, r, d), dim=-1)

        def column(sx, sxh, su):  # one tangent column through the residuals
            return torch.func.jvp(errors, (x, xh, u), (sx, sxh, su))[1]

        E = torch.func.vmap(column, in_dims=2, out_dims=2)(S[:, :L.X_DIM], S[:, L.X_DIM:], U)  # (B,34,P)
        p.H += E.transpose(1, 2) @ (w[:, None] * E)
    p.S = torch.baddbmm(jac.B[:, :, cols], jac.A, S) if direct else jac.A @ S


def forward_sensitivity(loop: ClosedLoop, gains: torch.Tensor, x0, xh0, ref, dist, noise, variant: str = "dt_fixed",
                        gauss_newton: bool = False, crash: CrashCriteria = CrashCriteria()) -> SensitivityResult:
    """Per-task loss and its forward-sensitivity gradient w.r.t. the gain schedule.

    ``gains`` (B,J,18): J = 1 for ``dt_base`` and ``dt_fixed``, any J for the adaptive
    variants (interval ``j(k) = ⌊k J / N⌋`` as in the rollout). Inputs ``x0`` (B,18),
    ``xh0`` (B,24), ``ref`` (B,N,25), ``dist`` (B,N,6), ``noise`` (B,N+1,9) as for
    :func:`~metatune_torch.adjoint.adjoint_loss`. ``variant`` is one of :data:`VARIANTS`
    (module docstring). No autograd graph is built; the result carries plain tensors.
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {list(VARIANTS)}, got {variant!r}")
    B, N = validate_inputs(x0, xh0, ref, dist, noise)
    validate_schedule(gains, B, N)
    J = gains.shape[1]
    if variant in ("dt_base", "dt_fixed") and J != 1:
        raise ValueError(f"{variant} tunes fixed gains: gains must have J = 1 interval, got shape {tuple(gains.shape)}")
    if variant == "dt_base":
        loop = difftune_loop(loop)
    if gauss_newton and not (hasattr(loop.loss, "errors") and hasattr(loop.loss, "weights")):
        raise TypeError("gauss_newton needs a loss module with errors() and weights (like TrackingLoss)")
    cols = L.G_THETA if variant == "dt_base" else slice(0, L.GAIN_DIM)  # the tangent columns of Θ
    P = cols.stop - cols.start
    jl = schedule_index(N, J).tolist()
    starts = [jl.index(j) for j in range(J)]
    gains = gains.detach()
    w = _gn_weights(loop.loss, x0) if gauss_newton else None

    def new_pass():
        return _Pass(S=x0.new_zeros(B, Z_DIM, P), grad=x0.new_zeros(B, P),
                     H=x0.new_zeros(B, P, P) if gauss_newton else None)

    grad = x0.new_zeros(B, J, L.GAIN_DIM)
    H = x0.new_zeros(B, J, L.GAIN_DIM, L.GAIN_DIM) if gauss_newton else None

    def close(j, p):
        grad[:, j, cols] = p.grad / N
        if H is not None:
            H[:, j, cols, cols] = p.H * (2.0 / N)

    def sweep(j_target, k0, x, xh, record=None):
        """Steps k0..N-1 from state (x, xh) at k0. ``j_target`` None: history mode (the pass
        follows the current interval and resets at each start); else the pass for Θ_j."""
        p = new_pass()
        for k in range(k0, N):
            j = jl[k]
            if j_target is None and k == starts[j]:
                if k > k0:
                    close(j - 1, p)
                p = new_pass()
            th = gains[:, j]
            r, d, n = ref[:, k], dist[:, k], noise[:, k + 1]
            u, ell, x_n, y_n, xh_n = closed_loop_step(loop, x, xh, r, d, n, th)
            jac = step_jacobians(loop, x, xh, u, y_n, x_n, r, d, n, th)
            gn_args = (loop.loss, x, xh, u, r, d, w) if gauss_newton else None
            _accumulate(p, jac, cols, j_target is None or j == j_target, gn_args)
            if record is not None:
                record.append((x_n, xh_n, y_n, u, ell))
            x, xh = x_n, xh_n
        close(jl[N - 1] if j_target is None else j_target, p)

    with torch.no_grad():
        record = []
        sweep(None if variant == "dt_adaptive_history" else 0, 0, x0, xh0, record)
        X = torch.stack([x0] + [s[0] for s in record], 1)
        XH = torch.stack([xh0] + [s[1] for s in record], 1)
        if variant == "dt_adaptive_ctg":
            for j in range(1, J):
                sweep(j, starts[j], X[:, starts[j]], XH[:, starts[j]])
        Y = torch.stack([loop.measurement.step(x0, noise[:, 0])] + [s[2] for s in record], 1)
        U = torch.stack([s[3] for s in record], 1)
        ell = torch.stack([s[4] for s in record], 1)
        crashed, first = crash.summarise(X, ref)
        # a diverged task gets zero gradient (as in the adjoint) so it never poisons a step
        grad = torch.where(crashed[:, None, None], torch.zeros_like(grad), grad)
        if H is not None:
            H = torch.where(crashed[:, None, None, None], torch.zeros_like(H), H)
    ro = Rollout(x=X, xh=XH, u=U, y=Y, ell=ell, loss=ell.mean(1), gains=gains, features=None,
                 crashed=crashed, crash_step=first)
    return SensitivityResult(ro.loss, grad, ro, H)


def attenuate(grad: torch.Tensor, H: torch.Tensor, rel_eps: float = 1e-3) -> torch.Tensor:
    """Shrink ``grad`` along the weakly excited directions of the Gauss–Newton matrix ``H``.

    With ``H = V diag(λ) Vᵀ`` (λ clamped at 0 against round-off) and ``λ_max`` its largest
    eigenvalue, returns ``V diag(λ_i / (λ_i + rel_eps·λ_max)) Vᵀ grad``: a component along
    an eigenvector with ``λ_i ≫ rel_eps·λ_max`` passes almost unchanged, one along a
    direction the rollout barely excites (``λ_i ≪ rel_eps·λ_max``) is scaled by
    ≈ ``λ_i / (rel_eps·λ_max)``, and one along H's null space is removed. It is a
    Levenberg–Marquardt-style filter ``(H + μI)⁻¹ H`` with ``μ = rel_eps·λ_max``, so the
    update keeps the gradient's scale in well-identified directions. Where ``H = 0``
    (no information, e.g. a crashed task) ``grad`` is returned unchanged.

    Shapes: ``grad`` (…, P), ``H`` (…, P, P) symmetric PSD, leading dims broadcast
    (e.g. (B,J,18) with (B,J,18,18)). Use the coordinates you optimise in
    (:func:`to_log_coordinates`): the filter is not invariant to rescaling the gains.
    """
    if not rel_eps > 0:
        raise ValueError(f"rel_eps must be > 0, got {rel_eps}")
    Hs = 0.5 * (H + H.transpose(-1, -2))
    lam, V = torch.linalg.eigh(Hs)
    lam = lam.clamp_min(0)
    lam_max = lam[..., -1:]
    factor = torch.where(lam_max > 0, lam / (lam + rel_eps * lam_max).clamp_min(torch.finfo(lam.dtype).tiny),
                         torch.ones_like(lam))
    coeff = (V.transpose(-1, -2) @ grad.unsqueeze(-1)).squeeze(-1)
    return (V @ (factor * coeff).unsqueeze(-1)).squeeze(-1)


def to_log_coordinates(grad: torch.Tensor, H: torch.Tensor, gains: torch.Tensor):
    """``(grad, H)`` in log-gain coordinates ``η = log Θ``: ``∂L/∂η = Θ∘∂L/∂Θ`` and
    ``H_η = D H D`` with ``D = diag(Θ)`` (the Gauss–Newton part; the first-order term
    ``diag(Θ∘∂L/∂Θ)`` of the exact Hessian is dropped like the residual curvature).
    Shapes (…, P), (…, P, P), (…, P)."""
    return gains * grad, gains.unsqueeze(-1) * H * gains.unsqueeze(-2)
