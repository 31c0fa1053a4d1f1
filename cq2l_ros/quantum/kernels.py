"""Compiled (numba) kernels of the re-uploading circuit: forward, adjoint backward, serving.

The same circuit as ``circuit.ReuploadingCircuit`` (the numpy path, which stays the reference)
in the computational basis, applied gate by gate instead of as dense layer matrices. Stage 0
is ``V_0 = kron_q U_0q`` on ``|0>``, computed as the product state it is; stage ``s = 1..L``
applies per qubit the fused per-sample 2x2 gate ``M = U_sq RX(theta[s-1, q])`` (encoding,
then the next variational rotation), with the CZ ring (a +-1 diagonal) after every stage
but the last. Gradients use the adjoint method: one backward sweep un-applies each gate to
the state and the adjoint vector and collects the 2x2 environment of the gate, from which
the encoding angle's and the rotation angles' derivatives follow in closed form.

Layout: states are split into real and imaginary ``(N, R)`` float arrays with the R rows
(samples) innermost, so each gate is a loop over amplitude pairs around a contiguous loop
over rows that LLVM vectorises (AVX-512 here).

Arithmetic per sample (N = 2**n, L layers): the forward sweep applies ``L n`` dense 2x2
gates, 14 real flops per amplitude each, and keeps the state before each gate of the rows to
differentiate; the backward sweep costs 30 per amplitude per gate (the gate un-applied to
the adjoint vector, and the environment against the kept state). Per CQ2L update at batch B (forward of A over
s and s', of B over s', backward of A over s)::

    flops = 3 B L n N 14 + B L n N 30

CartPole-v0 (n 4, L 5, B 16): 0.37 Mflop; Acrobot-v1 (n 6, L 5, B 16): 2.2 Mflop; the dense
layer products of the numpy path cost 2 resp. 30 Mflop. The arithmetic bound is that count
at the rate of the gate loop itself on a state in cache with no call overhead, measured by
``benchmarks/core_speed.py`` (2 cores, AVX-512, shared and loaded machine; medians of 3 runs)::

    circuit      bound    gate loop    kernels               whole update   bound/update
    CartPole-v0  23 us    16 Gflop/s   74 us (5.0 Gflop/s)   107 us         22 %
    Acrobot-v1   136 us   16 Gflop/s   277 us (8.0 Gflop/s)  333 us         41 %

(the numpy path, same runs: 643 us and 2834 us.)

CartPole is still bound by fixed costs (the half-angle sines and cosines of the 960 encoding
angles, array boxing at each of the three calls, Adam's numpy steps); Acrobot by the
arithmetic, at half the gate loop's rate (likely the backward sweep's environment loop and the
short row loops of 16 rows).

Numba compiles on first use and caches to disk (``cache=True``; 12 s cold on the loaded
machine, 0.4 s from the cache), so only the first run on a machine pays the compile.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numba as nb
import numpy as np

# A source file on disk is where numba keeps its cache (not inside a zipped install).
_JIT: dict[str, Any] = {"cache": os.path.isfile(__file__), "nogil": True, "error_model": "numpy"}


@nb.njit(**_JIT)
def _rotation(a: float, b: float, c: float, out: np.ndarray) -> None:
    """``RZ(c) RY(b) RX(a)`` into the complex 2x2 ``out``."""
    ca, sa = math.cos(a / 2), math.sin(a / 2)
    cb, sb = math.cos(b / 2), math.sin(b / 2)
    phase = complex(math.cos(c / 2), -math.sin(c / 2))
    out[0, 0] = phase * complex(cb * ca, sb * sa)
    out[0, 1] = phase * complex(-sb * ca, -cb * sa)
    out[1, 0] = phase.conjugate() * complex(sb * ca, -cb * sa)
    out[1, 1] = phase.conjugate() * complex(cb * ca, -sb * sa)


@nb.njit(**_JIT)
def rotations(var_angles: np.ndarray) -> np.ndarray:
    """``RZ RY RX`` of ``var_angles`` ``(K, L+1, n, 3)`` as ``(K, L+1, n, 2, 2)`` complex."""
    k_count, stages, n = var_angles.shape[0], var_angles.shape[1], var_angles.shape[2]
    out = np.empty((k_count, stages, n, 2, 2), dtype=np.complex128)
    for k in range(k_count):
        for s in range(stages):
            for q in range(n):
                _rotation(var_angles[k, s, q, 0], var_angles[k, s, q, 1], var_angles[k, s, q, 2], out[k, s, q])
    return out


@nb.njit(**_JIT)
def encoding_angles(lam: np.ndarray, net: np.ndarray, obs: np.ndarray, arctan: bool) -> np.ndarray:
    """``theta[r, l, q] = lam[net[r], l, q] * obs[r, q]`` (its arctan with ``arctan``)."""
    rows, layers, n = obs.shape[0], lam.shape[1], lam.shape[2]
    out = np.empty((rows, layers, n))
    for r in range(rows):
        for layer in range(layers):
            for q in range(n):
                t = lam[net[r], layer, q] * obs[r, q]
                out[r, layer, q] = math.atan(t) if arctan else t
    return out


@nb.njit(**_JIT)
def _fused_gates(units: np.ndarray, net: np.ndarray, enc: np.ndarray):
    """Per-row gates ``(L+1, n, 2, 2, R)`` (real, imaginary): stage 0 is ``U_0q``, stage s
    ``U_sq RX(enc[r, s-1, q])``; also cos and sin of the half encoding angles ``(R, L, n)``.
    """
    rows, stages, n = net.shape[0], units.shape[1], units.shape[2]
    gr = np.empty((stages, n, 2, 2, rows))
    gi = np.empty((stages, n, 2, 2, rows))
    cos_half = np.empty((rows, stages - 1, n))
    sin_half = np.empty((rows, stages - 1, n))
    for s in range(stages):
        for q in range(n):
            for r in range(rows):
                u = units[net[r], s, q]
                if s == 0:
                    m00, m01, m10, m11 = u[0, 0], u[0, 1], u[1, 0], u[1, 1]
                else:
                    t = enc[r, s - 1, q]
                    c, sn = math.cos(t / 2), math.sin(t / 2)
                    cos_half[r, s - 1, q], sin_half[r, s - 1, q] = c, sn
                    mis = complex(0.0, -sn)
                    m00 = u[0, 0] * c + u[0, 1] * mis
                    m01 = u[0, 0] * mis + u[0, 1] * c
                    m10 = u[1, 0] * c + u[1, 1] * mis
                    m11 = u[1, 0] * mis + u[1, 1] * c
                gr[s, q, 0, 0, r], gi[s, q, 0, 0, r] = m00.real, m00.imag
                gr[s, q, 0, 1, r], gi[s, q, 0, 1, r] = m01.real, m01.imag
                gr[s, q, 1, 0, r], gi[s, q, 1, 0, r] = m10.real, m10.imag
                gr[s, q, 1, 1, r], gi[s, q, 1, 1, r] = m11.real, m11.imag
    return gr, gi, cos_half, sin_half


@nb.njit(**_JIT)
def _apply_gate(sr, si, gr, gi, n, q, inverse):
    """Apply the per-row 2x2 gate (or its adjoint) on qubit ``q`` to the states in place."""
    dim, rows = sr.shape[0], sr.shape[1]
    stride = 1 << (n - 1 - q)
    if inverse:  # M^dagger: conjugate transpose
        ar, ai = gr[0, 0], -gi[0, 0]
        br, bi = gr[1, 0], -gi[1, 0]
        cr, ci = gr[0, 1], -gi[0, 1]
        dr, di = gr[1, 1], -gi[1, 1]
    else:
        ar, ai = gr[0, 0], gi[0, 0]
        br, bi = gr[0, 1], gi[0, 1]
        cr, ci = gr[1, 0], gi[1, 0]
        dr, di = gr[1, 1], gi[1, 1]
    for block in range(0, dim, 2 * stride):
        for j in range(block, block + stride):
            k = j + stride
            for r in range(rows):
                xr, xi, yr, yi = sr[j, r], si[j, r], sr[k, r], si[k, r]
                sr[j, r] = ar[r] * xr - ai[r] * xi + br[r] * yr - bi[r] * yi
                si[j, r] = ar[r] * xi + ai[r] * xr + br[r] * yi + bi[r] * yr
                sr[k, r] = cr[r] * xr - ci[r] * xi + dr[r] * yr - di[r] * yi
                si[k, r] = cr[r] * xi + ci[r] * xr + dr[r] * yi + di[r] * yr


@nb.njit(**_JIT)
def _diagonal(sr, si, cz):
    for j in range(sr.shape[0]):
        if cz[j] < 0:
            for r in range(sr.shape[1]):
                sr[j, r] = -sr[j, r]
                si[j, r] = -si[j, r]


@nb.njit(**_JIT)
def _evolve(gr, gi, cz, n, keep):
    """Final states ``(N, R)`` (real, imaginary) of the gate stack ``_fused_gates`` made, and
    the states of the first ``keep`` rows before each gate of stages 1..L, ``(L, n, N, keep)``.
    """
    stages, rows, dim = gr.shape[0], gr.shape[4], 1 << n
    hist_r = np.empty((stages - 1, n, dim, keep))
    hist_i = np.empty((stages - 1, n, dim, keep))
    sr = np.ones((dim, rows))
    si = np.zeros((dim, rows))
    # Stage 0 on |0>: the product state of the first columns of U_0q.
    for q in range(n):
        shift = n - 1 - q
        for j in range(dim):
            bit = (j >> shift) & 1
            for r in range(rows):
                ur, ui = gr[0, q, bit, 0, r], gi[0, q, bit, 0, r]
                xr, xi = sr[j, r], si[j, r]
                sr[j, r] = xr * ur - xi * ui
                si[j, r] = xr * ui + xi * ur
    for s in range(1, stages):
        _diagonal(sr, si, cz)
        for q in range(n):
            for j in range(dim):  # explicit loops: slice assignment costs seconds of compile time
                for r in range(keep):
                    hist_r[s - 1, q, j, r] = sr[j, r]
                    hist_i[s - 1, q, j, r] = si[j, r]
            _apply_gate(sr, si, gr[s, q], gi[s, q], n, q, False)
    return sr, si, hist_r, hist_i


@nb.njit(**_JIT)
def forward(var_stack, net, enc, cz, signs, keep):
    """Expectations ``(R, A)`` of rows ``r`` (network ``net[r]`` with angles
    ``var_stack[net[r]]`` ``(K, L+1, n, 3)``, encoding angles ``enc[r]``); also the gates
    (with the half-angle cosines and sines) and the states (final, and of the first ``keep``
    rows before each gate), which ``backward`` needs for up to ``keep`` leading rows.
    """
    units = rotations(var_stack)
    n = units.shape[2]
    gr, gi, cos_half, sin_half = _fused_gates(units, net, enc)
    sr, si, hist_r, hist_i = _evolve(gr, gi, cz, n, keep)
    rows, dim, count = net.shape[0], sr.shape[0], signs.shape[1]
    out = np.zeros((rows, count))
    for j in range(dim):
        for a in range(count):
            sign = signs[j, a]
            if sign != 0.0:
                for r in range(rows):
                    out[r, a] += sign * (sr[j, r] * sr[j, r] + si[j, r] * si[j, r])
    return out, (gr, gi, cos_half, sin_half), (sr, si, hist_r, hist_i)


@nb.njit(**_JIT)
def _angle_gradients(angles, env, out):
    """d/d(a, b, c) of ``2 Re sum_kl U_kl E_kl``, ``U = RZ(c) RY(b) RX(a)`` (see circuit.py)."""
    a, b, c = angles[0], angles[1], angles[2]
    unit = np.empty((2, 2), dtype=np.complex128)
    _rotation(a, b, c, unit)
    # d/da: U (-i X / 2), X swaps the columns.
    total = 0j
    for k in range(2):
        total += unit[k, 1] * env[k, 0] + unit[k, 0] * env[k, 1]
    out[0] += total.imag
    # d/db: RZ dRY RX with dRY = 1/2 [[-sb, -cb], [cb, -sb]].
    ca, sa = math.cos(a / 2), math.sin(a / 2)
    cb, sb = math.cos(b / 2), math.sin(b / 2)
    phase = complex(math.cos(c / 2), -math.sin(c / 2))
    rx00, rx01 = complex(ca, 0.0), complex(0.0, -sa)
    d00, d01, d10, d11 = -sb / 2, -cb / 2, cb / 2, -sb / 2
    row0 = (phase * (d00 * rx00 + d01 * rx01), phase * (d00 * rx01 + d01 * rx00))
    row1 = (phase.conjugate() * (d10 * rx00 + d11 * rx01), phase.conjugate() * (d10 * rx01 + d11 * rx00))
    total = row0[0] * env[0, 0] + row0[1] * env[0, 1] + row1[0] * env[1, 0] + row1[1] * env[1, 1]
    out[1] += 2.0 * total.real
    # d/dc: (-i Z / 2) U.
    total = unit[0, 0] * env[0, 0] + unit[0, 1] * env[0, 1] - unit[1, 0] * env[1, 0] - unit[1, 1] * env[1, 1]
    out[2] += total.imag


@nb.njit(**_JIT)
def _add_environment(psi_r, psi_i, lam_r, lam_i, n, q, env):
    """Add the environment ``E[k, l] = sum conj(lambda[k]) psi[l]`` of a gate on qubit ``q``
    into ``env`` ``(8, R)`` (real and imaginary parts of E00, E01, E10, E11).

    A loop of its own (not fused with the un-applying passes): with few arrays in the inner
    loop LLVM vectorises it over the rows; fused it stayed scalar.
    """
    dim, rows = lam_r.shape[0], lam_r.shape[1]  # psi may hold more rows than lambda
    stride = 1 << (n - 1 - q)
    for block in range(0, dim, 2 * stride):
        for j in range(block, block + stride):
            k = j + stride
            for r in range(rows):
                ur, ui, vr, vi = psi_r[j, r], psi_i[j, r], psi_r[k, r], psi_i[k, r]
                xr, xi, yr, yi = lam_r[j, r], lam_i[j, r], lam_r[k, r], lam_i[k, r]
                env[0, r] += xr * ur + xi * ui
                env[1, r] += xr * ui - xi * ur
                env[2, r] += xr * vr + xi * vi
                env[3, r] += xr * vi - xi * vr
                env[4, r] += yr * ur + yi * ui
                env[5, r] += yr * ui - yi * ur
                env[6, r] += yr * vr + yi * vi
                env[7, r] += yr * vi - yi * vr


@nb.njit(**_JIT)
def stacked_backward(var_stack, member_net, gates, states, cz, signs, d_expectations):
    """Gradients of ``sum(d_expectations * expectations)`` over the first ``Rb`` rows of a
    ``forward`` pass, where those rows belong to ``M = len(member_net)`` networks in equal
    consecutive blocks (member ``m``: rows ``m Rb/M ..``, angles ``var_stack[member_net[m]]``):
    ``(d_var (M, L+1, n, 3), d_enc (Rb, L, n))``. ``backward`` for several networks: the same
    operations in the same order per member, so each member gets what ``backward`` gives it.
    A function of its own rather than the body of ``backward``: as the one-member case it
    doubled the compile of the single-run update (6 s -> 12 s cold), and only sweeps need it.
    """
    gr, gi, cos_half, sin_half = gates
    sr, si, hist_r, hist_i = states
    rows, members = d_expectations.shape[0], member_net.shape[0]
    per_member = rows // members
    stages, n, dim, count = gr.shape[0], gr.shape[1], sr.shape[0], signs.shape[1]
    # The gate arrays hold more rows than are differentiated: loops run over the state's rows.
    lam_r, lam_i = np.empty((dim, rows)), np.empty((dim, rows))
    psi_r, psi_i = np.empty((dim, rows)), np.empty((dim, rows))
    for j in range(dim):
        for r in range(rows):
            w = 0.0
            for a in range(count):
                w += signs[j, a] * d_expectations[r, a]
            lam_r[j, r], lam_i[j, r] = w * sr[j, r], w * si[j, r]
    d_var = np.zeros((members, stages, n, 3))
    d_enc = np.empty((rows, stages - 1, n))
    env = np.empty((8, rows))
    env_u = np.empty((2, 2), dtype=np.complex128)
    for s in range(stages - 1, -1, -1):
        if s < stages - 1:
            _diagonal(lam_r, lam_i, cz)
        if s == 0:  # the state after stage 0 is CZ times the one kept before gate (1, 0)
            for j in range(dim):
                for r in range(rows):
                    psi_r[j, r], psi_i[j, r] = cz[j] * hist_r[0, 0, j, r], cz[j] * hist_i[0, 0, j, r]
        for q in range(n - 1, -1, -1):
            env.fill(0.0)
            if s == 0:  # stage 0 is not kept: un-apply its gates to the product state
                _apply_gate(psi_r, psi_i, gr[s, q], gi[s, q], n, q, True)
                _add_environment(psi_r, psi_i, lam_r, lam_i, n, q, env)
            else:
                _add_environment(hist_r[s - 1, q], hist_i[s - 1, q], lam_r, lam_i, n, q, env)
            _apply_gate(lam_r, lam_i, gr[s, q], gi[s, q], n, q, True)
            for m in range(members):
                env_u.fill(0.0)
                for r in range(m * per_member, (m + 1) * per_member):
                    e00, e01 = complex(env[0, r], env[1, r]), complex(env[2, r], env[3, r])
                    e10, e11 = complex(env[4, r], env[5, r]), complex(env[6, r], env[7, r])
                    if s == 0:
                        env_u[0, 0] += e00
                        env_u[0, 1] += e01
                        env_u[1, 0] += e10
                        env_u[1, 1] += e11
                        continue
                    m00 = complex(gr[s, q, 0, 0, r], gi[s, q, 0, 0, r])
                    m01 = complex(gr[s, q, 0, 1, r], gi[s, q, 0, 1, r])
                    m10 = complex(gr[s, q, 1, 0, r], gi[s, q, 1, 0, r])
                    m11 = complex(gr[s, q, 1, 1, r], gi[s, q, 1, 1, r])
                    # d/dtheta of M = U RX(theta): M (-i X / 2).
                    d_enc[r, s - 1, q] = (m01 * e00 + m00 * e01 + m11 * e10 + m10 * e11).imag
                    # Environment of U: E RX^T (RX is symmetric).
                    c, mis = cos_half[r, s - 1, q], complex(0.0, -sin_half[r, s - 1, q])
                    env_u[0, 0] += e00 * c + e01 * mis
                    env_u[0, 1] += e00 * mis + e01 * c
                    env_u[1, 0] += e10 * c + e11 * mis
                    env_u[1, 1] += e10 * mis + e11 * c
                _angle_gradients(var_stack[member_net[m], s, q], env_u, d_var[m, s, q])
    return d_var, d_enc


@nb.njit(**_JIT)
def backward(var_angles, gates, states, cz, signs, d_expectations):
    """Gradients of ``sum(d_expectations * expectations)`` over the first ``Rb`` rows
    (``d_expectations`` is ``(Rb, A)``; all of them of network 0) from what ``forward``
    returned: ``(d_var (L+1, n, 3), d_enc (Rb, L, n))``.
    """
    gr, gi, cos_half, sin_half = gates
    sr, si, hist_r, hist_i = states
    rows = d_expectations.shape[0]
    stages, n, dim, count = gr.shape[0], gr.shape[1], sr.shape[0], signs.shape[1]
    # The gate arrays hold more rows than are differentiated: loops run over the state's rows.
    lam_r, lam_i = np.empty((dim, rows)), np.empty((dim, rows))
    psi_r, psi_i = np.empty((dim, rows)), np.empty((dim, rows))
    for j in range(dim):
        for r in range(rows):
            w = 0.0
            for a in range(count):
                w += signs[j, a] * d_expectations[r, a]
            lam_r[j, r], lam_i[j, r] = w * sr[j, r], w * si[j, r]
    d_var = np.zeros((stages, n, 3))
    d_enc = np.empty((rows, stages - 1, n))
    env = np.empty((8, rows))
    env_u = np.empty((2, 2), dtype=np.complex128)
    for s in range(stages - 1, -1, -1):
        if s < stages - 1:
            _diagonal(lam_r, lam_i, cz)
        if s == 0:  # the state after stage 0 is CZ times the one kept before gate (1, 0)
            for j in range(dim):
                for r in range(rows):
                    psi_r[j, r], psi_i[j, r] = cz[j] * hist_r[0, 0, j, r], cz[j] * hist_i[0, 0, j, r]
        for q in range(n - 1, -1, -1):
            env.fill(0.0)
            if s == 0:  # stage 0 is not kept: un-apply its gates to the product state
                _apply_gate(psi_r, psi_i, gr[s, q], gi[s, q], n, q, True)
                _add_environment(psi_r, psi_i, lam_r, lam_i, n, q, env)
            else:
                _add_environment(hist_r[s - 1, q], hist_i[s - 1, q], lam_r, lam_i, n, q, env)
            _apply_gate(lam_r, lam_i, gr[s, q], gi[s, q], n, q, True)
            env_u.fill(0.0)
            for r in range(rows):
                e00, e01 = complex(env[0, r], env[1, r]), complex(env[2, r], env[3, r])
                e10, e11 = complex(env[4, r], env[5, r]), complex(env[6, r], env[7, r])
                if s == 0:
                    env_u[0, 0] += e00
                    env_u[0, 1] += e01
                    env_u[1, 0] += e10
                    env_u[1, 1] += e11
                    continue
                m00 = complex(gr[s, q, 0, 0, r], gi[s, q, 0, 0, r])
                m01 = complex(gr[s, q, 0, 1, r], gi[s, q, 0, 1, r])
                m10 = complex(gr[s, q, 1, 0, r], gi[s, q, 1, 0, r])
                m11 = complex(gr[s, q, 1, 1, r], gi[s, q, 1, 1, r])
                # d/dtheta of M = U RX(theta): M (-i X / 2).
                d_enc[r, s - 1, q] = (m01 * e00 + m00 * e01 + m11 * e10 + m10 * e11).imag
                # Environment of U: E RX^T (RX is symmetric).
                c, mis = cos_half[r, s - 1, q], complex(0.0, -sin_half[r, s - 1, q])
                env_u[0, 0] += e00 * c + e01 * mis
                env_u[0, 1] += e00 * mis + e01 * c
                env_u[1, 0] += e10 * c + e11 * mis
                env_u[1, 1] += e10 * mis + e11 * c
            _angle_gradients(var_angles[s, q], env_u, d_var[s, q])
    return d_var, d_enc


@nb.njit(**_JIT)
def stacked_input_gradients(d_enc, lam_stack, member_net, obs, arctan):
    """Chain rule from encoding angles to ``lam`` and to the inputs for rows in equal
    consecutive blocks of the members ``m`` (scalings ``lam_stack[member_net[m]]``):
    ``(d_lam (M, L, n) summed per member, d_obs (Rb, n))``; ``d_enc`` is rescaled in place by
    arctan' for the arctan encoding.
    """
    rows, layers, n = d_enc.shape
    members = member_net.shape[0]
    per_member = rows // members
    d_lam = np.zeros((members, layers, n))
    d_obs = np.zeros((rows, n))
    for r in range(rows):
        m = r // per_member
        k = member_net[m]
        for layer in range(layers):
            for q in range(n):
                g = d_enc[r, layer, q]
                if arctan:
                    t = lam_stack[k, layer, q] * obs[r, q]
                    g = g / (1.0 + t * t)
                    d_enc[r, layer, q] = g
                d_lam[m, layer, q] += g * obs[r, q]
                d_obs[r, q] += g * lam_stack[k, layer, q]
    return d_lam, d_obs


@nb.njit(**_JIT)
def input_gradients(d_enc, lam, obs, arctan):
    """Chain rule from encoding angles to ``lam`` (summed) and to the inputs: ``(d_lam (L, n),
    d_obs (Rb, n))``; ``d_enc`` is rescaled in place by arctan' for the arctan encoding.
    """
    rows, layers, n = d_enc.shape
    d_lam = np.zeros((layers, n))
    d_obs = np.zeros((rows, n))
    for r in range(rows):
        for layer in range(layers):
            for q in range(n):
                g = d_enc[r, layer, q]
                if arctan:
                    t = lam[layer, q] * obs[r, q]
                    g = g / (1.0 + t * t)
                    d_enc[r, layer, q] = g
                d_lam[layer, q] += g * obs[r, q]
                d_obs[r, q] += g * lam[layer, q]
    return d_lam, d_obs


@nb.njit(**_JIT)
def q_forward(phi, lam, net, obs, arctan, cz, signs, keep):
    """``QuantumQ``'s compiled pass: encoding angles of ``obs`` ``(R, n)`` for networks
    ``net[r]`` (``phi`` ``(K, L+1, n, 3)``, ``lam`` ``(K, L, n)``), then ``forward``.
    """
    return forward(phi, net, encoding_angles(lam, net, obs, arctan), cz, signs, keep)


@nb.njit(**_JIT)
def q_update_forward(phi_x, lam_x, nu_x, phi_y, lam_y, nu_y, obs, next_obs, arctan, cz, signs):
    """The passes of a double-Q update in one sweep: ``Q_X(s)``, ``Q_X(s')``, ``Q_Y(s')``; also
    ``<O>`` of X over s and what ``q_backward`` needs to differentiate X over s.
    """
    batch, n = obs.shape
    stages = phi_x.shape[0]
    phi = np.empty((2, stages, n, 3))
    lam = np.empty((2, stages - 1, n))
    for s in range(stages):
        for q in range(n):
            for i in range(3):
                phi[0, s, q, i], phi[1, s, q, i] = phi_x[s, q, i], phi_y[s, q, i]
            if s < stages - 1:
                lam[0, s, q], lam[1, s, q] = lam_x[s, q], lam_y[s, q]
    rows = np.empty((3 * batch, n))
    net = np.zeros(3 * batch, dtype=np.int64)
    for b in range(batch):
        net[2 * batch + b] = 1
        for q in range(n):
            rows[b, q], rows[batch + b, q], rows[2 * batch + b, q] = obs[b, q], next_obs[b, q], next_obs[b, q]
    expectations, gates, states = q_forward(phi, lam, net, rows, arctan, cz, signs, batch)
    count = expectations.shape[1]
    q_s, q_next_x, q_next_y = np.empty((batch, count)), np.empty((batch, count)), np.empty((batch, count))
    for b in range(batch):
        for a in range(count):
            q_s[b, a] = expectations[b, a] * nu_x[a]
            q_next_x[b, a] = expectations[batch + b, a] * nu_x[a]
            q_next_y[b, a] = expectations[2 * batch + b, a] * nu_y[a]
    return q_s, q_next_x, q_next_y, expectations[:batch], gates, states


@nb.njit(**_JIT)
def q_backward(phi, gates, states, cz, signs, dq, nu, lam, obs, arctan, expectations):
    """Gradients of ``sum(dq * Q)`` over the leading rows of a ``q_forward`` pass of
    network 0 (``phi``, ``lam``, ``nu`` its parameters, ``obs`` those rows):
    ``(d_phi, d_lam, d_nu)``.
    """
    rows, count = dq.shape
    d_exp = np.empty((rows, count))
    d_nu = np.zeros(count)
    for r in range(rows):
        for a in range(count):
            d_exp[r, a] = dq[r, a] * nu[a]
            d_nu[a] += dq[r, a] * expectations[r, a]
    d_phi, d_enc = backward(phi, gates, states, cz, signs, d_exp)
    return d_phi, input_gradients(d_enc, lam, obs, arctan)[0], d_nu


@nb.njit(**_JIT)
def double_q_loss(q_s, q_next_x, q_next_y, actions, rewards, terminated, gamma, alpha, delta):
    """``learners.double_q_target`` and ``learners.cq2l_loss_and_grad`` (the reference) in one
    call: ``(mean Huber TD loss, mean conservative gap, mean Q(s), dL/dQ)``.
    """
    batch, count = q_s.shape
    dq = np.zeros((batch, count))
    td_sum, gap_sum = 0.0, 0.0
    for b in range(batch):
        best = 0  # np.argmax: the first maximum, a NaN counting as the maximum
        for a in range(1, count):
            v, w = q_next_x[b, a], q_next_x[b, best]
            if v > w or (math.isnan(v) and not math.isnan(w)):
                best = a
        target = rewards[b] + gamma * (1.0 - terminated[b]) * q_next_y[b, best]
        taken = q_s[b, actions[b]]
        td = taken - target
        top = q_s[b, 0]
        for a in range(1, count):
            top = max(top, q_s[b, a])
        total = 0.0
        for a in range(count):
            total += math.exp(q_s[b, a] - top)
        lse = top + math.log(total)
        gap_sum += lse - taken
        size = abs(td)
        td_sum += 0.5 * td * td if size <= delta else delta * (size - 0.5 * delta)
        dq[b, actions[b]] = min(max(td, -delta), delta) / batch
        if alpha:
            for a in range(count):
                dq[b, a] += alpha * math.exp(q_s[b, a] - lse) / batch
            dq[b, actions[b]] -= alpha / batch
    q_sum = 0.0
    for b in range(batch):
        for a in range(count):
            q_sum += q_s[b, a]
    return td_sum / batch, gap_sum / batch, q_sum / (batch * count), dq


# Cephes' sin/cos (sin.c): pi/2 in three parts for the reduction, minimax polynomials on
# [-pi/4, pi/4]. Within an ulp of libm, and branch-free, so LLVM vectorises the loop of the
# stacked update's S x B x L x n half-angles (the library calls were two thirds of its gates).
_PIO2 = (1.57079625129699707031, 7.54978941586159635335e-8, 5.39030285815811905290e-15)
_SIN = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
        -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
        2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)


@nb.njit(**_JIT)
def _half_cos_sin(angles, cos_out, sin_out):
    """``cos(t / 2)``, ``sin(t / 2)`` of the flat ``angles`` into ``cos_out``, ``sin_out``
    (libm's where ``|t| > 2**20`` or not finite, beyond the reduction's accuracy).
    """
    for i in range(angles.shape[0]):
        x = angles[i] * 0.5
        k = math.floor(x * 0.63661977236758134308 + 0.5)  # nearest multiple of pi/2
        z = ((x - k * _PIO2[0]) - k * _PIO2[1]) - k * _PIO2[2]
        zz = z * z
        ps = (((((_SIN[0] * zz + _SIN[1]) * zz + _SIN[2]) * zz + _SIN[3]) * zz + _SIN[4]) * zz + _SIN[5])
        pc = (((((_COS[0] * zz + _COS[1]) * zz + _COS[2]) * zz + _COS[3]) * zz + _COS[4]) * zz + _COS[5])
        sz = z + z * zz * ps
        cz = 1.0 - 0.5 * zz + zz * zz * pc
        quadrant = int(k - 4.0 * math.floor(k * 0.25))  # k mod 4, also for negative k
        odd = quadrant & 1
        cos_sign = 1.0 - 2.0 * (((quadrant + 1) >> 1) & 1)
        sin_sign = 1.0 - 2.0 * ((quadrant >> 1) & 1)
        cos_out[i] = cos_sign * (sz if odd else cz)
        sin_out[i] = sin_sign * (cz if odd else sz)
    for i in range(angles.shape[0]):
        if not abs(angles[i]) <= 1048576.0:
            cos_out[i], sin_out[i] = math.cos(angles[i] / 2), math.sin(angles[i] / 2)


@nb.njit(**_JIT)
def _stacked_fused_gates(units, net, enc, block):
    """``_fused_gates`` for rows in blocks of ``block`` consecutive rows of one network (the
    stacked update's layout): each block's rotation is loaded once and the gate built in real
    arithmetic over the block's rows, the half-angle cosines and sines from ``_half_cos_sin``.
    The same gates to an ulp: ``(a + ib) c`` and ``(a + ib)(-i s)`` are ``ac + ibc`` and
    ``bs - ias`` exactly; only the cosines and sines round differently.
    """
    rows, stages, n = net.shape[0], units.shape[1], units.shape[2]
    gr = np.empty((stages, n, 2, 2, rows))
    gi = np.empty((stages, n, 2, 2, rows))
    cos_half = np.empty((rows, stages - 1, n))
    sin_half = np.empty((rows, stages - 1, n))
    _half_cos_sin(enc.reshape(-1), cos_half.reshape(-1), sin_half.reshape(-1))
    for s in range(stages):
        for q in range(n):
            for start in range(0, rows, block):
                u = units[net[start], s, q]
                ar, ai, br, bi = u[0, 0].real, u[0, 0].imag, u[0, 1].real, u[0, 1].imag
                cr, ci, dr, di = u[1, 0].real, u[1, 0].imag, u[1, 1].real, u[1, 1].imag
                for r in range(start, start + block):
                    if s == 0:
                        gr[s, q, 0, 0, r], gi[s, q, 0, 0, r] = ar, ai
                        gr[s, q, 0, 1, r], gi[s, q, 0, 1, r] = br, bi
                        gr[s, q, 1, 0, r], gi[s, q, 1, 0, r] = cr, ci
                        gr[s, q, 1, 1, r], gi[s, q, 1, 1, r] = dr, di
                    else:
                        c, sn = cos_half[r, s - 1, q], sin_half[r, s - 1, q]
                        # M = U RX: m00 = u00 c + u01 (-i s), m01 = u00 (-i s) + u01 c, ...
                        gr[s, q, 0, 0, r], gi[s, q, 0, 0, r] = ar * c + bi * sn, ai * c - br * sn
                        gr[s, q, 0, 1, r], gi[s, q, 0, 1, r] = ai * sn + br * c, bi * c - ar * sn
                        gr[s, q, 1, 0, r], gi[s, q, 1, 0, r] = cr * c + di * sn, ci * c - dr * sn
                        gr[s, q, 1, 1, r], gi[s, q, 1, 1, r] = ci * sn + dr * c, di * c - cr * sn
    return gr, gi, cos_half, sin_half


@nb.njit(**_JIT)
def _stacked_forward(phi, lam, net, obs, arctan, cz, signs, keep, block):
    """``q_forward`` with ``_stacked_fused_gates`` (rows in blocks of ``block`` of one network)."""
    units = rotations(phi)
    n = units.shape[2]
    gr, gi, cos_half, sin_half = _stacked_fused_gates(units, net, encoding_angles(lam, net, obs, arctan), block)
    sr, si, hist_r, hist_i = _evolve(gr, gi, cz, n, keep)
    rows, dim, count = net.shape[0], sr.shape[0], signs.shape[1]
    out = np.zeros((rows, count))
    for j in range(dim):
        for a in range(count):
            sign = signs[j, a]
            if sign != 0.0:
                for r in range(rows):
                    out[r, a] += sign * (sr[j, r] * sr[j, r] + si[j, r] * si[j, r])
    return out, (gr, gi, cos_half, sin_half), (sr, si, hist_r, hist_i)


@nb.njit(**_JIT)
def stacked_update(phi, lam, nu, x_slot, double_q, obs, next_obs, actions, rewards, terminated, gamma, alpha, delta,
                   arctan, cz, signs):
    """One update of S independent learners in one pass: the gradients of each member's
    loss (``learners.Learner.update``) for the network it updates, and its statistics.

    Member ``m`` owns networks ``m`` and ``S + m`` of the stacks ``phi`` ``(2S, L+1, n, 3)``,
    ``lam`` ``(2S, L, n)``, ``nu`` ``(2S, A)`` (A and B, or online and target); it updates
    ``X = x_slot[m] S + m`` against ``Y = (1 - x_slot[m]) S + m`` on its batch ``obs[m]``,
    ``next_obs[m]`` ``(B, n)``, ``actions[m]``, ... With ``double_q[m]`` the target is
    ``Q_Y(s', argmax Q_X(s'))``, else ``max_a Q_Y(s', a)`` (the target network). Rows: X(s) of
    every member (differentiated), X(s') of the double-Q members, Y(s') of every member.
    Returns ``(stats (S, 3): TD loss, conservative gap, mean Q; d_phi (S, L+1, n, 3);
    d_lam (S, L, n); d_nu (S, A))``.
    """
    members, batch, n = obs.shape
    count = nu.shape[1]
    doubles = 0
    for m in range(members):
        if double_q[m]:
            doubles += 1
    total = (2 * members + doubles) * batch
    rows = np.empty((total, n))
    net = np.empty(total, dtype=np.int64)
    member_net = np.empty(members, dtype=np.int64)
    next_x_row = np.full(members, -1, dtype=np.int64)
    first_y = (members + doubles) * batch
    i = members * batch
    for m in range(members):
        x = x_slot[m] * members + m
        member_net[m] = x
        if double_q[m]:
            next_x_row[m] = i
            i += batch
        for b in range(batch):
            r, ry = m * batch + b, first_y + m * batch + b
            net[r], net[ry] = x, (1 - x_slot[m]) * members + m
            if double_q[m]:
                net[next_x_row[m] + b] = x
            for q in range(n):
                rows[r, q], rows[ry, q] = obs[m, b, q], next_obs[m, b, q]
                if double_q[m]:
                    rows[next_x_row[m] + b, q] = next_obs[m, b, q]
    kept = members * batch
    expectations, gates, states = _stacked_forward(phi, lam, net, rows, arctan, cz, signs, kept, batch)
    stats = np.empty((members, 3))
    dq = np.empty((kept, count))
    q_s, q_next_x, q_next_y = np.empty((batch, count)), np.empty((batch, count)), np.empty((batch, count))
    for m in range(members):
        x, y = member_net[m], (1 - x_slot[m]) * members + m
        for b in range(batch):
            for a in range(count):
                q_s[b, a] = expectations[m * batch + b, a] * nu[x, a]
                q_next_y[b, a] = expectations[first_y + m * batch + b, a] * nu[y, a]
                if double_q[m]:
                    q_next_x[b, a] = expectations[next_x_row[m] + b, a] * nu[x, a]
                else:  # argmax of the target network's own values: its max
                    q_next_x[b, a] = q_next_y[b, a]
        td, gap, mean_q, dq_m = double_q_loss(q_s, q_next_x, q_next_y, actions[m], rewards[m], terminated[m],
                                              gamma[m], alpha[m], delta[m])
        stats[m, 0], stats[m, 1], stats[m, 2] = td, gap, mean_q
        for b in range(batch):
            for a in range(count):
                dq[m * batch + b, a] = dq_m[b, a]
    d_exp = np.empty((kept, count))
    d_nu = np.zeros((members, count))
    for r in range(kept):
        m = r // batch
        for a in range(count):
            d_exp[r, a] = dq[r, a] * nu[member_net[m], a]
            d_nu[m, a] += dq[r, a] * expectations[r, a]
    d_phi, d_enc = stacked_backward(phi, member_net, gates, states, cz, signs, d_exp)
    d_lam = stacked_input_gradients(d_enc, lam, member_net, rows[:kept], arctan)[0]
    return stats, d_phi, d_lam, d_nu


@nb.njit(**_JIT)
def serve(units, lam, readout, obs, cz, arctan):
    """Mean Q-values ``(A,)`` of one observation over the members ``m`` (rotations
    ``units[m]`` ``(L+1, n, 2, 2)``, scalings ``lam[m]``); ``readout[m]`` ``(N, A)`` holds the
    observable signs times ``nu[m] / M``.
    """
    members, stages, n = units.shape[0], units.shape[1], units.shape[2]
    dim, count = 1 << n, readout.shape[2]
    out = np.zeros(count)
    state = np.empty(dim, dtype=np.complex128)
    for m in range(members):
        state.fill(1.0)
        for q in range(n):
            shift = n - 1 - q
            for j in range(dim):
                state[j] *= units[m, 0, q, (j >> shift) & 1, 0]
        for s in range(1, stages):
            for j in range(dim):
                if cz[j] < 0:
                    state[j] = -state[j]
            for q in range(n):
                t = lam[m, s - 1, q] * obs[q]
                if arctan:
                    t = math.atan(t)
                c, mis = math.cos(t / 2), complex(0.0, -math.sin(t / 2))
                u = units[m, s, q]
                m00, m01 = u[0, 0] * c + u[0, 1] * mis, u[0, 0] * mis + u[0, 1] * c
                m10, m11 = u[1, 0] * c + u[1, 1] * mis, u[1, 0] * mis + u[1, 1] * c
                stride = 1 << (n - 1 - q)
                for block in range(0, dim, 2 * stride):
                    for j in range(block, block + stride):
                        x, y = state[j], state[j + stride]
                        state[j] = m00 * x + m01 * y
                        state[j + stride] = m10 * x + m11 * y
        for j in range(dim):
            p = state[j].real * state[j].real + state[j].imag * state[j].imag
            for a in range(count):
                out[a] += p * readout[m, j, a]
    return out
