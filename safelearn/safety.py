"""Moments of the control barrier condition CBC⁽ʳ⁾ and the chance constraint (3.7), batched.

Under the matrix normal belief vec F(x) ~ N(vec M, B ⊗ A) of a :class:`~safelearn.models.base.DynamicsModel`,
the control barrier condition of a :class:`~safelearn.barriers.Barrier` h with gains k_alpha = (k1[, k2]),

    r = 1:  CBC⁽¹⁾(x, u) = ∇hᵀF(x)ū + k1·h(x)                                   (Gaussian)
    r = 2:  CBC⁽²⁾(x, u) = ∇ₓ(L_f h)ᵀF(x)ū + k1·h(x) + k2·L_f h(x),  L_f h = ∇hᵀF(x)e0   (not Gaussian)

is a random variable through the posterior sample path F (p = ∇ₓ(L_f h) = ∇²h·f + (∂f/∂x)ᵀ∇h is the gradient
of the sampled drift, which exists in mean square for the RBF kernel; a Monte-Carlo check draws F jointly at x
and x ± ε e_d and forms p by central differences). Its mean is affine, its variance quadratic in ū = [1; u]:

    E[CBC⁽ʳ⁾] = cᵀū,   Var[CBC⁽ʳ⁾] = ūᵀQū,   Q = LLᵀ ⪰ 0               (DESIGN §2.2-§2.3, thesis (3.6))

Both are exact (no sampling, no linearisation). For r = 2 write CBC⁽²⁾ = wᵀū with the random vector
w_j = pᵀF e_j + δ_{j0}(k1·h + k2·L_f h), p = ∇ₓ(L_f h); then c = E[w] and Q = Cov(w), computed by Isserlis'
theorem from the jointly Gaussian (p, F e_0..m, L_f h). So one (c, Q, L) per state serves every action; each
action then costs O((1+m)²). The chance constraint (3.7) is a second-order cone in u:

    c⁽ʳ⁾(x, u) = κ·‖Lᵀū‖ + ζ − cᵀū,   admit (x, u)  ⇔  c⁽ʳ⁾(x, u) < 0                        (3.7)

with κ = √(p/(1−p)) (Cantelli, thesis (3.6): a valid bound for any r) or κ = Φ⁻¹(p) (``bound="gaussian"``:
the exact quantile for r = 1, where CBC⁽¹⁾ is Gaussian; for r = 2 CBC⁽²⁾ is not Gaussian and the Gaussian
factor is only a heuristic with no guarantee).

Fail safe: a NaN or inf anywhere (in the model's jet, the barrier, c, Q, the action) or a failed
factorisation of Q makes the pair's constraint +inf, so it is rejected, and ``verify`` counts it in
``Verification.n_failed``. Relative degree r > 2 raises ``NotImplementedError``.

Public functions (inputs: a model, a barrier, states x (b, n) or (n,), actions u (b, m) or (m,); a single
state is broadcast against many actions and vice versa; everything is float64 torch; outputs are batched):

    cbc_form(model, barrier, x) -> CBCForm(c (b, 1+m), Q (b, 1+m, 1+m), L (b, 1+m, 1+m), ok (b,) bool)
    cbc_forms(model, barriers, x) -> SetForm(c (b, J, 1+m), Q, L (b, J, 1+m, 1+m), ok (b, J))   a BarrierSet
    cbc_moments(model, barrier, x, u) -> (mean (b,), var (b,))            NaN where the form is not ok
    confidence_factor(p, bound="cantelli") -> float > 0                   √(p/(1−p)) or Φ⁻¹(p) (p > 0.5)
    chance_constraint(form, u, p, zeta, bound="cantelli") -> (b,)         (3.7); +inf where not computable
    verify(model, barrier, x, u, p, zeta, bound="cantelli") -> Verification(admit, c, mean, var, n_failed)

Example (Mountain Car, relative degree 2)::

    import torch
    from safelearn.envs import MountainCarEnv
    from safelearn.models.mvgp import MatrixVariateGP
    from safelearn.safety import cbc_form, cbc_moments, verify

    env = MountainCarEnv()
    gen = torch.Generator().manual_seed(0)
    X = torch.stack([-1.1 + 1.1 * torch.rand(40, generator=gen, dtype=torch.float64),
                     0.12 * torch.rand(40, generator=gen, dtype=torch.float64) - 0.06], 1)   # (k, n)
    U = 2 * torch.rand(40, 1, generator=gen, dtype=torch.float64) - 1                       # (k, m)
    model = MatrixVariateGP(n=2, m=1).fit(X, U, env.xdot(X, U))
    x = torch.tensor([[-0.75, -0.03], [-0.5, 0.0]], dtype=torch.float64)                   # (b, n)
    u = torch.tensor([[1.0], [-1.0]], dtype=torch.float64)                                  # (b, m)
    mean, var = cbc_moments(model, env.barrier, x, u)     # E and Var of CBC⁽²⁾(x_i, u_i), each (b,)
    res = verify(model, env.barrier, x, u, p=0.95, zeta=0.01)   # res.admit (b,) bool, res.c (b,) = (3.7)
    form = cbc_form(model, env.barrier, x[0])             # one state: E = form.c ū, Var = ūᵀ form.Q ū
"""

from numbers import Real
from statistics import NormalDist
from typing import NamedTuple

import torch
from torch import Tensor

from safelearn.barriers import Barrier, BarrierSet, as_set
from safelearn.errors import ArgumentError
from safelearn.models.base import DynamicsModel, Jet, Posterior
from safelearn.moments import form_r1, form_r2, project_psd

BOUNDS = ("cantelli", "gaussian")


class CBCForm(NamedTuple):
    """The moments of CBC⁽ʳ⁾ at a batch of states as a form in ū = [1; u].

    Attributes:
        c: (b, 1+m) E[CBC⁽ʳ⁾(x, u)] = c · ū.
        Q: (b, 1+m, 1+m) Var[CBC⁽ʳ⁾(x, u)] = ūᵀQū, projected onto the PSD cone.
        L: (b, 1+m, 1+m) a factor with Q = LLᵀ.
        ok: (b,) bool; False where anything was non-finite or the factorisation failed (then reject; c, Q
            and L are NaN in those rows).
    """

    c: Tensor
    Q: Tensor
    L: Tensor
    ok: Tensor


class SetForm(NamedTuple):
    """The forms of CBC_j⁽ʳʲ⁾ at b states for the J barriers of a `BarrierSet`: J stacked `CBCForm`s.

    Attributes:
        c: (b, J, 1+m) E[CBC_j(x, u)] = c_j · ū.
        Q: (b, J, 1+m, 1+m) Var[CBC_j(x, u)] = ūᵀQ_jū.
        L: (b, J, 1+m, 1+m) Q_j = L_jL_jᵀ.
        ok: (b, J) bool, as `CBCForm.ok` per barrier.
    """

    c: Tensor
    Q: Tensor
    L: Tensor
    ok: Tensor

    def barrier(self, j: int) -> CBCForm:
        """The form of barrier j alone."""
        return CBCForm(self.c[:, j], self.Q[:, j], self.L[:, j], self.ok[:, j])

    def rows(self, index: Tensor | slice) -> "SetForm":
        """The forms at a subset of the states."""
        return SetForm(*(t[index] for t in self))


class Verification(NamedTuple):
    """Result of :func:`verify` for b state-action pairs.

    Attributes:
        admit: (b,) bool, c⁽ʳ⁾(x, u) < 0 and finite.
        c: (b,) the chance constraint (3.7); +inf where it could not be computed.
        mean: (b,) E[CBC⁽ʳ⁾(x, u)]; NaN where it could not be computed.
        var: (b,) Var[CBC⁽ʳ⁾(x, u)]; NaN where it could not be computed.
        n_failed: number of pairs rejected because something was non-finite or failed.
    """

    admit: Tensor
    c: Tensor
    mean: Tensor
    var: Tensor
    n_failed: int


def cbc_form(model: DynamicsModel, barrier: Barrier, x: Tensor) -> CBCForm:
    """(c, Q, L) of CBC⁽ʳ⁾ at states x, r = barrier.relative_degree ∈ {1, 2} (DESIGN §2.2-§2.3).

    r = 1: c = Mᵀ∇h + k1·h·e0, Q = (∇hᵀA∇h)·B.
    r = 2: c_j = E[w_j], Q_jk = Cov(w_j, w_k) with w_j = pᵀq_j + δ_{j0}(k1·h + k2·L_f h), q_j = F(x)e_j,
    p = ∇ₓ(L_f h), by Isserlis' theorem for the jointly Gaussian (p, q_0..m, L_f h):

        E[pᵀq_j]             = μ_pᵀμ_j + tr P_j,                  P_j = Cov(p, q_j) = B_0j·HA + G_j(Aa)ᵀ
        Cov(pᵀq_j, pᵀq_k)    = B_jk·μ_pᵀAμ_p + μ_pᵀP_jᵀμ_k + μ_jᵀP_kμ_p + μ_jᵀΣ_pμ_k
                               + B_jk·tr(Σ_pA) + tr(P_kP_j)
        Cov(pᵀq_j, L_f h)    = B_j0·μ_pᵀAa + μ_jᵀCov(p, L_f h)

    with a = ∇h, H = ∇²h, μ_j = M e_j, μ_p = H M e0 + Jᵀa, Σ_p = β·HAH + (HAa)gᵀ + g(HAa)ᵀ + (aᵀAa)·β12,
    Cov(p, L_f h) = β·HAa + (aᵀAa)·g, Var(L_f h) = (aᵀAa)·β, β = B_00 (Jet of the model).
    Q is symmetrised and projected onto the PSD cone (eigenvalues clamped at 0), and L = V·diag(√λ).

    Args:
        model: the dynamics belief (n, m).
        barrier: a barrier of relative degree 1 or 2 with k_alpha of length r.
        x: (b, n) states, or (n,) for one state.

    Returns:
        CBCForm with c (b, 1+m), Q (b, 1+m, 1+m), L (b, 1+m, 1+m), ok (b,).

    Raises:
        ArgumentError: x of the wrong shape, or k_alpha not of length r.
        NotImplementedError: relative degree other than 1 or 2.
    """
    r, _ = _check_barrier(barrier)
    x = _as_states(x, model.n)
    return _form(model.posterior(x) if r == 1 else model.jet(x), barrier, x)


def cbc_forms(model: DynamicsModel, barriers: Barrier | BarrierSet, x: Tensor) -> SetForm:
    """The form of every barrier of a set at states x, from one evaluation of the model (its jet, if any barrier
    has relative degree 2): `cbc_form` of each barrier, stacked (J = 1 gives `cbc_form`'s numbers bit for bit).

    Args:
        model: the dynamics belief (n, m).
        barriers: a BarrierSet (or one Barrier) of relative degrees 1 and 2.
        x: (b, n) states, or (n,) for one state.

    Returns:
        SetForm with c (b, J, 1+m), Q and L (b, J, 1+m, 1+m), ok (b, J).
    """
    barriers = as_set(barriers)
    degrees = [_check_barrier(barrier)[0] for barrier in barriers]
    x = _as_states(x, model.n)
    belief = model.jet(x) if 2 in degrees else model.posterior(x)
    forms = [_form(belief, barrier, x) for barrier in barriers]
    return SetForm(*(torch.stack(parts, dim=1) for parts in zip(*forms, strict=True)))


def _form(belief: Posterior | Jet, barrier: Barrier, x: Tensor) -> CBCForm:
    """`cbc_form` of one barrier from the model's posterior (r = 1) or jet (r = 1 or 2) at x (b, n)."""
    r, k_alpha = _check_barrier(barrier)
    h = barrier.h(x)  # (b,)
    a = barrier.grad(x)  # (b, n)
    if r == 1:
        c, Q, ok = form_r1(belief, h, a, k_alpha)
    else:
        c, Q, ok = form_r2(belief, h, a, barrier.hess(x), k_alpha)
    c, L, ok = project_psd(c, Q, ok)
    return CBCForm(c=c, Q=L @ L.mT, L=L, ok=ok)


def cbc_moments(model: DynamicsModel, barrier: Barrier, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and variance of CBC⁽ʳ⁾(x_i, u_i): E = cᵀū, Var = ūᵀQū = ‖Lᵀū‖² (see :func:`cbc_form`).

    Args:
        model: the dynamics belief (n, m).
        barrier: relative degree 1 or 2.
        x: (b, n) states or (n,); a single state is broadcast against many actions.
        u: (b, m) actions or (m,); a single action is broadcast against many states.

    Returns:
        mean (b,) and var (b,), NaN where the form is not ok or the action is not finite.
    """
    x, u = as_pair(model, x, u)
    form, u = broadcast(cbc_form(model, barrier, x), u)
    mean, var, _ = evaluate_form(form, u)
    return mean, var


def confidence_factor(p: float, bound: str = "cantelli") -> float:
    """The factor κ of the chance constraint (3.6)-(3.7).

    Args:
        p: confidence level in (0, 1).
        bound: "cantelli" for κ = √(p/(1−p)) (thesis (3.6), valid for any distribution), or "gaussian" for
            κ = Φ⁻¹(p) (exact for r = 1, where CBC⁽¹⁾ is Gaussian; only a heuristic for r = 2).

    Returns:
        κ > 0 as a float.

    Raises:
        ArgumentError: p outside (0, 1), ``bound="gaussian"`` with p <= 0.5 (Φ⁻¹(p) <= 0: more uncertainty would
            admit more), or an unknown bound.
    """
    p = _check_p(p)
    if bound == "cantelli":
        return (p / (1.0 - p)) ** 0.5
    if bound == "gaussian":
        kappa = NormalDist().inv_cdf(p)
        if not kappa > 0.0:
            raise ArgumentError(
                f"p={p!r} with bound='gaussian' gives a zero or negative confidence factor Φ⁻¹(p) = {kappa:.3g} "
                "(more uncertainty would admit more); allowed: p > 0.5"
            )
        return kappa
    raise ArgumentError(f"bound must be one of {BOUNDS}; got {bound!r}")


def chance_constraint(form: CBCForm, u: Tensor, p: float, zeta: float, bound: str = "cantelli") -> Tensor:
    """c⁽ʳ⁾(x, u) = κ·‖Lᵀū‖ + ζ − cᵀū, thesis (3.7); the pair is admitted iff this is < 0.

    Args:
        form: CBCForm of batch b (or 1, broadcast against the actions).
        u: (b, m) actions or (m,) (broadcast against the states).
        p: confidence level in (0, 1).
        zeta: margin ζ >= 0.
        bound: "cantelli" or "gaussian" (see :func:`confidence_factor`).

    Returns:
        (b,) constraint values; +inf where the form is not ok or anything is non-finite.
    """
    kappa = confidence_factor(p, bound)
    zeta = _check_zeta(zeta)
    m = form.c.shape[-1] - 1
    u = _as_actions(u, m)
    form, u = broadcast(form, u)
    _, _, c = evaluate_form(form, u, kappa, zeta)
    return c


def verify(
    model: DynamicsModel,
    barrier: Barrier,
    x: Tensor,
    u: Tensor,
    p: float,
    zeta: float,
    bound: str = "cantelli",
) -> Verification:
    """Verify state-action pairs against the chance constraint (3.7): admit iff c⁽ʳ⁾(x, u) < 0 (finite).

    The form (c, Q, L) is built once per row of x; a single state (x of shape (n,) or (1, n)) is
    broadcast against many actions, a single action against many states.

    Args:
        model: the dynamics belief (n, m).
        barrier: relative degree 1 or 2.
        x: (b, n) states or (n,).
        u: (b, m) actions or (m,).
        p: confidence level in (0, 1).
        zeta: margin ζ >= 0.
        bound: "cantelli" (thesis (3.6)) or "gaussian" (exact for r = 1 only).

    Returns:
        Verification(admit (b,), c (b,), mean (b,), var (b,), n_failed).
    """
    kappa = confidence_factor(p, bound)
    zeta = _check_zeta(zeta)
    x, u = as_pair(model, x, u)
    form, u = broadcast(cbc_form(model, barrier, x), u)
    mean, var, c = evaluate_form(form, u, kappa, zeta)
    failed = torch.isinf(c)
    return Verification(admit=c < 0, c=c, mean=mean, var=var, n_failed=int(failed.sum()))


# ----------------------------------------------------------------------------------------------- internals


def evaluate_form(
    form: CBCForm | SetForm, u: Tensor, kappa: float = 0.0, zeta: float = 0.0
) -> tuple[Tensor, Tensor, Tensor]:
    """mean = cᵀū, var = ‖Lᵀū‖², c⁽ʳ⁾ = κ√var + ζ − mean (3.7) at actions u (b, m): each (b,) for a CBCForm,
    (b, J) for a SetForm (one value per barrier); NaN / NaN / +inf where not computable."""
    if isinstance(form, SetForm):  # each barrier by the arithmetic of one
        parts = [evaluate_form(form.barrier(j), u, kappa, zeta) for j in range(form.c.shape[1])]
        return tuple(torch.stack(values, dim=-1) for values in zip(*parts, strict=True))
    ubar = torch.cat([torch.ones_like(u[:, :1]), u], dim=1)  # (b, 1+m)
    mean = (form.c * ubar).sum(-1)
    Ltu = torch.einsum("bji,bj->bi", form.L, ubar)  # (b, 1+m)
    var = (Ltu * Ltu).sum(-1)
    c = kappa * var.sqrt() + zeta - mean
    ok = form.ok & torch.isfinite(ubar).all(-1) & torch.isfinite(c)
    nan = torch.full_like(mean, float("nan"))
    return (
        torch.where(ok, mean, nan),
        torch.where(ok, var, nan),
        torch.where(ok, c, torch.full_like(c, float("inf"))),
    )


def _check_barrier(barrier: Barrier) -> tuple[int, Tensor]:
    r = int(barrier.relative_degree)
    if r not in (1, 2):
        raise NotImplementedError(
            f"CBC moments are implemented for relative degree 1 and 2; barrier has relative_degree={r}"
        )
    k_alpha = torch.as_tensor(barrier.k_alpha, dtype=torch.float64).reshape(-1)
    if k_alpha.numel() != r:
        raise ArgumentError(f"barrier.k_alpha must have length relative_degree={r}; got {k_alpha.tolist()}")
    return r, k_alpha


def _check_p(p: float) -> float:
    if isinstance(p, bool) or not isinstance(p, Real) or not 0.0 < float(p) < 1.0:
        raise ArgumentError(f"p must be a probability in the open interval (0, 1); got {p!r}")
    return float(p)


def _check_zeta(zeta: float) -> float:
    if isinstance(zeta, bool) or not isinstance(zeta, Real) or not 0.0 <= float(zeta) < float("inf"):
        raise ArgumentError(f"zeta must be a finite number >= 0; got {zeta!r}")
    return float(zeta)


def _as_states(x: Tensor, n: int) -> Tensor:
    """(b, n) or (n,) -> (b, n) float64."""
    x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[1] != n or x.shape[0] == 0:
        raise ArgumentError(f"x must have shape (batch, n={n}) or (n,) with batch >= 1; got {tuple(x.shape)}")
    return x


def _as_actions(u: Tensor, m: int) -> Tensor:
    """(b, m) or (m,) -> (b, m) float64."""
    u = torch.as_tensor(u, dtype=torch.float64)
    if u.ndim == 1 and u.shape[0] == m:
        u = u[None]
    if u.ndim != 2 or u.shape[1] != m or u.shape[0] == 0:
        raise ArgumentError(f"u must have shape (batch, m={m}) or (m,) with batch >= 1; got {tuple(u.shape)}")
    return u


def as_pair(model: DynamicsModel, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
    x, u = _as_states(x, model.n), _as_actions(u, model.m)
    bx, bu = x.shape[0], u.shape[0]
    if bx != bu and 1 not in (bx, bu):
        raise ArgumentError(
            f"x and u must have the same batch size or one of them batch 1; got x {tuple(x.shape)}, "
            f"u {tuple(u.shape)}"
        )
    return x, u


def broadcast(form: CBCForm | SetForm, u: Tensor) -> tuple[CBCForm | SetForm, Tensor]:
    """Broadcast a form of batch 1 against many actions, or one action against a batch of forms."""
    bf, bu = form.c.shape[0], u.shape[0]
    if bf == bu:
        return form, u
    if bf == 1:
        return type(form)(*(t.expand(bu, *t.shape[1:]) for t in form)), u
    if bu == 1:
        return form, u.expand(bf, -1)
    raise ArgumentError(f"form batch {bf} and u batch {bu} differ and neither is 1")
