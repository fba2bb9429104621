"""Neural-ODE state-space model: a frozen linear ROM extended by a learned correction.

The seed's NODE-OpInf-ROM (section 2.2, eq. 2.6) is

    dq/dt = A q + B a + F_omega(q, a),        y = C q,

with ``A`` (r, r) and ``B`` (r, m) identified by operator inference and then kept frozen, and
``F_omega`` a multilayer perceptron with output ``k * tanh(.)`` (seed defaults: three hidden
layers of 128, ReLU, ``k = 3e-4``). ``omega`` is trained by backpropagating through fixed-step
RK4 on the time-integrated squared error against recorded trajectories, in the seed's two
modes (section 4.2): *open loop* (the recorded actuation, piecewise linear in time, drives the
model) and *closed loop* (the policy that produced the data is put in the loop,
``a = policy(C_fb q)``).

:class:`ResidualStateSpace` is the common base (frozen ``A, B, C``, ``.linear``, ``simulate``,
``fit``, ``save``/``load``); :class:`NODEStateSpace` is the continuous-time MLP correction. The
discrete-step LSTM and Transformer residual predictors of the seed's appendix live in
:mod:`flowctl.node_residuals` behind the same interface.

Training cost: trajectories on one time grid are stacked into one batched rollout; the MLP
NODE's gradient comes from a hand-written discrete adjoint of RK4 (identical to autograd's
to round-off, several times cheaper on CPU) in open-loop mode and in closed-loop mode with
structured policies (gain matrices, Linear/Tanh/ReLU ``nn.Sequential``, ``MLPPolicy``; those
of one architecture are evaluated together with stacked weights), otherwise from autograd.

Everything runs in float64 torch on the device of the model's buffers (CPU by default).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from flowctl._validation import SimulationDiverged, as_finite_array, nonneg_int, positive
from flowctl.runstore import atomic_open

__all__ = [
    "FitHistory",
    "NODEStateSpace",
    "ResidualStateSpace",
    "Trajectory",
]

_DTYPE = torch.float64
_FORMAT_VERSION = 1
_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "tanh": nn.Tanh,
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "elu": nn.ELU,
    "softplus": nn.Softplus,
}
_FUNCTIONAL: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": torch.relu,
    "tanh": torch.tanh,
    "gelu": torch.nn.functional.gelu,
    "silu": torch.nn.functional.silu,
    "elu": torch.nn.functional.elu,
    "softplus": torch.nn.functional.softplus,
}
# Relative tolerance for "uniform" sampling and for dt dividing the sample interval.
_GRID_RTOL = 1e-6

Policy = Callable[[torch.Tensor], Any]


# --------------------------------------------------------------------------------------------
# data containers
# --------------------------------------------------------------------------------------------
@dataclass
class Trajectory:
    """One recorded trajectory of a reduced state and its actuation.

    Parameters
    ----------
    t : array_like, shape (N,)
        Uniformly spaced sample times (model time units), N >= 2.
    q : array_like, shape (N, r)
        Recorded reduced state ``q*`` at ``t``; ``q[0]`` is the initial condition of the
        rollout.
    a : array_like, shape (N, m) or (N,) when m == 1, optional
        Recorded actuation at ``t``. Required in open-loop mode and, in closed-loop mode, for
        the part before ``t_on``.
    policy : callable, torch.nn.Module or array_like (m, n_fb), optional
        Controller that produced this trajectory (closed-loop mode); overrides the ``policy``
        argument of :meth:`ResidualStateSpace.fit`.
    t_on : float, optional
        Time at which the policy was switched on (closed-loop mode). Before it the recorded
        ``a`` drives the model (the seed's episodes: uncontrolled 0..30, controlled after).
        Default: the policy acts from ``t[0]``.
    """

    t: Any
    q: Any
    a: Any = None
    policy: Any = None
    t_on: float | None = None


@dataclass
class FitHistory:
    """Training record returned by :meth:`ResidualStateSpace.fit`.

    Attributes
    ----------
    loss : list of float
        Epoch loss, the sum over trajectories of ``int ||q - q*||^2 dt`` (seed's definition),
        evaluated during the epoch (before each group's optimiser step).
    best_loss : float
        Smallest epoch loss.
    best_epoch : int
        Epoch (0-based) of ``best_loss``; the model holds the parameters it had at the start
        of that epoch when ``restore_best`` was set.
    epochs_run : int
        Number of epochs performed.
    stopped_early : bool
        True when the relative-decrease rule stopped training.
    wall_time : float
        Seconds spent in training.
    mode : str
        ``'open_loop'`` or ``'closed_loop'``.
    """

    loss: list[float] = field(default_factory=list)
    best_loss: float = float("inf")
    best_epoch: int = -1
    epochs_run: int = 0
    stopped_early: bool = False
    wall_time: float = 0.0
    mode: str = "open_loop"


@dataclass
class _Batch:
    """Trajectories of one time grid stacked along a batch dimension (internal)."""

    q0: torch.Tensor  # (B, r)
    n: int  # samples per trajectory
    h: float  # sample interval
    a: torch.Tensor | None  # (B, N, m) recorded actuation or None
    on: torch.Tensor | None  # (B, N-1) bool: policy active over sample interval j
    policies: _PolicyBank | None
    feedback: torch.Tensor | None  # (n_fb, r)
    q_ref: torch.Tensor | None = None  # (B, N, r) recorded states (training only)
    t0: float = 0.0  # start time of the first trajectory, for error messages
    labels: list[str] = field(default_factory=list)


class _PolicyBank:
    """Evaluates per-trajectory policies on a batch of feedback signals (internal).

    Trajectories sharing one policy object are evaluated in one call; the outputs are put
    back in batch order with an index permutation, which keeps autograd intact.

    When every policy is *structured* (a gain matrix, an ``nn.Linear``, an ``nn.Sequential``
    of Linear / Tanh / ReLU / Identity layers, or flowctl's ``MLPPolicy``, all float64 and
    without hooks) the bank also offers :meth:`forward_saved` / :meth:`vjp`: policies of one
    architecture are evaluated together with their weights stacked into batched matrix
    products, and the vector-Jacobian product w.r.t. the feedback input is written out by
    hand. The closed-loop discrete adjoint of :class:`NODEStateSpace` uses them.
    """

    def __init__(self, policies: Sequence[Any], m: int, n_fb: int, device: torch.device
                 ) -> None:
        self.m = m
        groups: dict[int, tuple[Any, list[int]]] = {}
        for i, p in enumerate(policies):
            groups.setdefault(id(p), (p, []))[1].append(i)
        self.groups = [(_as_policy(p, m, n_fb, device), torch.tensor(idx, device=device))
                       for p, idx in groups.values()]
        order = torch.cat([idx for _, idx in self.groups])
        self.single = len(self.groups) == 1
        self.inverse = torch.empty_like(order)
        self.inverse[order] = torch.arange(order.numel(), device=device)
        self._raw = [(p, idx) for p, idx in groups.values()]
        self._m, self._n_fb, self._device = m, n_fb, device
        self._n = len(policies)

    def __call__(self, y: torch.Tensor) -> torch.Tensor:
        if self.single:
            return self.groups[0][0](y)
        outs = [fn(y[idx]) for fn, idx in self.groups]
        return torch.cat(outs, dim=0)[self.inverse]

    # ----- structured fast path (no autograd) ----------------------------------------------
    def plan(self) -> _PolicyPlan | None:
        """Stacked weights of the structured policies, or None if one is not structured.

        Built from the policies' current (detached) parameters, so call it once per epoch.
        """
        specs = []
        gen = torch.Generator(device=self._device).manual_seed(0)
        y = torch.randn(5, self._n_fb, generator=gen, dtype=_DTYPE, device=self._device)
        for (p, idx), (fn, _) in zip(self._raw, self.groups):
            ops = _policy_ops(p, self._m, self._n_fb, self._device)
            if ops is None:
                return None
            # Guard against a recognised class whose forward no longer is what _policy_ops
            # assumes: the primitive operations must reproduce the policy's own output.
            with torch.no_grad():
                ref = fn(y)
                got = _PolicyPlan([(ops, [0])], 1, self._device).forward_saved(y)[0]
            if not torch.allclose(got, ref, rtol=1e-12, atol=1e-14):
                return None
            specs.append((ops, idx))
        return _PolicyPlan(specs, self._n, self._device)


# ('lin', W (out, in), b (out,) | None), ('scale', s, None), ('tanh', None, None), ...;
# batched linear layers carry W^T as a fourth entry
_Op = tuple[Any, ...]


class _PolicyPlan:
    """Policies grouped by architecture with per-trajectory stacked weights (internal).

    Each architecture group evaluates ``h <- W h + b`` as one batched product over its
    trajectories (one weight matrix per trajectory, duplicates where trajectories share a
    policy) or as one plain ``addmm`` when the group holds a single policy.
    """

    def __init__(self, specs: list[tuple[list[_Op], list[int]]], n: int,
                 device: torch.device) -> None:
        by_sig: dict[tuple[Any, ...], list[tuple[list[_Op], list[int]]]] = {}
        for ops, idx in specs:
            sig = tuple((kind, None if a is None else tuple(a.shape),
                         None if b is None else tuple(b.shape)) for kind, a, b in ops)
            by_sig.setdefault(sig, []).append((ops, idx))
        self.groups: list[tuple[torch.Tensor | None, list[_Op], bool]] = []
        order: list[int] = []
        for members in by_sig.values():
            idx = [i for _, ix in members for i in ix]
            order += idx
            batched = len(members) > 1
            ops_g = members[0][0] if not batched else _stack_ops(members)
            sel = torch.tensor(idx, device=device)
            self.groups.append((sel, ops_g, batched))
        self.identity = len(self.groups) == 1 and order == list(range(n))
        if self.identity:
            self.groups = [(None, self.groups[0][1], self.groups[0][2])]
        perm = torch.tensor(order, device=device)
        self.inverse = torch.empty_like(perm)
        self.inverse[perm] = torch.arange(n, device=device)

    def forward_saved(self, y: torch.Tensor) -> tuple[torch.Tensor, list[list[Any]]]:
        """Actuation ``a`` (B, m) for feedback ``y`` (B, n_fb) and what :meth:`vjp` needs."""
        outs, saved = [], []
        for sel, ops, batched in self.groups:
            h = y if sel is None else y[sel]
            sv: list[Any] = []
            for op in ops:
                kind, a, b = op[:3]
                if kind == "lin":
                    if batched:
                        h3 = h.unsqueeze(1)
                        h = (torch.bmm(h3, op[3]) if b is None
                             else torch.baddbmm(b, h3, op[3])).squeeze(1)
                    else:
                        h = h @ a.T if b is None else torch.addmm(b, h, a.T)
                    sv.append(None)
                elif kind == "scale":
                    h = h * a
                    sv.append(None)
                elif kind == "tanh":
                    h = torch.tanh(h)
                    sv.append(h)
                else:  # relu
                    h = torch.relu(h)
                    sv.append(h)
            outs.append(h)
            saved.append(sv)
        out = outs[0] if self.identity else torch.cat(outs, 0)[self.inverse]
        return out, saved

    def vjp(self, saved: list[list[Any]], g: torch.Tensor) -> torch.Tensor:
        """``g^T da/dy`` (B, n_fb) for an actuation cotangent ``g`` (B, m)."""
        outs = []
        for (sel, ops, batched), sv in zip(self.groups, saved):
            d = g if sel is None else g[sel]
            for (kind, a, *_), s in zip(reversed(ops), reversed(sv)):
                if kind == "lin":
                    d = torch.bmm(d.unsqueeze(1), a).squeeze(1) if batched else d @ a
                elif kind == "scale":
                    d = d * a
                elif kind == "tanh":
                    d = torch.ops.aten.tanh_backward(d, s)
                else:
                    d = torch.ops.aten.threshold_backward(d, s, 0.0)
            outs.append(d)
        return outs[0] if self.identity else torch.cat(outs, 0)[self.inverse]


def _stack_ops(members: list[tuple[list[_Op], list[int]]]) -> list[_Op]:
    """Per-trajectory stacked operands of policies of one architecture (batch first).

    A policy used by several trajectories is repeated once per trajectory; a linear layer
    becomes ``W (Bg, out, in)`` and ``b (Bg, 1, out)`` for ``torch.baddbmm``.
    """
    reps = [len(ix) for _, ix in members]
    out: list[_Op] = []
    for j, (kind, _, _) in enumerate(members[0][0]):
        stacked = []
        for k in (1, 2):
            vals = [ops[j][k] for ops, _ in members]
            stacked.append(None if vals[0] is None else
                           torch.cat([v.expand(n, *v.shape) for v, n in zip(vals, reps)], 0))
        a, b = stacked
        if kind == "lin":
            # W^T stored contiguous as well: bmm would copy a transposed view at every call
            out.append((kind, a.contiguous(), None if b is None else b[:, None, :],
                        a.transpose(1, 2).contiguous()))
        else:
            out.append((kind, a, b))
    return out


def _policy_ops(policy: Any, m: int, n_fb: int, device: torch.device) -> list[_Op] | None:
    """The policy as a list of primitive float64 operations, or None if it is not structured.

    Recognised: gain matrices, ``nn.Linear``, ``nn.Sequential`` of Linear / Tanh / ReLU /
    Identity (nested allowed) and flowctl's ``MLPPolicy``, ``a = bound tanh(net(y / scale))``.
    ``MLPPolicy`` is recognised by its exact class name and module, which keeps the core
    free of an (upward) import of :mod:`flowctl.design`; subclasses are not recognised since
    they may override ``forward``. Any hook on a module disqualifies it.
    """
    if policy is None:
        return None
    if not callable(policy):
        gain = torch.as_tensor(np.asarray(policy, dtype=float), dtype=_DTYPE, device=device)
        return [("lin", gain.reshape(m, n_fb), None)]
    if not isinstance(policy, nn.Module):
        return None
    for mod in policy.modules():
        if mod._forward_hooks or mod._forward_pre_hooks:
            return None
    cls = type(policy)
    ops: list[_Op] | None
    if cls.__name__ == "MLPPolicy" and cls.__module__ == "flowctl.design.policies":
        inner = _sequential_ops(getattr(policy, "net", None), device)
        scale = getattr(policy, "inv_scale", None)
        bound = getattr(policy, "bound", None)
        if inner is None or not isinstance(scale, torch.Tensor) or scale.dtype != _DTYPE \
                or not isinstance(bound, float):
            return None
        scale = scale.detach().to(device)
        pre: list[_Op] = []
        if not bool((scale == 1.0).all()):  # multiplying by one is exact: skip it
            pre = [("scale", scale.expand(n_fb).clone(), None)]
        post: list[_Op] = [("tanh", None, None)]
        if bound != 1.0:
            post.append(("scale", torch.full((m,), bound, dtype=_DTYPE, device=device), None))
        ops = pre + inner + post
    else:
        ops = _sequential_ops(policy, device)
    if ops is None:
        return None
    # shapes must chain from n_fb to m
    width = n_fb
    for kind, a, _ in ops:
        if kind == "lin":
            if a.shape[1] != width:
                return None
            width = a.shape[0]
        elif kind == "scale" and a.shape != (width,):
            return None
    return ops if width == m else None


def _sequential_ops(mod: Any, device: torch.device) -> list[_Op] | None:
    """Primitive operations of a Linear / Tanh / ReLU / Identity (nested) ``nn.Sequential``."""
    if type(mod) is nn.Linear:
        w = mod.weight
        if w.dtype != _DTYPE or (mod.bias is not None and mod.bias.dtype != _DTYPE):
            return None
        return [("lin", w.detach().to(device),
                 None if mod.bias is None else mod.bias.detach().to(device))]
    if type(mod) is nn.Tanh:
        return [("tanh", None, None)]
    if type(mod) is nn.ReLU and not mod.inplace:
        return [("relu", None, None)]
    if type(mod) is nn.Identity:
        return []
    if type(mod) is nn.Sequential:
        out: list[_Op] = []
        for sub in mod:
            ops = _sequential_ops(sub, device)
            if ops is None:
                return None
            out += ops
        return out
    return None


def _as_policy(policy: Any, m: int, n_fb: int, device: torch.device
               ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Wrap a callable / module / gain matrix into ``y (B, n_fb) -> a (B, m)`` float64."""
    if policy is None:
        raise ValueError("policy is required in closed-loop mode")
    if not callable(policy):
        gain = torch.as_tensor(as_finite_array(policy, "policy", ndim=(1, 2)), dtype=_DTYPE,
                               device=device)
        if gain.numel() != m * n_fb:
            raise ValueError(f"a gain-matrix policy must have shape ({m}, {n_fb}) = "
                             f"(m, n_fb), got {tuple(gain.shape)}")
        gain = gain.reshape(m, n_fb)

        def linear_policy(y: torch.Tensor) -> torch.Tensor:
            return y @ gain.T  # a = K y_fb, the project's sign convention

        return linear_policy
    pdtype = None
    if isinstance(policy, nn.Module):
        p0 = next(iter(policy.parameters()), None)
        pdtype = None if p0 is None else p0.dtype

    def wrapped(y: torch.Tensor) -> torch.Tensor:
        out = policy(y if pdtype is None else y.to(pdtype))
        out = torch.as_tensor(out, device=y.device).to(_DTYPE)
        if out.ndim == y.ndim - 1 and m == 1:
            out = out.unsqueeze(-1)
        if out.shape != (*y.shape[:-1], m):
            raise ValueError(f"policy must map feedback of shape {tuple(y.shape)} to actuation "
                             f"of shape {(*y.shape[:-1], m)}, got {tuple(out.shape)}")
        return out

    return wrapped


# --------------------------------------------------------------------------------------------
# base class
# --------------------------------------------------------------------------------------------
class ResidualStateSpace(nn.Module):
    """A frozen linear state-space model plus a learned residual (abstract base).

    Holds ``A`` (r, r), ``B`` (r, m) and the output map ``C`` (p, r) as float64 buffers that
    no optimiser sees; subclasses add the network and implement ``_rollout``.

    Parameters
    ----------
    A : array_like, shape (r, r)
        Continuous-time state matrix (1 / time unit).
    B : array_like, shape (r, m)
        Continuous-time input matrix.
    C : array_like, shape (p, r), optional
        Output map ``y = C q``; default the identity (p = r), as in the seed's SS-ROM where the
        state is the sensor vector.
    dt : float, optional
        Integration step (time units). ``None``: the sample interval of the data.
    seed : int
        Seed of the network initialisation.
    """

    _registry: ClassVar[dict[str, type[ResidualStateSpace]]] = {}
    #: Largest admissible |q| in a rollout before it counts as diverged.
    max_abs: float = 1e8

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        ResidualStateSpace._registry[cls.__name__] = cls

    def __init__(self, A: Any, B: Any, C: Any = None, *, dt: float | None = None,
                 seed: int = 0) -> None:
        super().__init__()
        A_ = as_finite_array(A, "A", ndim=2)
        if A_.shape[0] != A_.shape[1]:
            raise ValueError(f"A must be square, got shape {A_.shape}")
        r = A_.shape[0]
        B_ = as_finite_array(B, "B", ndim=(1, 2))
        if B_.ndim == 1:
            B_ = B_.reshape(r, 1) if B_.size == r else B_
        if B_.ndim != 2 or B_.shape[0] != r:
            raise ValueError(f"B must have shape ({r}, m), got {B_.shape}")
        C_ = np.eye(r) if C is None else as_finite_array(C, "C", ndim=2)
        if C_.shape[1] != r:
            raise ValueError(f"C must have shape (p, {r}), got {C_.shape}")
        self.r, self.m, self.p = r, B_.shape[1], C_.shape[0]
        self.dt = None if dt is None else positive(dt, "dt")
        self.seed = nonneg_int(seed, "seed")
        #: Information stored with the model by :meth:`save` (filled by :meth:`load`).
        self.metadata: dict[str, Any] = {}
        self.register_buffer("A", torch.tensor(A_, dtype=_DTYPE))
        self.register_buffer("B", torch.tensor(B_, dtype=_DTYPE))
        self.register_buffer("C", torch.tensor(C_, dtype=_DTYPE))
        # [A B]^T so that A q + B a is one matmul on z = [q, a]; derived, hence not saved.
        self.register_buffer("_AB_T", torch.cat([self.A, self.B], 1).T.contiguous(),
                             persistent=False)

    # ----- construction / views ------------------------------------------------------------
    @classmethod
    def from_statespace(cls, sys: Any, **kw: Any) -> ResidualStateSpace:
        """Build the model around a continuous ``control.StateSpace`` (e.g. from OpInf).

        Parameters
        ----------
        sys : control.StateSpace
            Continuous-time (``dt == 0``) system with ``D == 0``; its A, B, C are used.
        **kw
            Further keyword arguments of the class constructor.

        Returns
        -------
        ResidualStateSpace
            An instance of ``cls``.
        """
        for name in ("A", "B", "C", "D"):
            if not hasattr(sys, name):
                raise TypeError(f"sys must be a control.StateSpace, got {type(sys).__name__}")
        if sys.dt not in (0, None):
            raise ValueError(f"sys must be continuous-time (dt = 0), got dt = {sys.dt}")
        if np.any(np.asarray(sys.D) != 0):
            raise ValueError("sys must have D = 0: the model has no feedthrough")
        return cls(np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C), **kw)

    @property
    def linear(self) -> Any:
        """The frozen linear part as a continuous ``control.StateSpace(A, B, C, 0)``."""
        import control

        return control.StateSpace(self.A.cpu().numpy(), self.B.cpu().numpy(),
                                  self.C.cpu().numpy(), np.zeros((self.p, self.m)))

    def output(self, q: torch.Tensor) -> torch.Tensor:
        """Outputs ``y = C q``.

        Parameters
        ----------
        q : torch.Tensor, shape (..., r)

        Returns
        -------
        torch.Tensor, shape (..., p)
        """
        return torch.as_tensor(q, dtype=_DTYPE, device=self.A.device) @ self.C.T

    # ----- hooks for subclasses ------------------------------------------------------------
    def _config(self) -> dict[str, Any]:
        """Constructor keyword arguments (besides A, B, C) that rebuild this model."""
        return {"dt": self.dt, "seed": self.seed}

    def _rollout(self, batch: _Batch, substeps: int, max_abs: float,
                 return_actuation: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        raise NotImplementedError

    def _supports_adjoint(self, mode: str) -> bool:
        return False

    def _adjoint_loss_grad(self, batch: _Batch, substeps: int, max_abs: float
                           ) -> tuple[float, list[torch.Tensor]]:
        raise NotImplementedError

    def _check_step(self, dt: float | None, h: float) -> int:
        """Number of integration steps per sample interval ``h``."""
        step = dt if dt is not None else (self.dt if self.dt is not None else h)
        step = positive(step, "dt")
        s = int(round(h / step))
        if s < 1 or abs(s * step - h) > _GRID_RTOL * h:
            raise ValueError(f"dt = {step} must divide the sample interval {h} of t")
        return s

    # ----- simulation ----------------------------------------------------------------------
    def simulate(self, q0: Any, t: Any, a: Any = None, policy: Any = None,
                 dt: float | None = None, *, feedback: Any = None, t_on: float | None = None,
                 return_actuation: bool = False, max_abs: float | None = None
                 ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Simulate from ``q0`` over the sample times ``t`` with RK4 (differentiable).

        Open loop (``policy is None``): the recorded actuation ``a`` at ``t`` drives the model,
        linearly interpolated in time (the seed's ``I_lin``; RK4 stages at half steps use the
        interpolated value). Closed loop: ``a = policy(C_fb q)`` at every RK4 stage from
        ``t_on`` on (before it, the recorded ``a``).

        Parameters
        ----------
        q0 : array_like or tensor, shape (r,) or (B, r)
            Initial state(s); a leading batch dimension simulates B trajectories at once.
        t : array_like, shape (N,)
            Uniform sample times; the output is sampled there.
        a : array_like or tensor, shape (N, m), (B, N, m) or (N,) when m == 1, optional
            Actuation at ``t`` (open loop; closed loop before ``t_on``). Default zero before
            ``t_on`` in closed loop.
        policy : callable, torch.nn.Module or array_like (m, n_fb), optional
            Feedback law ``a = policy(y_fb)`` on ``y_fb`` of shape (B, n_fb), returning
            (B, m) (or (B,) if m == 1). A matrix ``K`` is the static gain ``a = K y_fb``.
            A float32 module gets float32 input; its output is cast back to float64.
        dt : float, optional
            Integration step; must divide the sample interval. Default: the model's ``dt``,
            else the sample interval.
        feedback : array_like, shape (n_fb, r), optional
            Feedback map ``C_fb`` with ``y_fb = C_fb q`` (the seed's cylinder:
            rows giving ``[u1 - u2, u3 - u4]``). Default: the output map ``C``.
        t_on : float, optional
            Switch-on time of the policy. Default ``t[0]``.
        return_actuation : bool
            Also return the actuation applied at the sample times.
        max_abs : float, optional
            Divergence threshold on |q| (default :attr:`max_abs`).

        Returns
        -------
        q : torch.Tensor, shape (N, r) or (B, N, r)
            State at ``t`` (float64); ``q[0] = q0``.
        a : torch.Tensor, shape (N, m) or (B, N, m)
            Only with ``return_actuation``.

        Raises
        ------
        flowctl._validation.SimulationDiverged
            When the state becomes non-finite or exceeds ``max_abs`` (``.time`` is the end
            time of the offending step).
        """
        dev = self.A.device
        t_ = as_finite_array(t, "t", ndim=1)
        h = _uniform_step(t_, "t")
        q0_ = torch.as_tensor(q0, dtype=_DTYPE, device=dev)
        single = q0_.ndim == 1
        q0_ = q0_.reshape(1, -1) if single else q0_
        if q0_.ndim != 2 or q0_.shape[1] != self.r:
            raise ValueError(f"q0 must have shape ({self.r},) or (B, {self.r}), "
                             f"got {tuple(torch.as_tensor(q0).shape)}")
        if not torch.isfinite(q0_).all():
            raise ValueError("q0 contains non-finite values")
        nb, n = q0_.shape[0], t_.size
        a_ = None if a is None else self._actuation(a, n, nb, "a")
        if policy is None and a_ is None:
            raise ValueError("give a (open loop) or policy (closed loop)")
        on = bank = fb = None
        if policy is not None:
            fb = self._feedback(feedback)
            bank = _PolicyBank([policy] * nb, self.m, fb.shape[0], dev)
            on = _on_mask(t_, t_on, nb, dev)
            if a_ is None and not bool(on.all()):
                raise ValueError("a is required before t_on")
        batch = _Batch(q0=q0_, n=n, h=h, a=a_, on=on, policies=bank, feedback=fb,
                       t0=float(t_[0]))
        s = self._check_step(dt, h)
        q, act = self._rollout(batch, s, self.max_abs if max_abs is None else max_abs,
                               return_actuation)
        if single:
            q = q[0]
            act = None if act is None else act[0]
        return (q, act) if return_actuation else q

    def _actuation(self, a: Any, n: int, nb: int, name: str) -> torch.Tensor:
        a_ = torch.as_tensor(a, dtype=_DTYPE, device=self.A.device)
        if a_.ndim == 1 and self.m == 1:
            a_ = a_[:, None]
        if a_.ndim == 2:
            a_ = a_.expand(nb, *a_.shape)
        if a_.ndim != 3 or a_.shape[1:] != (n, self.m) or a_.shape[0] not in (1, nb):
            raise ValueError(f"{name} must have shape ({n}, {self.m}) or ({nb}, {n}, {self.m}), "
                             f"got {tuple(torch.as_tensor(a).shape)}")
        if not torch.isfinite(a_).all():
            raise ValueError(f"{name} contains non-finite values")
        return a_.expand(nb, n, self.m)

    def _feedback(self, feedback: Any) -> torch.Tensor:
        if feedback is None:
            return self.C
        fb = as_finite_array(feedback, "feedback", ndim=2)
        if fb.shape[1] != self.r:
            raise ValueError(f"feedback must have shape (n_fb, {self.r}), got {fb.shape}")
        return torch.tensor(fb, dtype=_DTYPE, device=self.A.device)

    @staticmethod
    def _check_finite(q: torch.Tensor, max_abs: float, batch: _Batch) -> None:
        """Raise SimulationDiverged at the first sample where |q| > max_abs or is non-finite.

        Checked once on the whole rollout ``q`` (B, N, r) rather than per step: one reduction
        instead of N host synchronisations. NaN propagates, so no bad intermediate step can
        hide between two finite samples; the rollout's later samples are simply discarded.
        """
        qd = q.detach()
        if bool(qd.abs().amax() <= max_abs):  # False for NaN as well
            return
        bad = ~(qd.abs() <= max_abs)
        first = bad.any(dim=(0, 2)).nonzero()[0, 0]
        b, i = (int(v) for v in bad[:, first].nonzero()[0])
        time_ = batch.t0 + int(first) * batch.h
        label = batch.labels[b] if batch.labels else f"batch member {b}"
        value = float(qd[b, first, i])
        raise SimulationDiverged(
            f"simulation diverged at t = {time_:.6g}: q = {value:.3g} exceeds {max_abs:.3g} in "
            f"magnitude or is non-finite ({label}, state {i})",
            time=time_, where=f"{label}, state {i}")

    # ----- training ------------------------------------------------------------------------
    def fit(self, trajectories: Iterable[Trajectory | dict[str, Any]], *,
            mode: str = "open_loop", epochs: int = 100, lr: float = 1e-4,
            policy: Any = None, feedback: Any = None, early_stop: int | None = None,
            stop_rel: float = 0.15, seed: int = 0, progress: bool = False,
            dt: float | None = None, batch: bool = True, segment: int | None = None,
            grad_clip: float | None = None, restore_best: bool = True,
            lr_min: float | None = None, method: str = "auto") -> FitHistory:
        """Train the residual network on recorded trajectories (A, B, C stay frozen).

        The loss of one trajectory is the seed's ``L = int ||q(t) - q*(t)||^2 dt`` (trapezoid
        rule on the sample times), the rollout ``q`` starting from the recorded ``q*(t_0)``;
        gradients come from backpropagation through the RK4 steps; Adam updates the network.
        One epoch is one pass over all trajectories and the epoch loss is the sum of their
        losses (seed, appendix C). Trajectories with the same number of samples and sample
        interval are stacked in one batched rollout and share one optimiser step
        (``batch=False``: one step per trajectory, in sequence, as in the seed).

        Parameters
        ----------
        trajectories : iterable of Trajectory or dict
            Recorded data; dicts take the keys of :class:`Trajectory`.
        mode : {'open_loop', 'closed_loop'}
            Open loop: the recorded actuation (piecewise linear in time) drives the model.
            Closed loop: ``a = policy(C_fb q)`` from each trajectory's ``t_on``, with the
            policy that produced the trajectory (``Trajectory.policy``, else ``policy``); the
            policy is frozen here (its parameters get no gradient).
        epochs : int
            Number of epochs (upper bound with ``early_stop``).
        lr : float
            Adam learning rate (seed: 1e-4).
        policy : callable, torch.nn.Module or array_like (m, n_fb), optional
            Default policy for closed-loop mode, see :meth:`simulate`.
        feedback : array_like, shape (n_fb, r), optional
            Feedback map for closed-loop mode (default ``C``).
        early_stop : int, optional
            Window W (epochs) of the seed's relative-decrease rule: stop after epoch e >= W
            when ``(L[e-W] - L[e]) / L[e-W] < stop_rel``. ``None``: run all epochs.
        stop_rel : float
            Threshold of that rule (seed: 15 %).
        seed : int
            Seeds torch's RNG inside ``fit`` (for stochastic policies); training itself is
            deterministic (full batch, fixed order).
        progress : bool
            Show a tqdm progress bar.
        dt : float, optional
            Integration step; must divide the sample interval (default: model ``dt``, else
            the sample interval).
        batch : bool
            Stack trajectories of equal time grid into one rollout (default, fast).
        segment : int, optional
            Multiple shooting: split every trajectory into windows of ``segment`` samples
            (consecutive windows share one sample), each started from the recorded state. It
            shortens the backpropagation horizon, which helps when long rollouts of an
            untrained model drift or diverge; the loss is then the sum over segments. Not
            needed for the seed's settings (default: whole trajectories).
        grad_clip : float, optional
            Clip the gradient 2-norm to this value.
        restore_best : bool
            Restore the parameters that gave the lowest epoch loss at the end.
        lr_min : float, optional
            Cosine-anneal the learning rate from ``lr`` to ``lr_min`` over ``epochs``
            (default: constant ``lr``, as in the seed).
        method : {'auto', 'autograd', 'adjoint'}
            How gradients are computed. ``'adjoint'``: a hand-written discrete adjoint of
            the RK4 rollout (same gradient to round-off, 3-5x faster on CPU); available for
            the MLP NODE with ReLU or tanh hidden layers, in open-loop mode and in
            closed-loop mode when every policy is a gain matrix, a float64 ``nn.Linear`` or
            ``nn.Sequential`` of Linear / Tanh / ReLU layers, or an ``MLPPolicy``.
            ``'autograd'``: torch autograd through the rollout (every model, mode and
            policy). ``'auto'``: the adjoint where available.

        Returns
        -------
        FitHistory
            Epoch losses and bookkeeping.

        Raises
        ------
        flowctl._validation.SimulationDiverged
            When a training rollout diverges (the message names the trajectory and epoch).
        """
        if mode not in ("open_loop", "closed_loop"):
            raise ValueError(f"mode must be 'open_loop' or 'closed_loop', got {mode!r}")
        epochs = nonneg_int(epochs, "epochs", minimum=1)
        lr = positive(lr, "lr")
        if early_stop is not None:
            early_stop = nonneg_int(early_stop, "early_stop", minimum=1)
        stop_rel = positive(stop_rel, "stop_rel")
        seed = nonneg_int(seed, "seed")
        if segment is not None:
            segment = nonneg_int(segment, "segment", minimum=2)
        params = [p for p in self.parameters() if p.requires_grad]
        if not params:
            raise ValueError("the model has no trainable parameters")
        if method not in ("auto", "autograd", "adjoint"):
            raise ValueError(f"method must be 'auto', 'autograd' or 'adjoint', got {method!r}")
        use_adjoint = method != "autograd" and self._supports_adjoint(mode)
        if method == "adjoint" and not use_adjoint:
            raise ValueError(f"method='adjoint' is not available for {type(self).__name__} "
                             f"in {mode} mode; use 'autograd'")
        if use_adjoint and len(params) != len(list(self.parameters())):
            use_adjoint = method == "adjoint"  # partly frozen nets: autograd handles it
            if use_adjoint:
                raise ValueError("method='adjoint' needs all network parameters trainable")
        trajs = [_as_trajectory(tr, i) for i, tr in enumerate(trajectories)]
        if not trajs:
            raise ValueError("trajectories must not be empty")
        batches, substeps = self._make_batches(trajs, mode, policy, feedback, dt, batch,
                                               segment)
        if use_adjoint and mode == "closed_loop" and any(
                bt.policies.plan() is None for bt in batches):
            if method == "adjoint":
                raise ValueError("method='adjoint' in closed-loop mode needs structured "
                                 "policies (gain matrices, float64 nn.Linear / nn.Sequential "
                                 "of Linear, Tanh, ReLU, or MLPPolicy); use 'autograd'")
            use_adjoint = False
        hist = FitHistory(mode=mode)
        opt = torch.optim.Adam(params, lr=lr)
        sched = None
        if lr_min is not None:
            lr_min = positive(lr_min, "lr_min", strict=False)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs, eta_min=lr_min)
        frozen = _freeze_policies(trajs, policy) if mode == "closed_loop" else []
        best_state: dict[str, torch.Tensor] | None = None
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=epochs, desc=f"fit {type(self).__name__} ({mode})")
        t_start = time.perf_counter()
        try:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(seed)
                self.train()
                for epoch in range(epochs):
                    start_state = ({k: v.detach().clone() for k, v in self.state_dict().items()}
                                   if restore_best else None)
                    total = 0.0
                    for bt, s in zip(batches, substeps):
                        opt.zero_grad(set_to_none=True)
                        try:
                            if use_adjoint:
                                value, grads = self._adjoint_loss_grad(bt, s, self.max_abs)
                                for p, g in zip(params, grads):
                                    p.grad = g
                            else:
                                q, _ = self._rollout(bt, s, self.max_abs, False)
                                loss = _trapezoid_loss(q, bt.q_ref, bt.h).sum()
                                loss.backward()
                                value = float(loss.detach())
                        except SimulationDiverged as exc:
                            raise SimulationDiverged(f"epoch {epoch}: {exc}", time=exc.time,
                                                     where=exc.where) from exc
                        if grad_clip is not None:
                            torch.nn.utils.clip_grad_norm_(params, grad_clip)
                        opt.step()
                        total += value
                    if sched is not None:
                        sched.step()
                    hist.loss.append(total)
                    hist.epochs_run = epoch + 1
                    if total < hist.best_loss:
                        hist.best_loss, hist.best_epoch = total, epoch
                        best_state = start_state
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{total:.4g}")
                    if early_stop is not None and epoch >= early_stop:
                        ref = hist.loss[epoch - early_stop]
                        if ref > 0 and (ref - total) / ref < stop_rel:
                            hist.stopped_early = True
                            break
        finally:
            for p in frozen:
                p.requires_grad_(True)
            self.eval()
            if bar is not None:
                bar.close()
        if restore_best and best_state is not None:
            self.load_state_dict(best_state)
        hist.wall_time = time.perf_counter() - t_start
        return hist

    def loss(self, trajectories: Iterable[Trajectory | dict[str, Any]], *,
             mode: str = "open_loop", policy: Any = None, feedback: Any = None,
             dt: float | None = None) -> np.ndarray:
        """Per-trajectory loss ``int ||q - q*||^2 dt`` without training (no gradient).

        Parameters
        ----------
        trajectories, mode, policy, feedback, dt
            As in :meth:`fit`.

        Returns
        -------
        numpy.ndarray, shape (n_traj,)
            Loss of each trajectory, in input order.
        """
        trajs = [_as_trajectory(tr, i) for i, tr in enumerate(trajectories)]
        out = np.empty(len(trajs))
        with torch.no_grad():
            for i, tr in enumerate(trajs):
                (bt,), (s,) = self._make_batches([tr], mode, policy, feedback, dt, True, None)
                q, _ = self._rollout(bt, s, self.max_abs, False)
                out[i] = float(_trapezoid_loss(q, bt.q_ref, bt.h).sum())
        return out

    def _make_batches(self, trajs: list[Trajectory], mode: str, policy: Any, feedback: Any,
                      dt: float | None, batch: bool, segment: int | None
                      ) -> tuple[list[_Batch], list[int]]:
        dev = self.A.device
        fb = self._feedback(feedback) if mode == "closed_loop" else None
        items = []  # (key, label, q, a, on, policy)
        for i, tr in enumerate(trajs):
            t = as_finite_array(tr.t, f"trajectories[{i}].t", ndim=1)
            h = _uniform_step(t, f"trajectories[{i}].t")
            q = as_finite_array(tr.q, f"trajectories[{i}].q", ndim=2)
            if q.shape != (t.size, self.r):
                raise ValueError(f"trajectories[{i}].q must have shape ({t.size}, {self.r}), "
                                 f"got {q.shape}")
            a = None
            if tr.a is not None:
                a = as_finite_array(tr.a, f"trajectories[{i}].a", ndim=(1, 2))
                a = a.reshape(-1, 1) if a.ndim == 1 else a
                if a.shape != (t.size, self.m):
                    raise ValueError(f"trajectories[{i}].a must have shape "
                                     f"({t.size}, {self.m}), got {a.shape}")
            on = None
            pol = None
            if mode == "open_loop":
                if a is None:
                    raise ValueError(f"trajectories[{i}].a is required in open-loop mode")
            else:
                pol = tr.policy if tr.policy is not None else policy
                if pol is None:
                    raise ValueError(f"closed-loop mode needs a policy for trajectories[{i}] "
                                     "(Trajectory.policy or the policy argument)")
                on = _on_mask(t, tr.t_on, 1, torch.device("cpu"))[0].numpy()
                if a is None:
                    if not on.all():
                        raise ValueError(f"trajectories[{i}].a is required before t_on")
                    a = np.zeros((t.size, self.m))
            bounds = [(0, t.size)]
            if segment is not None and t.size > segment:
                starts = range(0, t.size - 1, segment - 1)
                bounds = [(s0, min(s0 + segment, t.size)) for s0 in starts]
                bounds = [b for b in bounds if b[1] - b[0] >= 2]
            for s0, s1 in bounds:
                key = (s1 - s0, round(h / _GRID_RTOL)) if batch else (i, s0)
                items.append((key, f"trajectory {i} (t0 = {t[s0]:.6g})", float(t[s0]), h,
                              q[s0:s1], None if a is None else a[s0:s1],
                              None if on is None else on[s0:s1 - 1], pol))
        groups: dict[Any, list[Any]] = {}
        for it in items:
            groups.setdefault(it[0], []).append(it)
        batches, subs = [], []
        for members in groups.values():
            h = members[0][3]
            q_ref = torch.tensor(np.stack([m[4] for m in members]), dtype=_DTYPE, device=dev)
            a_ = (torch.tensor(np.stack([m[5] for m in members]), dtype=_DTYPE, device=dev)
                  if members[0][5] is not None else None)
            on_t = bank = None
            if mode == "closed_loop":
                on_t = torch.tensor(np.stack([m[6] for m in members]), device=dev)
                bank = _PolicyBank([m[7] for m in members], self.m, fb.shape[0], dev)
            batches.append(_Batch(q0=q_ref[:, 0], n=q_ref.shape[1], h=h, a=a_, on=on_t,
                                  policies=bank, feedback=fb, q_ref=q_ref,
                                  t0=members[0][2], labels=[m[1] for m in members]))
            subs.append(self._check_step(dt, h))
        return batches, subs

    # ----- persistence ---------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str], *, metadata: dict[str, Any] | None = None
             ) -> None:
        """Write the model to one file, atomically (temporary file + ``os.replace``).

        Parameters
        ----------
        path : str or path-like
            Target file (conventionally ``*.pt``).
        metadata : dict, optional
            Extra information stored with the model (plain Python types and tensors only, so
            that :meth:`load` can read it with ``torch.load(weights_only=True)``).

        Returns
        -------
        None
        """
        path = os.fspath(path)
        _check_plain(metadata or {}, "metadata")
        import flowctl

        version = getattr(flowctl, "__version__", "unknown")
        payload = {
            "format": "flowctl.node",
            "format_version": _FORMAT_VERSION,
            "class": type(self).__name__,
            "A": self.A.detach().cpu().clone(),
            "B": self.B.detach().cpu().clone(),
            "C": self.C.detach().cpu().clone(),
            "config": self._config(),
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
            "metadata": {"flowctl_version": version,
                         "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                         **(metadata or {})},
        }
        with atomic_open(path, suffix=".pt") as fh:
            torch.save(payload, fh)

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, map_location: Any = "cpu"
             ) -> ResidualStateSpace:
        """Read a model written by :meth:`save`.

        Parameters
        ----------
        path : str or path-like
            File written by :meth:`save`.
        map_location : str or torch.device
            Device for the tensors (default CPU).

        Returns
        -------
        ResidualStateSpace
            The stored model class (``cls`` or a subclass of it), in eval mode;
            ``.metadata`` holds the stored metadata.
        """
        payload = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
        if not isinstance(payload, dict) or payload.get("format") != "flowctl.node":
            raise ValueError(f"{path} is not a flowctl NODE model file")
        if payload["format_version"] > _FORMAT_VERSION:
            raise ValueError(f"{path} has format version {payload['format_version']}, "
                             f"this flowctl reads up to {_FORMAT_VERSION}")
        name = payload["class"]
        if name not in ResidualStateSpace._registry:
            import flowctl.node_residuals  # noqa: F401  (registers the residual classes)
        klass = ResidualStateSpace._registry.get(name)
        if klass is None:
            raise ValueError(f"{path} holds unknown model class {name!r}")
        if not issubclass(klass, cls):
            raise TypeError(f"{path} holds a {name}, not a {cls.__name__}")
        model = klass(payload["A"].numpy(), payload["B"].numpy(), payload["C"].numpy(),
                      **payload["config"])
        model.load_state_dict(payload["state_dict"])
        model.metadata = payload["metadata"]
        return model.to(map_location).eval()


# --------------------------------------------------------------------------------------------
# the NODE
# --------------------------------------------------------------------------------------------
class NODEStateSpace(ResidualStateSpace):
    """Linear state space plus an MLP correction: ``dq/dt = A q + B a + F_omega(q, a)``.

    ``F_omega(q, a) = k * tanh(MLP([q, a]))``, the MLP with ``len(hidden)`` hidden layers.
    The last linear layer is initialised to zero weights and bias, so ``F_omega = 0`` exactly
    at the start: the untrained model *is* the linear (OpInf) ROM, and training only ever
    moves away from it. Its gradient is not zero (it is ``k`` times the last hidden
    activations), so learning starts at once; the earlier layers follow after the first step.
    ``k`` bounds the correction, ``|F_i| < k_i``: set it to the size of the nonlinear
    residual of ``dq/dt`` in the data's units (seed: 3e-4 for the cylinder's scaling).

    Parameters
    ----------
    A : array_like, shape (r, r)
        Frozen state matrix (1 / time unit).
    B : array_like, shape (r, m)
        Frozen input matrix.
    C : array_like, shape (p, r), optional
        Frozen output map, default identity.
    hidden : sequence of int
        Hidden layer widths (seed: three layers of 128).
    activation : {'relu', 'tanh', 'gelu', 'silu', 'elu', 'softplus'}
        Hidden activation (seed: ReLU).
    k : float or array_like (r,)
        Output scale of the correction (state units per time unit), per state if an array.
    dt : float, optional
        Default RK4 step; ``None``: the sample interval of the data.
    seed : int
        Seed of the network initialisation.

    Attributes
    ----------
    net : torch.nn.Sequential
        The MLP ``R^(r+m) -> R^r`` before the ``k tanh`` output map.
    """

    def __init__(self, A: Any, B: Any, C: Any = None, *, hidden: Sequence[int] = (128, 128, 128),
                 activation: str = "relu", k: Any = 3e-4, dt: float | None = None,
                 seed: int = 0) -> None:
        super().__init__(A, B, C, dt=dt, seed=seed)
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, "
                             f"got {activation!r}")
        hidden = tuple(nonneg_int(w, "hidden", minimum=1) for w in hidden)
        k_ = np.broadcast_to(as_finite_array(k, "k", ndim=(0, 1)), (self.r,)).copy()
        if np.any(k_ <= 0):
            raise ValueError("k must be > 0")
        self.hidden, self.activation = hidden, activation
        self.register_buffer("k", torch.tensor(k_, dtype=_DTYPE))
        widths = (self.r + self.m, *hidden)
        layers: list[nn.Module] = []
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            for w_in, w_out in zip(widths[:-1], widths[1:]):
                layers += [nn.Linear(w_in, w_out, dtype=_DTYPE), _ACTIVATIONS[activation]()]
            last = nn.Linear(widths[-1], self.r, dtype=_DTYPE)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.net = nn.Sequential(*layers, last)

    def _config(self) -> dict[str, Any]:
        k = self.k.cpu().tolist()
        return {**super()._config(), "hidden": list(self.hidden), "activation": self.activation,
                "k": k[0] if len(set(k)) == 1 else k}

    def correction(self, q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The learned term ``F_omega(q, a) = k tanh(MLP([q, a]))``.

        Parameters
        ----------
        q : torch.Tensor, shape (..., r)
        a : torch.Tensor, shape (..., m)
            Leading dimensions broadcast against those of ``q``.

        Returns
        -------
        torch.Tensor, shape (..., r)
        """
        return self._f(self._z(q, a))

    def rhs(self, t: Any, q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Right-hand side ``dq/dt = A q + B a + F_omega(q, a)``, batched.

        Parameters
        ----------
        t : float or tensor
            Time (unused: the model is autonomous; kept for the ``f(t, x)`` convention).
        q : torch.Tensor, shape (..., r)
            State.
        a : torch.Tensor, shape (..., m)
            Actuation; leading dimensions broadcast against those of ``q``.

        Returns
        -------
        torch.Tensor, shape (..., r)
            Time derivative (state units per time unit).
        """
        z = self._z(q, a)
        return z @ self._AB_T + self._f(z)

    def _z(self, q: Any, a: Any) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=_DTYPE, device=self.A.device)
        a = torch.as_tensor(a, dtype=_DTYPE, device=self.A.device)
        if q.shape[-1] != self.r:
            raise ValueError(f"q must have shape (..., {self.r}), got {tuple(q.shape)}")
        if a.ndim == 0 or a.shape[-1] != self.m:
            a = a.unsqueeze(-1) if self.m == 1 else a
            if a.shape[-1] != self.m:
                raise ValueError(f"a must have shape (..., {self.m}), got {tuple(a.shape)}")
        lead = torch.broadcast_shapes(q.shape[:-1], a.shape[:-1])
        return torch.cat([q.expand(*lead, self.r), a.expand(*lead, self.m)], dim=-1)

    def _f(self, z: torch.Tensor) -> torch.Tensor:
        return self.k * torch.tanh(self.net(z))

    def _supports_adjoint(self, mode: str) -> bool:
        # closed loop additionally needs structured policies, checked per batch in fit
        return self.activation in ("relu", "tanh")

    def _adjoint_loss_grad(self, batch: _Batch, substeps: int, max_abs: float
                           ) -> tuple[float, list[torch.Tensor]]:
        """Epoch loss of a batch and its gradient by the hand-written discrete adjoint.

        Exactly the gradient of the RK4 rollout that autograd would give (same arithmetic,
        different order of summation): a forward sweep without autograd stores each stage's
        layer activations, a reverse sweep propagates the adjoint of the state through the
        four RK4 stages and the MLP layer by layer, and the weight gradients are formed at
        the end in one matrix product per layer over all stages. This replaces ~40 small
        autograd nodes per RK4 stage by ~15 plain tensor operations.

        In closed-loop mode (``batch.policies`` set, all of them structured, see
        :class:`_PolicyBank`) the actuation of a stage is ``a = pi(C_fb x)`` where the
        policy is on, so the stage's state cotangent gains ``C_fb^T (da/dy)^T g_a`` with
        ``g_a`` the cotangent of ``a``; the policy's own parameters are frozen and get none.

        Returns
        -------
        loss : float
            Sum over the batch of ``int ||q - q*||^2 dt``.
        grads : list of torch.Tensor
            Gradients in the order of ``self.net.parameters()``.
        """
        s, h, n = substeps, batch.h, batch.n
        dt = h / s
        n_steps = (n - 1) * s
        a_stage = _stage_actuation(batch.a, s)
        linears = [(m.weight.detach(), m.bias.detach()) for m in self.net
                   if isinstance(m, nn.Linear)]
        relu = self.activation == "relu"
        k, AB_T, A = self.k, self._AB_T, self.A
        r = self.r
        W1q = linears[0][0][:, :r].contiguous()
        n_layers = len(linears)
        n_stage = 4 * n_steps
        # closed loop: which steps have the policy on, and its stacked weights
        plan = on = fb = fb_T = None
        on_any = on_all = [False] * n_steps
        if batch.policies is not None:
            plan = batch.policies.plan()
            if plan is None:
                raise ValueError("the closed-loop adjoint needs structured policies")
            on = batch.on.repeat_interleave(s, dim=1)  # (B, n_steps)
            on_any = on.any(dim=0).tolist()
            on_all = on.all(dim=0).tolist()
            fb = batch.feedback
            fb_T = fb.T
            AB = AB_T.T.contiguous()  # [A B], (r, r + m)
            W1 = linears[0][0]
        pol_saved: list[Any] = [None] * n_stage
        # per stage (in time order): layer inputs (z, h_1, ..., h_{L-1}) and tanh output T
        inputs: list[list[torch.Tensor]] = [[] for _ in range(n_layers)]
        tanh_out: list[torch.Tensor] = []
        with torch.no_grad():

            def f(q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
                z = torch.cat([q, a], dim=-1)
                y = z
                for li, (w, b) in enumerate(linears[:-1]):
                    inputs[li].append(y)
                    y = torch.addmm(b, y, w.T)
                    y = y.relu_() if relu else y.tanh_()
                inputs[-1].append(y)
                w, b = linears[-1]
                T = torch.addmm(b, y, w.T).tanh_()
                tanh_out.append(T)
                return torch.addmm(k * T, z, AB_T)

            def act(x: torch.Tensor, jj: int, c: int, sid: int) -> torch.Tensor:
                rec = a_stage[jj, c]
                if not on_any[jj]:
                    return rec
                pol, pol_saved[sid] = plan.forward_saved(x @ fb_T)
                return pol if on_all[jj] else torch.where(on[:, jj, None], pol, rec)

            x = batch.q0
            out = [x]
            for jj in range(n_steps):
                sid = 4 * jj
                k1 = f(x, act(x, jj, 0, sid))
                x2 = x + (0.5 * dt) * k1
                k2 = f(x2, act(x2, jj, 1, sid + 1))
                x3 = x + (0.5 * dt) * k2
                k3 = f(x3, act(x3, jj, 1, sid + 2))
                x4 = x + dt * k3
                k4 = f(x4, act(x4, jj, 2, sid + 3))
                x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                if (jj + 1) % s == 0:
                    out.append(x)
            q = torch.stack(out, dim=1)
            self._check_finite(q, max_abs, batch)
            err = q - batch.q_ref
            e2 = (err ** 2).sum(-1)
            loss = float((h * (e2.sum(-1) - 0.5 * (e2[:, 0] + e2[:, -1]))).sum())
            wts = torch.full((n,), h, dtype=_DTYPE, device=q.device)
            wts[0] = wts[-1] = 0.5 * h
            gq = (2.0 * wts)[None, :, None] * err  # dL/dq at the samples

            deltas: list[list[torch.Tensor | None]] = [[None] * n_stage for _ in range(n_layers)]
            tanh_bw = torch.ops.aten.tanh_backward
            relu_bw = torch.ops.aten.threshold_backward

            def vjp(sid: int, g: torch.Tensor) -> torch.Tensor:
                d = tanh_bw(g * k, tanh_out[sid])
                deltas[-1][sid] = d
                for li in range(n_layers - 1, 0, -1):
                    hl = inputs[li][sid]
                    d = d @ linears[li][0]
                    d = relu_bw(d, hl, 0.0) if relu else tanh_bw(d, hl)
                    deltas[li - 1][sid] = d
                saved = pol_saved[sid]
                if saved is None:
                    return torch.addmm(g @ A, d, W1q)
                gz = torch.addmm(g @ AB, d, W1)  # cotangent of z = [x, a]
                ga = gz[:, r:]
                jj = sid // 4
                if not on_all[jj]:
                    ga = torch.where(on[:, jj, None], ga, 0.0)
                return torch.addmm(gz[:, :r], plan.vjp(saved, ga), fb)

            lam = gq[:, -1]
            for jj in range(n_steps - 1, -1, -1):
                base = (dt / 6.0) * lam
                sid = 4 * jj
                v4 = vjp(sid + 3, base)
                v3 = vjp(sid + 2, 2.0 * base + dt * v4)
                v2 = vjp(sid + 1, 2.0 * base + (0.5 * dt) * v3)
                v1 = vjp(sid, base + (0.5 * dt) * v2)
                lam = lam + v1 + v2 + v3 + v4
                if jj % s == 0:
                    lam = lam + gq[:, jj // s]
            grads: list[torch.Tensor] = []
            for li in range(n_layers):
                D = torch.cat(deltas[li], dim=0)  # (n_stage * B, out)
                X = torch.cat(inputs[li], dim=0)  # (n_stage * B, in)
                grads += [D.T @ X, D.sum(0)]
        return loss, grads

    def _rollout(self, batch: _Batch, substeps: int, max_abs: float,
                 return_actuation: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        s, h, n = substeps, batch.h, batch.n
        dt = h / s
        n_steps = (n - 1) * s
        a_stage = None if batch.a is None else _stage_actuation(batch.a, s)
        on = None
        if batch.policies is not None:
            on = batch.on.repeat_interleave(s, dim=1)  # (B, n_steps)
            on_all = on.all(dim=0).tolist()
            on_any = on.any(dim=0).tolist()
        fb_T = None if batch.feedback is None else batch.feedback.T
        AB_T = self._AB_T
        x = batch.q0
        out = [x]
        acts: list[torch.Tensor] = []

        def act(q: torch.Tensor, jj: int, c: int) -> torch.Tensor:
            rec = None if a_stage is None else a_stage[jj, c]
            if on is None or not on_any[jj]:
                return rec
            pol = batch.policies(q @ fb_T)
            if on_all[jj]:
                return pol
            return torch.where(on[:, jj, None], pol, rec)

        # The MLP unrolled into functional calls: same operations as self.net, without the
        # per-module call overhead that dominates at these small matrix sizes (~30 %).
        linears = [(m.weight, m.bias) for m in self.net if isinstance(m, nn.Linear)]
        hidden_act = _FUNCTIONAL[self.activation]
        k = self.k

        def f(q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            z = torch.cat([q, a], dim=-1)
            y = z
            for w, b in linears[:-1]:
                y = hidden_act(torch.nn.functional.linear(y, w, b))
            w, b = linears[-1]
            return torch.addmm(k * torch.tanh(torch.nn.functional.linear(y, w, b)), z, AB_T)

        for jj in range(n_steps):
            a1 = act(x, jj, 0)
            if return_actuation and jj % s == 0:
                acts.append(a1)
            k1 = f(x, a1)
            x2 = x + (0.5 * dt) * k1
            k2 = f(x2, act(x2, jj, 1))
            x3 = x + (0.5 * dt) * k2
            k3 = f(x3, act(x3, jj, 1))
            x4 = x + dt * k3
            k4 = f(x4, act(x4, jj, 2))
            x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            if (jj + 1) % s == 0:
                out.append(x)
        actuation = None
        if return_actuation:
            # The last sample's actuation follows the mode of the last interval.
            rec = None if batch.a is None else batch.a[:, -1]
            if on is not None and bool(batch.on[:, -1].any()):
                pol = batch.policies(x @ fb_T)
                rec = pol if rec is None else torch.where(batch.on[:, -1, None], pol, rec)
            acts.append(rec)
            actuation = torch.stack(acts, dim=1)
        q = torch.stack(out, dim=1)
        self._check_finite(q, max_abs, batch)
        return q, actuation


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _stage_actuation(a: torch.Tensor, s: int) -> torch.Tensor:
    """Actuation at every RK4 stage time, (n_steps, 3, B, m), from samples a (B, N, m).

    Linear interpolation at the stage offsets 0, dt/2, dt of each of the ``s`` steps per
    sample interval: the seed's I_lin, evaluated once for the whole rollout.
    """
    n_steps = (a.shape[1] - 1) * s
    j = torch.arange(n_steps, device=a.device)
    i0 = torch.div(j, s, rounding_mode="floor")
    frac = (j - i0 * s).to(_DTYPE)
    a0, a1 = a[:, i0], a[:, i0 + 1]  # (B, n_steps, m)
    da = a1 - a0
    stages = [a0 + ((frac + c) / s)[None, :, None] * da for c in (0.0, 0.5, 1.0)]
    return torch.stack(stages, 0).permute(2, 0, 1, 3)


def _uniform_step(t: np.ndarray, name: str) -> float:
    """Sample interval of a uniform, increasing time grid; raises otherwise."""
    if t.size < 2:
        raise ValueError(f"{name} must hold at least 2 samples, got {t.size}")
    d = np.diff(t)
    h = float((t[-1] - t[0]) / (t.size - 1))
    if h <= 0 or np.max(np.abs(d - h)) > _GRID_RTOL * h:
        raise ValueError(f"{name} must be uniformly spaced and increasing")
    return h


def _on_mask(t: np.ndarray, t_on: float | None, nb: int, dev: torch.device) -> torch.Tensor:
    """(nb, N-1) bool: the policy acts over sample interval j (it starts at t_j >= t_on)."""
    if t_on is None:
        on = np.ones(t.size - 1, dtype=bool)
    else:
        t_on = float(t_on)
        if not np.isfinite(t_on):
            raise ValueError("t_on must be finite")
        h = (t[-1] - t[0]) / (t.size - 1)
        on = t[:-1] >= t_on - _GRID_RTOL * h
    return torch.tensor(np.broadcast_to(on, (nb, on.size)).copy(), device=dev)


def _as_trajectory(tr: Trajectory | dict[str, Any], i: int) -> Trajectory:
    if isinstance(tr, Trajectory):
        return tr
    if isinstance(tr, dict):
        unknown = set(tr) - {"t", "q", "a", "policy", "t_on"}
        if unknown or "t" not in tr or "q" not in tr:
            raise ValueError(f"trajectories[{i}] must have keys t, q and optionally a, policy, "
                             f"t_on; got {sorted(tr)}")
        return Trajectory(**tr)
    raise TypeError(f"trajectories[{i}] must be a Trajectory or dict, got {type(tr).__name__}")


def _check_plain(value: Any, name: str) -> None:
    """Raise TypeError unless ``value`` is made of types ``torch.load(weights_only)`` reads."""
    if value is None or isinstance(value, (bool, int, float, str, torch.Tensor)):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{name}[{i}]")
        return
    if isinstance(value, dict):
        for key, v in value.items():
            if not isinstance(key, str):
                raise TypeError(f"{name} keys must be str, got {type(key).__name__}")
            _check_plain(v, f"{name}[{key!r}]")
        return
    raise TypeError(f"{name} must hold only None, bool, int, float, str, tensors, lists and "
                    f"dicts (got {type(value).__name__}; convert arrays with torch.tensor)")


def _trapezoid_loss(q: torch.Tensor, q_ref: torch.Tensor, h: float) -> torch.Tensor:
    """Per-trajectory ``int ||q - q_ref||^2 dt`` by the trapezoid rule, shape (B,)."""
    e2 = ((q - q_ref) ** 2).sum(-1)  # (B, N)
    return h * (e2.sum(-1) - 0.5 * (e2[:, 0] + e2[:, -1]))


def _freeze_policies(trajs: list[Trajectory], policy: Any) -> list[torch.nn.Parameter]:
    """Switch off gradients of policy parameters during ROM training; returns them."""
    frozen: list[torch.nn.Parameter] = []
    seen: set[int] = set()
    for p in [policy] + [tr.policy for tr in trajs]:
        if isinstance(p, nn.Module) and id(p) not in seen:
            seen.add(id(p))
            for par in p.parameters():
                if par.requires_grad:
                    par.requires_grad_(False)
                    frozen.append(par)
    return frozen
