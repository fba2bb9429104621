"""The flow's own optimum of each controller order (the yardstick of the H2 table).

For a fixed-order controller ``K_n(z) = B(z^-1) / A(z^-1)`` (docs/conventions.md) the cost is
the normalised H2 norm of the closed-loop impulse response w -> z_p *of the flow*, and a loop
whose response does not decay within the record is infeasible (the rule of
:func:`flowctl.cases.blasius.study_verdict.flow_stability`, the same as for every row of the
table).

Two evaluators of that cost, both of the flow and not of a model:

* ``'markov'``: the flow of the study is linear (``BlasiusConfig.nonlinear`` False) and time
  invariant, and its controllers act at the sample time of the measured Markov parameters,
  so the sampled closed loop is *exactly* the feedback interconnection of the flow's four
  measured open-loop channels with K (:func:`closed_loop_from_markov`), to round-off and
  for the whole record. A search then costs no flow run beyond the two open-loop impulse
  responses the study measures anyway; the optimum found is checked by a closed-loop run in
  the flow, and the study reports the difference.
* ``'flow'``: every evaluation is a closed-loop impulse response simulated in the flow
  (batched: one multi-right-hand-side solve per step for all runs of a batch, split across
  processes, :func:`flowctl.cases.blasius.flow.closed_loop_impulse_responses`).

The search itself is :mod:`flowctl.design.direct_search` (which knows no flow).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["closed_loop_from_markov", "closed_loop_from_controller_ss", "h2_verdict",
           "markov_cost", "flow_cost", "split_coefficients", "search_order",
           "starts_for_order", "step_flow_optimum", "step_flow_line_search"]


def split_coefficients(x: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``x = [b0..bn, a1..an]`` -> ``(b (n+1,), a (n,))``.

    Parameters
    ----------
    x : ndarray, shape (2 n + 1,)
    order : int
        n.

    Returns
    -------
    b : ndarray, shape (n+1,)
    a : ndarray, shape (n,)
    """
    x = np.asarray(x, float).ravel()
    if x.size != 2 * order + 1:
        raise ValueError(f"x must have 2 order + 1 = {2 * order + 1} entries, got {x.size}")
    return x[: order + 1].copy(), x[order + 1:].copy()


def closed_loop_from_markov(Y: np.ndarray, b: np.ndarray, a: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop impulse responses from w of a sampled plant under ``a = K(z) y_fb``.

    With the plant's Markov parameters ``G_ij`` (outputs [y_fb, z_p], inputs [w, a], no
    feedthrough to y_fb) and ``K = B / A`` as power series in ``z^-1``, the loop gives
    ``u = B G_yw / (A - B G_ya)`` and ``z = G_zw + G_za u``, truncated to the N samples of
    the record (exact for those samples: sample k depends on the plant's first k Markov
    parameters only). The series division is done by Newton's iteration with FFT products
    (O(N log N)); a loop whose actuation has not decayed by the end of the record is
    recomputed by the exact recursion (:func:`scipy.signal.lfilter`), since FFT round-off,
    relative to a row's largest value, would swamp the early samples of a growing loop.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        Markov parameters ``Y[i, j, k]``: output i (y_fb, z_p), input j (w, a), sample k;
        ``Y[0, 1, 0]`` (a -> y_fb feedthrough) must be 0.
    b : ndarray, shape (k, n+1)
        Numerators of k controllers.
    a : ndarray, shape (k, n)
        Denominators without the leading 1.

    Returns
    -------
    z : ndarray, shape (k, N)
        Closed-loop responses w -> z_p (inf/NaN where a loop blew up in the record).
    u : ndarray, shape (k, N)
        The actuation a of each loop.
    """
    Y = np.asarray(Y, float)
    if Y.ndim != 3 or Y.shape[:2] != (2, 2):
        raise ValueError(f"Y must have shape (2, 2, N), got {Y.shape}")
    if Y[0, 1, 0] != 0.0:
        raise ValueError("Y[0, 1, 0] (feedthrough a -> y_fb) must be 0: the loop would be "
                         "algebraic")
    b = np.atleast_2d(np.asarray(b, float))
    a = np.atleast_2d(np.asarray(a, float)) if np.size(a) else np.zeros((b.shape[0], 0))
    if a.shape[0] != b.shape[0] or a.shape[1] != b.shape[1] - 1:
        raise ValueError(f"b (k, n+1) and a (k, n) do not match: {b.shape}, {a.shape}")
    N = Y.shape[2]
    k = b.shape[0]
    A = np.zeros((k, N))
    A[:, 0] = 1.0
    m = min(a.shape[1], N - 1)
    A[:, 1: m + 1] = a[:, :m]
    return _loop(Y, b, A)


def closed_loop_from_controller_ss(Y: np.ndarray, A: np.ndarray, B: np.ndarray,
                                   C: np.ndarray, D: np.ndarray
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`closed_loop_from_markov` for a state-space controller of any order.

    The loop is stepped sample by sample: ``y_k = G_yw[k] + sum_{j>=1} G_ya[j] u_{k-j}``,
    ``u_k = C x_k + D y_k``, ``x_{k+1} = A x_k + B y_k``, then ``z = G_zw + G_za u``. The
    recursion is the closed loop itself, so round-off is carried by the closed loop's
    dynamics: a controller that is unstable on its own (an H2-optimal controller often is)
    in a stable loop gives the loop's response to round-off. Its impulse response (the series
    of :func:`closed_loop_from_markov`) would grow like ``max|eig(A)|^N`` over the record
    (``e^33`` for a pole at 1.0166 and 2000 samples) and the stable loop would be the
    cancellation of such numbers: its verdict then depends on the machine's rounding.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        Plant Markov parameters (as :func:`closed_loop_from_markov`).
    A, B, C, D : ndarray
        Controller y_fb -> a, shapes (n, n), (n, 1), (1, n), (1, 1).

    Returns
    -------
    z : ndarray, shape (1, N)
        Closed-loop response w -> z_p (inf/NaN where the loop blew up in the record).
    u : ndarray, shape (1, N)
        The actuation.
    """
    Y = np.asarray(Y, float)
    if Y.ndim != 3 or Y.shape[:2] != (2, 2) or Y[0, 1, 0] != 0.0:
        raise ValueError(f"Y must have shape (2, 2, N) with Y[0, 1, 0] = 0, got {Y.shape}")
    A, B, C, D = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C, D))
    n = A.shape[0]
    if A.shape != (n, n) or B.shape != (n, 1) or C.shape != (1, n) or D.shape != (1, 1):
        raise ValueError(f"the controller must be SISO with A (n, n), B (n, 1), C (1, n), "
                         f"D (1, 1): got {A.shape}, {B.shape}, {C.shape}, {D.shape}")
    N = Y.shape[2]
    gyw, gya, gzw, gza = Y[0, 0], Y[0, 1], Y[1, 0], Y[1, 1]
    b, c, d = B[:, 0], C[0], float(D[0, 0])
    # u reversed in time: urev[N - 1 - i] = u_i, so the plant's sum over the past is one dot
    urev = np.zeros(N)
    x = np.zeros(n)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(N):
            y = gyw[k] + (gya[1:k + 1] @ urev[N - k:] if k else 0.0)
            urev[N - 1 - k] = c @ x + d * y
            x = A @ x + b * y
        u = urev[::-1].copy()
        z = gzw + np.convolve(gza, u)[:N]
    return z[None], u[None]


def _loop(Y: np.ndarray, b: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u = B G_yw / (A - B G_ya), z = G_zw + G_za u (rows: controllers, series in z^-1)."""
    from scipy.signal import lfilter

    N = Y.shape[2]
    gyw, gya, gzw, gza = Y[0, 0], Y[0, 1], Y[1, 0], Y[1, 1]
    with np.errstate(over="ignore", invalid="ignore"):
        den = A - _conv(b, gya[None], N)
        num = _conv(b, gyw[None], N)
        u = _conv(num, _series_inverse(den), N)
        # FFT round-off is relative to a row's largest value: exact for a loop that decays,
        # but a loop that grows in the record swamps its early samples; those rows (and any
        # not clearly decayed) are recomputed by the exact recursion
        e = np.square(u)
        m = max(1, int(np.ceil(0.1 * N)))
        share = e[:, -m:].sum(axis=1) / np.maximum(e.sum(axis=1), 1e-300)
        redo = ~np.isfinite(share) | (share > _REDO_SHARE)
        for i in np.flatnonzero(redo):
            u[i] = lfilter(num[i], den[i], np.eye(1, N)[0])
        z = gzw[None] + _conv(u, gza[None], N)
        for i in np.flatnonzero(redo):
            z[i] = gzw + np.convolve(gza, u[i])[:N]
    return z, u


# tail share of the actuation above which a loop is recomputed by the exact recursion
_REDO_SHARE = 1e-9


def _conv(x: np.ndarray, y: np.ndarray, N: int) -> np.ndarray:
    """Row-wise linear convolution truncated to N samples (FFT; rows broadcast)."""
    L = x.shape[-1] + y.shape[-1] - 1
    nfft = 1 << max(1, (L - 1).bit_length())
    out = np.fft.irfft(np.fft.rfft(x, nfft) * np.fft.rfft(y, nfft), nfft)
    return out[..., :N]


def _series_inverse(f: np.ndarray) -> np.ndarray:
    """Power-series inverse ``g = 1 / f`` of each row to f's length (``f[:, 0] = 1``).

    Newton's iteration ``g <- g (2 - f g)`` doubles the number of exact terms per step, each
    step a pair of FFT convolutions: O(N log N) instead of the O(N^2) recursion.
    """
    k, N = f.shape
    g = np.ones((k, 1))
    m = 1
    while m < N:
        m = min(2 * m, N)
        e = -_conv(f[:, :m], g, m)
        e[:, 0] += 2.0
        g = _conv(g, e, m)
    return g


def h2_verdict(z: np.ndarray, z_unc: np.ndarray, dt: float, tail_tol: float,
               diverged: Any = None) -> tuple[float, bool, dict]:
    """Normalised H2 of a closed-loop response and the study's stability verdict.

    Parameters
    ----------
    z : ndarray, shape (N,)
        Closed-loop response w -> z_p.
    z_unc : ndarray, shape (N,)
        Uncontrolled response.
    dt : float
        Sample time.
    tail_tol : float
        Largest tail energy share of a decayed response.
    diverged : None or dict
        Divergence report of a flow run.

    Returns
    -------
    h2 : float
        ``H2 / H2,0`` with the geometric tail of a slow but decaying loop added (inf if
        unstable).
    stable : bool
    verdict : dict
        :func:`flowctl.cases.blasius.study_verdict.flow_stability`'s report.
    """
    from flowctl.cases.blasius.study_verdict import flow_stability
    from flowctl.norms import normalized_h2

    st = flow_stability(z, diverged, tail_tol)
    if not st["stable"]:
        return float("inf"), False, st
    h = normalized_h2(z, z_unc, dt, on_tail="ignore") * np.sqrt(1.0 + st["extra"])
    return float(h), True, st


BatchCost = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def markov_cost(Y: np.ndarray, z_unc: np.ndarray, dt: float, tail_tol: float, order: int
                ) -> BatchCost:
    """Batched flow cost from the flow's open-loop Markov parameters (exact, linear flow).

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's Markov parameters (see :func:`closed_loop_from_markov`).
    z_unc : ndarray, shape (N,)
        Uncontrolled response w -> z_p.
    dt : float
        Sample time.
    tail_tol : float
        Stability rule (:func:`h2_verdict`).
    order : int
        Controller order n.

    Returns
    -------
    callable
        ``fun(X (k, 2n+1)) -> (h2 (k,), stable (k,))``.
    """
    def fun(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.atleast_2d(X)
        b, a = X[:, : order + 1], X[:, order + 1:]
        z, _ = closed_loop_from_markov(Y, b, a)
        out = [h2_verdict(zi, z_unc, dt, tail_tol)[:2] for zi in z]
        return np.array([o[0] for o in out]), np.array([o[1] for o in out], bool)

    fun.runs = 0  # type: ignore[attr-defined]
    fun.flow_time = 0.0  # type: ignore[attr-defined]
    return fun


def flow_cost(cfg_dict: dict, z_unc: np.ndarray, n_samples: int, dt: float, tail_tol: float,
              order: int, workers: int) -> BatchCost:
    """Batched flow cost by closed-loop impulse responses simulated in the flow.

    A batch whose run blows up (the solver's divergence check raises for the whole batch)
    is split in halves until every diverging loop is alone; that loop is infeasible.

    Parameters
    ----------
    cfg_dict : dict
        :class:`BlasiusConfig` fields.
    z_unc : ndarray, shape (n_samples,)
        Uncontrolled response.
    n_samples : int
        Samples of each response.
    dt : float
        Sample and control time.
    tail_tol : float
        Stability rule.
    order : int
        Controller order.
    workers : int
        Processes per batch.

    Returns
    -------
    callable
        ``fun(X (k, 2n+1)) -> (h2 (k,), stable (k,))`` with attributes ``runs`` (flow runs
        so far, splits included) and ``flow_time``.
    """
    from flowctl._validation import SimulationDiverged
    from flowctl.cases.blasius.flow import closed_loop_impulse_responses
    from flowctl.controllers import discrete_controller

    def run(X: np.ndarray) -> list[tuple[np.ndarray | None, Any]]:
        Ks = [discrete_controller(x[: order + 1], x[order + 1:], dt) for x in X]
        fun.runs += len(Ks)
        fun.flow_time += len(Ks) * (n_samples - 1) * dt
        try:
            Z = closed_loop_impulse_responses(Ks, cfg_dict, n_samples=n_samples,
                                              sample_dt=dt, control_dt=dt, n_jobs=workers)
            return [(Z[i, 1], None) for i in range(len(Ks))]
        except SimulationDiverged as exc:
            if len(Ks) == 1:
                return [(None, {"time": getattr(exc, "time", None)})]
            h = len(Ks) // 2
            return run(X[:h]) + run(X[h:])

    def fun(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        X = np.atleast_2d(X)
        out = []
        for z, div in run(X):
            if z is None:
                out.append((float("inf"), False))
            else:
                out.append(h2_verdict(z, z_unc, dt, tail_tol, div)[:2])
        return np.array([o[0] for o in out]), np.array([o[1] for o in out], bool)

    fun.runs = 0  # type: ignore[attr-defined]
    fun.flow_time = 0.0  # type: ignore[attr-defined]
    return fun


def _atomic_npz(path: str, **arrays: Any) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _load_cache(path: str | None, key: str, n: int) -> Any:
    from flowctl.design.direct_search import EvaluationCache

    if path and os.path.exists(path):
        with np.load(path) as f:
            if str(f["key"]) == key and f["X"].shape[-1] == n:
                return EvaluationCache(n, {"X": f["X"], "cost": f["cost"],
                                           "feasible": f["feasible"]})
    return EvaluationCache(n)


def search_order(fun: BatchCost, order: int, starts: np.ndarray, opt: dict, *,
                 cache_path: str | None = None, cache_key: str = "", resume: bool = False
                 ) -> dict[str, Any]:
    """Direct search for the best controller of one order under a batched flow cost.

    Order 0: :func:`flowctl.design.direct_search.scan_scalar` on ``[lo, hi]`` spanning 0 and
    ``scan_span`` times the largest start gain (widened while the best is at an end),
    refined to ``rel_tol``. Orders >= 1: CMA-ES from the best start (``max_evals``), then a
    pattern search to polish (``polish_evals``). Every batch's evaluations are saved to
    ``cache_path`` and reused on resume.

    Parameters
    ----------
    fun : callable
        Batched cost ``X -> (h2, stable)``.
    order : int
        Controller order n.
    starts : ndarray, shape (m, 2n+1)
        Start points ``[b, a]`` (e.g. the designs of this order and the lower-order optimum
        padded with zeros, which is the same controller).
    opt : dict
        The study's ``optimum`` table: ``scan_points``, ``scan_span``, ``rel_tol``,
        ``max_evals``, ``polish_evals``, ``popsize``, ``step_rel``, ``seed``.
    cache_path : str, optional
        File of the finished evaluations (npz).
    cache_key : str
        Key of the configuration the evaluations belong to (stale files are ignored).
    resume : bool
        Reuse the evaluations in ``cache_path``.

    Returns
    -------
    dict
        ``x`` (2n+1,) or None, ``h2`` (evaluator's), ``b``, ``a``, ``evaluations`` (asked),
        ``computed`` (new), ``batches``, ``message``, ``bracket`` (order 0), ``trace``.
    """
    from flowctl.design.direct_search import minimize_batched, scan_scalar

    n = 2 * order + 1
    starts = np.atleast_2d(np.asarray(starts, float))
    cache = _load_cache(cache_path if resume else None, cache_key, n)

    def save(c: Any) -> None:
        if cache_path:
            r = c.records()
            _atomic_npz(cache_path, key=np.array(cache_key), **r)

    if order == 0:
        g = float(np.max(np.abs(starts[:, 0]))) or 1.0
        sgn = np.sign(starts[int(np.argmax(np.abs(starts[:, 0]))), 0]) or 1.0
        span = float(opt["scan_span"]) * g
        lo, hi = (min(0.0, sgn * span), max(0.0, sgn * span))
        res = scan_scalar(fun, lo, hi, n_grid=int(opt["scan_points"]),
                          rel_tol=float(opt["rel_tol"]), cache=cache, on_batch=save)
    else:
        # numerator and denominator coefficients differ in scale by orders of magnitude
        # (b ~ a gain, a ~ 1): each coordinate's step is set by the starts' spread of its
        # own group, with a floor for a coordinate that is zero in every start (padding)
        scale = np.max(np.abs(starts), axis=0)
        for sl in (slice(0, order + 1), slice(order + 1, n)):
            top = float(np.max(scale[sl])) or 1.0
            scale[sl] = np.maximum(scale[sl], 0.1 * top)
        # CMA-ES restarts from the best point so far at shrinking scales: the coefficients
        # are ill-conditioned (a pole near the unit circle moves with the third digit of
        # a1), so a wide first search finds the basin and the narrow ones its floor
        rels = np.atleast_1d(np.asarray(opt["step_rel"], float))
        pop = int(opt["popsize"]) or None
        budget = int(opt["max_evals"]) // rels.size
        res = None
        x0s = starts
        for j, rel in enumerate(rels):
            r = minimize_batched(fun, x0s, step=rel * scale, method="cma",
                                 max_evals=budget + x0s.shape[0], popsize=pop, tol=1e-4,
                                 seed=int(opt["seed"]) + j, cache=cache, on_batch=save)
            if res is None:
                res = r
            else:
                res.n_evals += r.n_evals
                res.n_new += r.n_new
                res.n_batches += r.n_batches
                res.trace += r.trace
                res.message += f"; {r.message}"
                if r.x is not None and r.cost <= res.cost:
                    res.x, res.cost = r.x, r.cost
            if res.x is None:
                break
            x0s = res.x[None]
        step = float(rels[-1]) * scale
        if res.x is not None and int(opt["polish_evals"]) > 0:
            pol = minimize_batched(fun, res.x, step=0.1 * step, method="pattern",
                                   max_evals=int(opt["polish_evals"]) + 1, tol=1e-3,
                                   cache=cache, on_batch=save)
            res.message += f"; polished by pattern search ({pol.message})"
            res.n_evals += pol.n_evals
            res.n_new += pol.n_new
            res.n_batches += pol.n_batches
            res.trace += pol.trace
            if pol.x is not None and pol.cost <= res.cost:
                res.x, res.cost = pol.x, pol.cost
    save(cache)
    b, a = split_coefficients(res.x, order) if res.x is not None else (None, None)
    return {"x": res.x, "h2": res.cost, "b": b, "a": a, "evaluations": res.n_evals,
            "computed": res.n_new, "batches": res.n_batches, "message": res.message,
            "bracket": res.bracket, "trace": np.asarray(res.trace, float)}


def starts_for_order(order: int, designs: list[tuple[Any, Any]],
                     lower: tuple[Any, Any] | None) -> np.ndarray:
    """Start points ``[b, a]`` of the search of one order.

    Parameters
    ----------
    order : int
        Controller order n.
    designs : list of (b, a)
        Designs of this order (e.g. ERA + systune, ROM design); entries None are skipped.
    lower : (b, a) or None
        Optimum of order n - 1: padded with a zero in b and in a it is the same controller,
        so the order-n optimum can be no worse than it.

    Returns
    -------
    ndarray, shape (m, 2n+1)
    """
    rows = []
    for b, a in designs:
        if b is None:
            continue
        b, a = np.ravel(np.asarray(b, float)), np.ravel(np.asarray(a, float))
        if b.size == order + 1 and a.size == order and np.all(np.isfinite(b)) \
                and np.all(np.isfinite(a)):
            rows.append(np.concatenate([b, a]))
    if lower is not None and lower[0] is not None:
        lb, la = np.ravel(lower[0]), np.ravel(lower[1])
        rows.append(np.concatenate([lb, np.zeros(order + 1 - lb.size), la,
                                    np.zeros(order - la.size)]))
    if not rows:
        raise ValueError(f"no start point of order {order}")
    return np.unique(np.stack(rows), axis=0)


def step_flow_optimum(Y: np.ndarray, order: int, starts: np.ndarray, cfg: dict,
                      cfg_dict: dict, cache_path: str, resume: bool, key: str
                      ) -> tuple[dict, dict]:
    """Study step: the flow optimum of one order (see the module docstring).

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's open-loop Markov parameters (outputs [y_fb, z_p], inputs [w, a]).
    order : int
        Controller order.
    starts : ndarray, shape (m, 2n+1)
        Start points (:func:`starts_for_order`).
    cfg : dict
        Study configuration (``optimum``, ``impulse``, ``h2``, ``run`` tables).
    cfg_dict : dict
        :class:`BlasiusConfig` fields (for the ``'flow'`` evaluator).
    cache_path : str
        File of the finished evaluations.
    resume : bool
        Reuse them.
    key : str
        Configuration key the evaluations belong to.

    Returns
    -------
    arrays : dict
        ``b`` (n+1,), ``a`` (n,), ``starts``, ``trace`` (best cost after each batch).
    meta : dict
        ``ok``, ``h2_search`` (the evaluator's value), ``evaluator``, ``evaluations``,
        ``computed``, ``batches``, ``flow_runs``, ``flow_time`` (of the search's own flow
        runs), ``message``, ``bracket``.
    """
    opt = cfg["optimum"]
    cdt = cfg["impulse"]["sample_dt"]
    tol = cfg["h2"]["tail_tol"]
    z_unc = np.asarray(Y[1, 0], float)
    if opt["evaluate"] == "markov":
        fun = markov_cost(Y, z_unc, cdt, tol, order)
    else:
        fun = flow_cost(cfg_dict, z_unc, Y.shape[2], cdt, tol, order, int(cfg["run"]["workers"]))
    r = search_order(fun, order, starts, opt, cache_path=cache_path, cache_key=key,
                     resume=resume)
    meta = {"ok": r["x"] is not None, "h2_search": r["h2"], "evaluator": opt["evaluate"],
            "evaluations": r["evaluations"], "computed": r["computed"], "batches": r["batches"],
            "flow_runs": int(fun.runs), "flow_time": float(fun.flow_time),
            "message": r["message"], "order": order,
            "bracket": None if r["bracket"] is None else [float(v) for v in r["bracket"]]}
    arrays = {"b": r["b"] if r["b"] is not None else np.zeros(order + 1),
              "a": r["a"] if r["a"] is not None else np.zeros(order), "starts": starts,
              "trace": r["trace"]}
    return arrays, meta


def step_flow_line_search(Y: np.ndarray, order: int, x_from: np.ndarray, x_to: np.ndarray,
                          cfg: dict, cfg_dict: dict) -> tuple[dict, dict]:
    """Study step: accept a ROM design's move by the flow's measured H2 (one episode).

    The candidates ``x_from + lam (x_to - x_from)`` for ``lam`` in
    ``design.fractions`` (and 0, the controller deployed before) are evaluated in one batch
    by the optimum's evaluator (``optimum.evaluate``); the best feasible one is accepted.
    The ROMs supply the direction, the flow the step length: a design that improves the
    design band but amplifies the disturbance elsewhere is cut back, never accepted whole.

    Parameters
    ----------
    Y : ndarray, shape (2, 2, N)
        The flow's open-loop Markov parameters.
    order : int
        Controller order.
    x_from, x_to : ndarray, shape (2n+1,)
        Deployed controller and the ROM design from it, ``[b, a]``.
    cfg : dict
        Study configuration.
    cfg_dict : dict
        :class:`BlasiusConfig` fields.

    Returns
    -------
    arrays : dict
        ``b``, ``a`` (accepted), ``lam`` (fractions tried), ``h2`` (their flow H2, inf if
        unstable).
    meta : dict
        ``h2`` (accepted), ``lam`` (accepted fraction), ``h2_from``, ``flow_runs``,
        ``flow_time``, ``evaluator``.
    """
    cdt = cfg["impulse"]["sample_dt"]
    tol = cfg["h2"]["tail_tol"]
    z_unc = np.asarray(Y[1, 0], float)
    if cfg["optimum"]["evaluate"] == "markov":
        fun = markov_cost(Y, z_unc, cdt, tol, order)
    else:
        fun = flow_cost(cfg_dict, z_unc, Y.shape[2], cdt, tol, order, int(cfg["run"]["workers"]))
    lam = np.unique(np.concatenate([[0.0], np.asarray(cfg["design"]["fractions"], float)]))
    x_from, x_to = np.ravel(x_from).astype(float), np.ravel(x_to).astype(float)
    X = x_from[None] + lam[:, None] * (x_to - x_from)[None]
    h, ok = fun(X)
    h = np.where(ok, h, np.inf)
    i = int(np.argmin(h))
    if not np.isfinite(h[i]):
        i = 0   # nothing is stable in the flow: keep the deployed controller
    b, a = split_coefficients(X[i], order)
    return {"b": b, "a": a, "lam": lam, "h2": h}, {
        "h2": float(h[i]), "lam": float(lam[i]), "h2_from": float(h[0]),
        "flow_runs": int(fun.runs), "flow_time": float(fun.flow_time),
        "evaluator": cfg["optimum"]["evaluate"]}
