"""Benchmark: POD of 2000 snapshots of 2 x 10^5 values, 50 modes.

The 3.2 GB snapshot matrix is built in row blocks from 120 random spatial structures with
amplitudes decaying from 1 to 1e-3 (a slowly decaying spectrum, the hard case for
randomized methods) plus noise of 1e-4 and a mean flow of 1. Usage::

    python benchmarks/bench_pod.py [--n N] [--m M] [--rank R] [--method M] [--compare]
                                   [--n-ref N_REF]

Default ``method='auto'`` (randomized at this size). ``--compare`` also times the
randomized method with ``mixed_precision=False`` (all float64) and ``method='snapshots'``
(the exact method of snapshots) on the same data. Accuracy: the
captured energy fraction (exact total energy from the data) and, on a smaller instance
(``N_REF`` rows, default 10^4, same generator and snapshot count), the chosen method's
leading singular values and captured energy against LAPACK's full SVD. Set
``OMP_NUM_THREADS`` for the BLAS threads. Figures: wall time, CPU time of this process
(user + system, fairer on a shared machine), peak memory (process max RSS).
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

from flowctl.identification.pod import POD


def make_snapshots(n: int, m: int, seed: int = 0) -> np.ndarray:
    """``(n, m)`` snapshots: 120 structures, amplitudes logspace(0, -3), noise, mean 1."""
    k = 120
    rng = np.random.default_rng(seed)
    coef = rng.standard_normal((k, m)) * np.logspace(0, -3, k)[:, None]
    q = np.empty((n, m))
    step = 10_000
    for s in range(0, n, step):
        e = min(n, s + step)
        q[s:e] = rng.standard_normal((e - s, k)) @ coef
        q[s:e] += 1e-4 * rng.standard_normal((e - s, m)) + 1.0
    return q


def cpu_seconds() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def timed_pod(q: np.ndarray, rank: int, method: str,
              mixed_precision: bool = True) -> tuple[POD, float, float]:
    t0, c0 = time.perf_counter(), cpu_seconds()
    pod = POD(q, rank=rank, method=method, mixed_precision=mixed_precision)
    return pod, time.perf_counter() - t0, cpu_seconds() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200_000)
    ap.add_argument("--m", type=int, default=2000)
    ap.add_argument("--rank", type=int, default=50)
    ap.add_argument("--method", default="auto",
                    choices=["auto", "svd", "snapshots", "randomized"])
    ap.add_argument("--compare", action="store_true",
                    help="also time the all-float64 randomized method and 'snapshots'")
    ap.add_argument("--n-ref", type=int, default=10_000)
    args = ap.parse_args()
    n, m, rank = args.n, args.m, args.rank
    print(f"POD: {m} snapshots x {n} values, rank {rank}; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (shared)")

    if args.n_ref > 0:  # accuracy against the exact SVD on a smaller instance
        q = make_snapshots(args.n_ref, m)
        pod, wall, cpu = timed_pod(q, rank, args.method)
        x = q - q.mean(axis=1)[:, None]
        s_ref = np.linalg.svd(x, compute_uv=False)
        best = np.sum(s_ref[:rank] ** 2) / np.sum(s_ref**2)
        print(f"  accuracy on {m} x {args.n_ref} ({pod.method}, {wall:.2f} s wall, "
              f"{cpu:.2f} s CPU) vs LAPACK SVD: leading {rank} singular values max rel. "
              f"error {np.max(np.abs(pod.singular_values[:rank] / s_ref[:rank] - 1)):.1e};"
              f" captured energy {pod.cumulative_energy[rank - 1]:.12f} vs optimal "
              f"{best:.12f}; total energy rel. error "
              f"{pod.total_energy / np.sum(s_ref**2) - 1:.1e}")
        del q, x

    q = make_snapshots(n, m)
    gen_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"  data {q.nbytes / 2**30:.2f} GiB (max RSS after making it {gen_rss:.2f} GiB)")
    runs = [(args.method, True)]
    if args.compare:
        runs += [("randomized", False), ("snapshots", True)]
    for method, mixed in runs:
        pod, wall, cpu = timed_pod(q, rank, method, mixed)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        ortho = np.max(np.abs(pod.modes.T @ pod.modes - np.eye(rank)))
        sketch = f" (first iteration {pod.sketch_dtype})" if pod.sketch_dtype else ""
        print(f"  method={pod.method}{sketch} wall {wall:6.2f} s  CPU {cpu:6.2f} s  peak RSS "
              f"{peak:.2f} GiB  |  energy of {rank} modes {pod.cumulative_energy[rank - 1]:.12f}"
              f"  s[{rank - 1}]/s[0] {pod.singular_values[rank - 1] / pod.singular_values[0]:.3e}"
              f"  max|V^T V - I| {ortho:.1e}")
        del pod


if __name__ == "__main__":
    main()
