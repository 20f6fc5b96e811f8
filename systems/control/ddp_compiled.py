"""Numba-compiled inner loops of the DDP solver (``systems.control.ddp``): rollouts and the
``m = 1`` backward recursion.

The expert's time per MPC tick is a few thousand scalar operations on 4-element vectors in
three sequential loops over the horizon (the nominal rollout, the line-search rollouts and the
backward pass). Interpreted Python spends microseconds per operation there; these kernels run
the same loops compiled, with the same operations in the same order as the Python paths of
``DdpSolver`` (which stay, as the reference a test compares against and as the fallback when a
model has no compiled dynamics). The Jacobians are not here: they come from Drake's
``AutoDiffXd`` or from a kernel compiled from their symbolic derivation
(``EulerDiscretization.jacobians``, ``systems.control.symbolic_jacobians``).

A compiled model is a ``numba.cfunc`` of ``COMPILED_DYNAMICS_SIGNATURE``
(``systems.plants.model``),
``dynamics(x, u, parameters, out)``, writing ``xdot = f(x, u)`` into ``out``; ``parameters`` is a
float array the caller may change between calls (the MPC's model parameters). See
``systems.plants.cartpole.cartpole_dynamics_compiled``. A ``cfunc`` rather than a jitted function:
kernels that take a jitted function as an argument are compiled again in every process (the
argument's type is tied to the object), while a ``cfunc``'s type is its signature, so the
kernels are compiled once and cached on disk (``cache=True``) for every later process and
worker.
"""

import math

import numba
import numpy as np

from systems.plants.model import COMPILED_DYNAMICS_SIGNATURE

__all__ = ["COMPILED_DYNAMICS_SIGNATURE", "backward_scalar_control", "forward_pass", "rollout"]


@numba.njit(cache=True)
def rollout(dynamics, parameters, time_step, x0, controls):
    """Euler rollout of ``controls`` ``(N, m)`` from ``x0``: ``(N + 1, n)`` states.

    A rollout that diverges (a non-finite state) is nan from the next state on.
    """
    horizon = controls.shape[0]
    n = x0.size
    states = np.empty((horizon + 1, n))
    xdot = np.empty(n)
    states[0] = x0
    diverged = False
    for t in range(horizon):
        if diverged:
            states[t + 1] = math.nan
            continue
        dynamics(states[t], controls[t], parameters, xdot)
        for i in range(n):
            value = states[t, i] + time_step * xdot[i]
            states[t + 1, i] = value
            if not math.isfinite(value):
                diverged = True
    return states


@numba.njit(cache=True)
def forward_pass(
    dynamics,
    parameters,
    time_step,
    x0,
    nominal_states,
    controls,
    feedforward,
    gains,
    alpha,
    lower,
    upper,
):
    """Rolls out ``u = controls + alpha k + K (x - nominal)``, clamped into ``[lower, upper]``.

    Returns ``(states (N + 1, n), controls (N, m), finite)``; ``finite`` is False when the
    rollout diverged (the line search then rejects the step).
    """
    horizon, m = controls.shape
    n = x0.size
    new_states = np.empty((horizon + 1, n))
    new_controls = np.empty((horizon, m))
    xdot = np.empty(n)
    new_states[0] = x0
    for t in range(horizon):
        for j in range(m):
            u_j = controls[t, j] + alpha * feedforward[t, j]
            for i in range(n):
                u_j += gains[t, j, i] * (new_states[t, i] - nominal_states[t, i])
            new_controls[t, j] = min(max(u_j, lower[j]), upper[j])
        dynamics(new_states[t], new_controls[t], parameters, xdot)
        for i in range(n):
            value = new_states[t, i] + time_step * xdot[i]
            if not math.isfinite(value):
                return new_states, new_controls, False
            new_states[t + 1, i] = value
    return new_states, new_controls, True


@numba.njit(cache=True)
def backward_scalar_control(f, lz, lzz, terminal_vx, terminal_vxx, lower, upper, mu):
    """The ``m = 1`` backward recursion of ``DdpSolver._backward_scalar_control``, compiled.

    Args:
        f: ``[A B]`` per knot ``(N, n, n + 1)``.
        lz, lzz: Running cost gradient ``(N, n + 1)`` and Hessian ``(N, n + 1, n + 1)``
            (times ``dt``).
        terminal_vx, terminal_vxx: Terminal value gradient ``(n,)`` and Hessian ``(n, n)``.
        lower, upper: Bounds on the control step ``(N, 1)``.
        mu: Regularisation of ``Q_uu``.

    Returns:
        ``(k (N, 1), K (N, 1, n), dv_linear, dv_quadratic, positive_definite)``.
    """
    horizon, n, width = f.shape
    feedforward = np.empty((horizon, 1))
    gains = np.empty((horizon, 1, n))
    vx = terminal_vx.copy()
    vxx = terminal_vxx.copy()
    qz = np.empty(width)
    qzz = np.empty((width, width))
    vf = np.empty((n, width))
    dv1 = 0.0
    dv2 = 0.0
    for t in range(horizon - 1, -1, -1):
        for i in range(n):  # vf = Vxx [A B]
            for j in range(width):
                total = 0.0
                for k in range(n):
                    total += vxx[i, k] * f[t, k, j]
                vf[i, j] = total
        for i in range(width):  # Qz = lz + [A B]' Vx, Qzz = lzz + [A B]' Vxx [A B]
            total = 0.0
            for k in range(n):
                total += f[t, k, i] * vx[k]
            qz[i] = lz[t, i] + total
            for j in range(width):
                total = 0.0
                for k in range(n):
                    total += f[t, k, i] * vf[k, j]
                qzz[i, j] = lzz[t, i, j] + total
        quu = qzz[n, n]
        h = quu + mu
        if not h > 0:
            return feedforward, gains, 0.0, 0.0, False
        qu = qz[n]
        k0 = -qu / h
        if lower[t, 0] <= k0 <= upper[t, 0]:
            scale = -1.0 / h
            for i in range(n):
                gains[t, 0, i] = qzz[n, i] * scale
            rank_one = quu / (h * h) - 2.0 / h
            for i in range(n):
                vx[i] = qz[i] + gains[t, 0, i] * (quu * k0 + qu) + qzz[n, i] * k0
                for j in range(n):
                    vxx[i, j] = qzz[i, j] + qzz[n, i] * qzz[n, j] * rank_one
        else:
            k0 = lower[t, 0] if k0 < lower[t, 0] else upper[t, 0]
            for i in range(n):
                gains[t, 0, i] = 0.0
                vx[i] = qz[i] + qzz[n, i] * k0
                for j in range(n):
                    vxx[i, j] = qzz[i, j]
        feedforward[t, 0] = k0
        dv1 += k0 * qu
        dv2 += 0.5 * k0 * k0 * quu
    return feedforward, gains, dv1, dv2, True


@numba.njit(cache=True)
def _cholesky_solve(matrix, mask, right, out):
    """Solves ``matrix[mask, mask] x = right[mask]`` (SPD) into ``out[mask]`` (others 0);
    returns False if the masked block is not positive definite."""
    m = matrix.shape[0]
    index = np.empty(m, dtype=np.int64)
    size = 0
    for i in range(m):
        if mask[i]:
            index[size] = i
            size += 1
    lower = np.zeros((size, size))
    for i in range(size):
        for j in range(i + 1):
            total = matrix[index[i], index[j]]
            for k in range(j):
                total -= lower[i, k] * lower[j, k]
            if i == j:
                if not total > 0.0:
                    return False
                lower[i, i] = np.sqrt(total)
            else:
                lower[i, j] = total / lower[j, j]
    half = np.empty(size)
    for i in range(size):
        total = right[index[i]]
        for k in range(i):
            total -= lower[i, k] * half[k]
        half[i] = total / lower[i, i]
    for i in range(m):
        out[i] = 0.0
    for i in range(size - 1, -1, -1):
        total = half[i]
        for k in range(i + 1, size):
            total -= lower[k, i] * out[index[k]]
        out[index[i]] = total / lower[i, i]
    return True


@numba.njit(cache=True)
def _quadratic(hessian, gradient, k):
    m = k.shape[0]
    total = 0.0
    for i in range(m):
        inner = 0.0
        for j in range(m):
            inner += hessian[i, j] * k[j]
        total += 0.5 * k[i] * inner + gradient[i] * k[i]
    return total


@numba.njit(cache=True)
def box_qp(hessian, gradient, lower, upper, initial, iterations):
    """``ddp._box_qp`` compiled: ``min 0.5 k'Hk + g'k`` s.t. ``lower <= k <= upper`` by
    projected Newton with an Armijo search; returns ``(k, free)``."""
    m = gradient.shape[0]
    k = np.minimum(np.maximum(initial, lower), upper)
    free = np.ones(m, dtype=np.bool_)
    grad = np.empty(m)
    step = np.empty(m)
    candidate = np.empty(m)
    for _ in range(iterations):
        any_free = False
        for i in range(m):
            total = gradient[i]
            for j in range(m):
                total += hessian[i, j] * k[j]
            grad[i] = total
            clamped = (k[i] <= lower[i] and total > 0.0) or (k[i] >= upper[i] and total < 0.0)
            free[i] = not clamped
            any_free = any_free or free[i]
        if not any_free:
            break
        _cholesky_solve(hessian, free, grad, step)
        for i in range(m):
            step[i] = -step[i]
        value = _quadratic(hessian, gradient, k)
        alpha = 1.0
        accepted = False
        while alpha > 1e-10:
            for i in range(m):
                candidate[i] = min(max(k[i] + alpha * step[i], lower[i]), upper[i])
            if _quadratic(hessian, gradient, candidate) <= value - 1e-12 * alpha:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        change = 0.0
        for i in range(m):
            change = max(change, abs(candidate[i] - k[i]))
            k[i] = candidate[i]
        if change < 1e-12:
            break
    return k, free


@numba.njit(cache=True)
def _q_expansion(f_t, lz_t, lzz_t, vx, vxx, vf, qz, qzz) -> None:
    """``Qz = lz + [A B]' Vx`` and ``Qzz = lzz + [A B]' Vxx [A B]`` into ``qz``, ``qzz``."""
    n, width = f_t.shape
    for i in range(n):
        for j in range(width):
            total = 0.0
            for k in range(n):
                total += vxx[i, k] * f_t[k, j]
            vf[i, j] = total
    for i in range(width):
        total = 0.0
        for k in range(n):
            total += f_t[k, i] * vx[k]
        qz[i] = lz_t[i] + total
        for j in range(width):
            total = 0.0
            for k in range(n):
                total += f_t[k, i] * vf[k, j]
            qzz[i, j] = lzz_t[i, j] + total


@numba.njit(cache=True)
def backward_general(f, lz, lzz, terminal_vx, terminal_vxx, lower, upper, mu, iterations):
    """``DdpSolver._backward_general`` compiled (any number of controls, a box QP per knot).

    Returns:
        ``(k (N, m), K (N, m, n), dv_linear, dv_quadratic, positive_definite)``.
    """
    horizon, n, width = f.shape
    m = width - n
    feedforward = np.zeros((horizon, m))
    gains = np.zeros((horizon, m, n))
    vx = terminal_vx.copy()
    vxx = terminal_vxx.copy()
    qz = np.empty(width)
    qzz = np.empty((width, width))
    vf = np.empty((n, width))
    h = np.empty((m, m))
    column = np.empty(m)
    solved = np.empty(m)
    dv1 = 0.0
    dv2 = 0.0
    for t in range(horizon - 1, -1, -1):
        _q_expansion(f[t], lz[t], lzz[t], vx, vxx, vf, qz, qzz)
        for i in range(m):
            for j in range(m):
                h[i, j] = qzz[n + i, n + j] + (mu if i == j else 0.0)
        everything = np.ones(m, dtype=np.bool_)
        if not _cholesky_solve(h, everything, qz[n:], solved):
            return feedforward, gains, 0.0, 0.0, False
        previous = feedforward[t + 1].copy() if t + 1 < horizon else np.zeros(m)
        k0, free = box_qp(h, qz[n:].copy(), lower[t], upper[t], previous, iterations)
        big_k = np.zeros((m, n))
        for i in range(n):
            for r in range(m):
                column[r] = qzz[n + r, i]
            _cholesky_solve(h, free, column, solved)
            for r in range(m):
                big_k[r, i] = -solved[r] if free[r] else 0.0
        feedforward[t] = k0
        gains[t] = big_k
        # Value update (Tassa 2012, eq. 11) with the unregularised Q_uu, written out
        # (numba's matrix products need scipy's BLAS): with Qu = qz[n:], Quu = qzz[n:, n:],
        # Qux = qzz[n:, :n]
        for r in range(m):
            inner = 0.0
            for c in range(m):
                inner += qzz[n + r, n + c] * k0[c]
            dv1 += k0[r] * qz[n + r]
            dv2 += 0.5 * k0[r] * inner
            column[r] = inner + qz[n + r]  # Quu k + Qu
        kt_quu = np.zeros((n, m))  # K' Quu
        for i in range(n):
            for c in range(m):
                total = 0.0
                for r in range(m):
                    total += big_k[r, i] * qzz[n + r, n + c]
                kt_quu[i, c] = total
        for i in range(n):
            total = qz[i]
            for r in range(m):
                total += big_k[r, i] * column[r] + qzz[n + r, i] * k0[r]
            vx[i] = total
        for i in range(n):
            for j in range(n):
                total = qzz[i, j]
                for r in range(m):
                    total += (
                        kt_quu[i, r] * big_k[r, j]
                        + big_k[r, i] * qzz[n + r, j]
                        + qzz[n + r, i] * big_k[r, j]
                    )
                vxx[i, j] = total
        for i in range(n):
            for j in range(i + 1, n):
                mean = 0.5 * (vxx[i, j] + vxx[j, i])
                vxx[i, j] = mean
                vxx[j, i] = mean
    return feedforward, gains, dv1, dv2, True


__all__ = [
    "COMPILED_DYNAMICS_SIGNATURE",
    "backward_general",
    "backward_scalar_control",
    "box_qp",
    "forward_pass",
    "rollout",
]
