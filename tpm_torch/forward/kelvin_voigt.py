"""The Kelvin-Voigt time route: closed-form modal responses on time blocks, with analytic gradients."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

#: batches up to this size form m and its gradient in one broadcast expression (fewest operations)
_SMALL_BATCH = 4


_TINY_ROOT = {dt: math.sqrt(torch.finfo(dt).tiny) for dt in (torch.float32, torch.float64)}


class _Damping(NamedTuple):
    """A mode's damping, every regime finite: rate a = wn^2 tau / 2, b = wn^2 - a^2, ``under`` where b > 0,
    q = sqrt(b) there (1 elsewhere), s = sqrt(-b) where overdamped (1 elsewhere), ``s_pos`` where s > 0,
    ``s_safe`` (s, 1 where s = 0) and the slow overdamped rate lam_s = wn^2 / (a + s)."""

    a: Tensor
    b: Tensor
    under: Tensor
    q: Tensor
    s: Tensor
    s_pos: Tensor
    s_safe: Tensor
    lam_s: Tensor


def _damping(wn2: Tensor, tau: Tensor) -> _Damping:
    a = 0.5 * wn2 * tau
    b = wn2 - a * a  # > 0 underdamped, < 0 overdamped
    under = b > 0
    one = torch.ones_like(b)
    q = torch.sqrt(torch.where(under, b, one))
    s = torch.sqrt(torch.where(under, one, -b))
    s_pos = s > 0
    s_safe = torch.where(s_pos, s, one)
    lam_s = wn2 / (a + s)  # slow overdamped rate, cancellation-free form of a - s
    return _Damping(a, b, under, q, s, s_pos, s_safe, lam_s)


def kv_impulse_response(kappa: Tensor, c2: Tensor, tau: Tensor, times: Tensor) -> Tensor:
    """Impulse response g(kappa, t) of u'' + c^2 kappa^2 tau u' + c^2 kappa^2 u = delta(t).

    Parameters
    ----------
    kappa : Tensor [nk]
        Wavenumber magnitudes, rad/m.
    c2 : Tensor [B]
        Squared shear wave speed G0 / rho, m^2/s^2.
    tau : Tensor [B]
        Kelvin-Voigt relaxation time, s (>= 0).
    times : Tensor [nte]
        Times >= 0, s.

    Returns
    -------
    Tensor [B, nte, nk]
        g, s (finite for every damping regime, including tau = 0 and critical damping).
    """
    k2 = kappa * kappa  # [nk]
    wn2 = c2[:, None] * k2[None, :]  # [B, nk]
    a, b, under, q, s, s_pos, s_safe, lam_s = _damping(wn2, tau[:, None])
    rate = torch.where(under, a, lam_s)
    t = times[None, :, None]
    # exponents below -40 are clamped: the factor is then < 5e-18 (negligible) instead of a
    # subnormal float, whose arithmetic is orders of magnitude slower on CPUs
    decay = torch.exp(torch.clamp(-rate[:, None, :] * t, min=-40.0))
    osc_under = torch.sin(q[:, None, :] * t) / q[:, None, :]
    osc_over = torch.where(
        s_pos[:, None, :],
        -torch.expm1(-2.0 * s_safe[:, None, :] * t) / (2.0 * s_safe[:, None, :]),
        t,
    )
    regular = decay * torch.where(under[:, None, :], osc_under, osc_over)
    # near critical damping (|b| t^2 < 1) the power series e^{-a t} t sum_n (-b t^2)^n / (2n + 1)!:
    # the same values, and a derivative in b that does not cancel (sqrt(b) -> 0 in the forms above)
    bt2 = b[:, None, :] * (t * t)
    series = torch.exp(torch.clamp(-a[:, None, :] * t, min=-40.0)) * t * _power_series(-bt2, _SINC_COEFS)
    return torch.where(bt2.abs() < _SERIES_LIMIT, series, regular)


def damped_pair(kappa: Tensor, c2: Tensor, tau: Tensor, times: Tensor) -> tuple[Tensor, Tensor]:
    """The two fundamental solutions of u'' + 2 a u' + wn^2 u = 0 on ``times`` (>= 0), per mode.

    With wn^2 = c^2 kappa^2, a = wn^2 tau / 2 and b = wn^2 - a^2, returns
    C(t) = e^{-a t} cos(q t) and S(t) = e^{-a t} sin(q t) / q (q = sqrt(b); cosh and sinh with
    s = sqrt(-b) when overdamped; 1 and t at critical damping), so that S is the impulse response g
    and, for any t1, t2 >= 0, S(t1 + t2) = S(t1) C(t2) + C(t1) S(t2) in every damping regime. The
    overdamped forms use lambda_s = wn^2 / (a + s) and expm1, so no value overflows or cancels.

    Parameters
    ----------
    kappa : Tensor [nk]
    c2, tau : Tensor [B]
    times : Tensor [nT]

    Returns
    -------
    (C, S) : Tensor [B, nT, nk] each (S in s)
    """
    k2 = kappa * kappa
    wn2 = c2[:, None, None] * k2[None, None, :]  # [B, 1, nk]
    a, b, under, q, s, s_pos, s_safe, lam_s = _damping(wn2, tau[:, None, None])
    t = times[None, :, None]
    # exponents below -40 are clamped: the factor is then < 5e-18 (negligible) instead of a
    # subnormal float, whose arithmetic is orders of magnitude slower on CPUs
    decay = torch.exp(torch.clamp(-torch.where(under, a, lam_s) * t, min=-40.0))
    qt = q * t
    e2 = torch.exp(torch.clamp(-2.0 * s * t, min=-40.0))
    sinh_part = torch.where(s_pos, -torch.expm1(-2.0 * s_safe * t) / (2.0 * s_safe), t)
    c_part = torch.where(under, torch.cos(qt), 0.5 * (1.0 + e2))
    s_part = torch.where(under, torch.sin(qt) / q, sinh_part)
    return decay * c_part, decay * s_part


@dataclass(frozen=True)
class TimeBlocks:
    """How the acquisition times split into blocks for the factorised modal response.

    Samples at t <= 0 are zero; the others fall in a *push-on* range (0 < t <= T: only g(t)) and a
    *push-off* range (t > T: g(t) - g(t - T)). Each range is cut into ``counts[r]`` blocks of
    ``length`` consecutive samples from ``range_starts[r]`` (the last one of a range shorter:
    ``sizes`` holds the samples of every block); within a block t = start + beta dt. The blocks,
    flattened, form the *block axis*: the ``n_rows`` = nt - n_zero samples at t > 0, in order.
    ``full_rows`` [n_rows] indexes them among the sum(counts) * length rows of the full blocks.
    """

    length: int
    range_starts: tuple[float, ...]
    counts: tuple[int, ...]
    off: tuple[bool, ...]
    sizes: tuple[int, ...]
    full_rows: np.ndarray
    n_zero: int
    dt: float
    push_duration: float

    @property
    def n_rows(self) -> int:
        return sum(self.sizes)


@lru_cache(maxsize=64)
def time_blocks(t0: float, dt: float, nt: int, push_duration: float) -> TimeBlocks:
    """The :class:`TimeBlocks` of a uniform time grid (block length about sqrt(nt))."""
    t = t0 + dt * np.arange(nt)
    tol = 1e-9 * dt
    n_zero = int(np.sum(t <= tol))
    n_on_end = int(np.sum(t <= push_duration + tol))
    length = max(2, int(math.ceil(math.sqrt(nt))))
    starts, counts, off, sizes, rows = [], [], [], [], []
    for lo, hi, is_off in ((n_zero, n_on_end, False), (n_on_end, nt, True)):
        if hi <= lo:
            continue
        first = sum(counts) * length
        starts.append(float(t[lo]))
        counts.append(int(math.ceil((hi - lo) / length)))
        off.append(is_off)
        sizes.extend(min(length, hi - lo - i * length) for i in range(counts[-1]))
        rows.extend(first + np.arange(hi - lo))
    rows = np.asarray(rows, np.int64)
    return TimeBlocks(length, tuple(starts), tuple(counts), tuple(off), tuple(sizes), rows, n_zero, dt, push_duration)


def _series(c0: Tensor, s0: Tensor, ch: Tensor, sh: Tensor, b: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """(C, S) at t0, t0 + h, ..., t0 + (n - 1) h: two [n, B, nk] tensors, from (C, S)(t0) and
    (C, S)(h) [B, nk] by the addition formula of :func:`damped_pair`,
    C(t + h) = C(t) C(h) - b S(t) S(h) and S(t + h) = S(t) C(h) + C(t) S(h).

    The known points are advanced by the span known so far (doubling), so n points take log2(n)
    batched steps, written into preallocated outputs. Not differentiable by autograd (see
    :func:`kv_modal_factors` for the gradient).
    """
    cs = c0.new_empty(n, *c0.shape)
    ss = c0.new_empty(n, *c0.shape)
    cs[0], ss[0] = c0, s0
    known = 1
    while known < n:
        take = min(known, n - known)
        c, s_ = cs[:take], ss[:take]
        bsh = b * sh
        _flush_(torch.mul(c, ch, out=cs[known : known + take]).addcmul_(s_, bsh, value=-1.0))
        _flush_(torch.mul(s_, ch, out=ss[known : known + take]).addcmul_(c, sh))
        known += take
        if known < n:  # (C, S) of twice the span
            ch, sh = _flush_(ch * ch - bsh * sh), _flush_(2.0 * ch * sh)
    return cs, ss


def _flush_(t: Tensor) -> Tensor:
    """Zero, in place, the values of ``t`` below sqrt(tiny) of its dtype (1.1e-19 in float32).

    Strongly damped modes decay geometrically along the addition-formula series; without this
    they pass through subnormal numbers, whose arithmetic is orders of magnitude slower on CPUs
    (a spring-pot's Kelvin-Voigt reference ran 7-12x slower in its matrix products), and the
    product of two flushed values is never subnormal. C reaches 1 and S about 1e-4 s, so the
    values flushed are far below float32 rounding of the response.
    """
    # hardshrink written into its input: one pass, no temporaries (abs, compare and masked_fill
    # took 10x longer)
    return torch.ops.aten.hardshrink.out(t, _TINY_ROOT[t.dtype], out=t)


def _needs_grad(*tensors: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def kv_modal_factors(
    kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Factors of the Kelvin-Voigt modal velocity on the block time axis.

    m(kappa, start_a + beta dt) = U[a] C(beta dt) + W[a] S(beta dt), with U, W the values of
    g(t) - g(t - T) H(t - T) and of its C-companion at the block starts. The transcendental
    functions are evaluated at five times (dt, the block step, the range starts and those minus T);
    every other value follows from the addition formula, whose step matrix has eigenvalues
    e^{-lambda h} <= 1 in every damping regime (no growth of rounding errors).

    Differentiable in c2 and tau: every factor is C or S of :func:`damped_pair` at a known time, and
    their derivatives follow from the values themselves (:func:`_pair_sensitivities`), so the
    backward pass is a few elementwise passes instead of the adjoint of each recurrence step.

    Returns
    -------
    (U, W, C_in, S_in) : Tensors [NA, B, nk], [NA, B, nk], [L, B, nk], [L, B, nk] (time outermost)
    """
    if torch.is_grad_enabled() and kappa.requires_grad:
        raise ValueError("kv_modal_factors: gradients with respect to kappa are not implemented (c2 and tau only)")
    if _needs_grad(c2, tau):
        return _KVModalFactors.apply(kappa, c2, tau, blocks)
    with torch.no_grad():
        c_in, s_in, cb, sb = _kv_factor_series(kappa, c2, tau, blocks)
        return (*_block_starts(cb, sb, blocks), c_in, s_in)


def _series_starts(blocks: TimeBlocks) -> tuple[list[float], list[int]]:
    """The distinct start times of the block series and, for each range start (and for a push-off
    range, start - T, next), the index of its series among them.

    Starts within 1e-9 dt of each other share one series: when the push lasts a whole number of
    samples, the push-off range's start - T often equals the push-on range's start."""
    distinct, index = [], []
    for start, is_off in zip(blocks.range_starts, blocks.off):
        for time in (start, start - blocks.push_duration) if is_off else (start,):
            hit = next((i for i, d in enumerate(distinct) if abs(d - time) <= 1e-9 * blocks.dt), None)
            if hit is None:
                distinct.append(time)
                hit = len(distinct) - 1
            index.append(hit)
    return distinct, index


def _factor_times(blocks: TimeBlocks) -> list[float]:
    """dt, the block step L dt, then the distinct block series starts (:func:`_series_starts`)."""
    return [blocks.dt, blocks.length * blocks.dt, *_series_starts(blocks)[0]]


def _kv_factor_series(kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks) -> tuple[Tensor, ...]:
    """(C_in, S_in) [L, B, nk] at beta dt and the block series (C, S) [n, R, B, nk] at
    times[2 + r] + n L dt of :func:`_factor_times` (no autograd)."""
    times = _factor_times(blocks)
    cd, sd = damped_pair(kappa, c2, tau, torch.tensor(times, dtype=kappa.dtype, device=kappa.device))
    cd, sd = cd.transpose(0, 1).contiguous(), sd.transpose(0, 1).contiguous()  # [times, B, nk]
    wn2 = c2[:, None] * (kappa * kappa)[None, :]
    half = 0.5 * wn2 * tau[:, None]
    bq = wn2 - half * half  # [B, nk]
    c_in, s_in = _series(torch.ones_like(bq), torch.zeros_like(bq), cd[0], sd[0], bq, blocks.length)
    # every block series shares the step L dt: one call advances all of them together
    cb, sb = _series(cd[2:], sd[2:], cd[1], sd[1], bq, max(blocks.counts))
    return c_in, s_in, cb, sb


def _block_terms(blocks: TimeBlocks) -> list[tuple[int, int, int, float]]:
    """How U and W are made of the block series: (first block, block count, series, sign) per term.

    Each range's blocks take the values of its own series; a push-off range also subtracts those
    of the series a push duration earlier (series as indexed by :func:`_series_starts`)."""
    series = _series_starts(blocks)[1]
    terms, j, row = [], 0, 0
    for count, is_off in zip(blocks.counts, blocks.off):
        terms.append((row, count, series[j], 1.0))
        if is_off:
            terms.append((row, count, series[j + 1], -1.0))
        j += 2 if is_off else 1
        row += count
    return terms


def _block_starts(cb: Tensor, sb: Tensor, blocks: TimeBlocks) -> tuple[Tensor, Tensor]:
    """U and W [NA, B, nk] from the block series: S and C at the block starts, minus their values a
    push duration earlier in the push-off range (:func:`_block_terms`)."""
    n_blocks = sum(blocks.counts)
    u = cb.new_zeros(n_blocks, *cb.shape[2:])
    w = cb.new_zeros(n_blocks, *cb.shape[2:])
    for row, count, j, sign in _block_terms(blocks):
        u[row : row + count].add_(sb[:count, j], alpha=sign)
        w[row : row + count].add_(cb[:count, j], alpha=sign)
    return u, w


#: |b| t^2 below this: S and dS/db from their power series (the closed forms cancel near b t^2 = 0)
_SERIES_LIMIT = 1.0


#: 1 / (2n + 1)! for n = 0..10: S = e^{-a t} t sum_n z^n / (2n + 1)!, z = -b t^2
_SINC_COEFS = tuple(1.0 / math.factorial(2 * n + 1) for n in range(11))


#: n / (2n + 1)! for n = 1..9: dS/db = -e^{-a t} t^3 sum_n n z^(n-1) / (2n + 1)!, z = -b t^2
_DSDB_COEFS = tuple(n / math.factorial(2 * n + 1) for n in range(1, 10))


def _power_series(z: Tensor, coefs: tuple[float, ...]) -> Tensor:
    """sum_n coefs[n] z^n (Horner)."""
    out = torch.full_like(z, coefs[-1])
    for coef in coefs[-2::-1]:
        out = out * z + coef
    return out


#: below this many elements (B nk times) the parts of :func:`_pair_sensitivities` are concatenated
_MERGE_PARTS = 2**16


def _pair_sensitivities(parts: list[tuple[Tensor, ...]], a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """sum over every part and time of gc dC/d(a, b) + gs dS/d(a, b): two [B, nk] tensors.

    C = e^{-a t} cos(q t) and S = e^{-a t} sin(q t) / q with q^2 = b (continued analytically into
    the overdamped regime) give dC/da = -t C, dS/da = -t S, dC/db = -t S / 2 and
    dS/db = (t C - S) / (2 b), the last from its power series where |b| t^2 < 1 (the closed form
    cancels there). Each part is (C, S, t, gc, gs, sign): values and their gradients [T, B, nk] at
    the times t [T], and the sign the part enters with; ``a`` and ``b`` are [B, nk].
    """
    if b.numel() * sum(p[2].numel() for p in parts) <= _MERGE_PARTS:
        # a small batch: one part along a concatenated time axis takes fewer operations
        parts = [
            (
                *(torch.cat([p[i] for p in parts]) for i in range(3)),
                *(torch.cat([p[i] if p[5] == 1.0 else p[i] * p[5] for p in parts]) for i in (3, 4)),
                1.0,
            )
        ]
    sum_a = torch.zeros_like(b)  # sum t (gc C + gs S)
    sum_cs = torch.zeros_like(b)  # sum t gc S
    sum_far = torch.zeros_like(b)  # sum over |b| t^2 >= 1 of gs (t C - S)
    near_part = torch.zeros_like(b)  # sum over |b| t^2 < 1 of gs dS/db
    # |b| t^2 < _SERIES_LIMIT <=> t < sqrt(_SERIES_LIMIT / |b|) (t >= 0; every time is near where b = 0)
    limit = torch.rsqrt(b.abs() / _SERIES_LIMIT)
    for c, s, t, gc, gs, sign in parts:
        # each part on its own (no concatenated copies); the times enter as the weights of a
        # matrix product over the time axis
        tw = (t * sign)[None, :]
        flat = (c.shape[0], -1)
        sum_a.view(1, -1).addmm_(tw, torch.addcmul(gc * c, gs, s).reshape(flat))
        sum_cs.view(1, -1).addmm_(tw, (gc * s).reshape(flat))
        near = t[:, None, None] < limit
        far_term = torch.addcmul(-s, c, t[:, None, None]).mul_(gs).masked_fill_(near, 0.0)
        sum_far.add_(far_term.sum(0), alpha=sign)
        if bool(near.any()):
            it, ib, ik = near.nonzero(as_tuple=True)
            t_n, a_n, b_n = t[it], a[ib, ik], b[ib, ik]
            poly = _power_series(-b_n * t_n * t_n, _DSDB_COEFS)
            dsdb = -torch.exp(torch.clamp(-a_n * t_n, min=-40.0)) * t_n**3 * poly
            near_part.index_put_((ib, ik), sign * gs[it, ib, ik] * dsdb, accumulate=True)
    # where b = 0 every time is near and sum_far is exactly 0
    gb = sum_far / (2.0 * torch.where(b == 0, torch.ones_like(b), b)) + near_part - 0.5 * sum_cs
    return -sum_a, gb


class _KVModalFactors(torch.autograd.Function):
    """:func:`kv_modal_factors` with its derivatives in c2 and tau from the factor values."""

    @staticmethod
    def forward(ctx, kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks):
        c_in, s_in, cb, sb = _kv_factor_series(kappa, c2, tau, blocks)
        ctx.blocks = blocks
        ctx.save_for_backward(kappa, c2, tau, c_in, s_in, cb, sb)
        return (*_block_starts(cb, sb, blocks), c_in, s_in)

    @staticmethod
    @once_differentiable  # second derivatives would need the graph of the values: refuse them
    def backward(ctx, g_u: Tensor, g_w: Tensor, g_cin: Tensor, g_sin: Tensor):
        kappa, c2, tau, c_in, s_in, cb, sb = ctx.saved_tensors
        blocks = ctx.blocks
        k2 = (kappa * kappa)[None, :]
        wn2 = c2[:, None] * k2
        a = 0.5 * wn2 * tau[:, None]
        b = wn2 - a * a
        dt, ln = blocks.dt, blocks.length
        t_in = torch.arange(ln, dtype=c2.dtype, device=c2.device) * dt
        parts = [(c_in, s_in, t_in, g_cin, g_sin, 1.0)]
        # U and W: S and C of the block series at the block starts, minus their values a push
        # duration earlier in the push-off range (series j + 1)
        starts = _factor_times(blocks)[2:]
        steps = torch.arange(cb.shape[0], dtype=c2.dtype, device=c2.device) * (ln * dt)
        for row, count, j, sign in _block_terms(blocks):
            g_s, g_c = g_u[row : row + count], g_w[row : row + count]
            parts.append((cb[:count, j], sb[:count, j], steps[:count] + starts[j], g_c, g_s, sign))
        ga, gb = _pair_sensitivities(parts, a, b)
        # a = wn2 tau / 2, b = wn2 - a^2, wn2 = c2 kappa^2
        grad_c2 = (ga * (0.5 * k2 * tau[:, None]) + gb * (k2 * (1.0 - a * tau[:, None]))).sum(-1)
        grad_tau = (ga * (0.5 * wn2) - gb * (a * wn2)).sum(-1)
        return None, grad_c2, grad_tau, None


def kv_modal_blocks(u: Tensor, w: Tensor, c_in: Tensor, s_in: Tensor, blocks: TimeBlocks) -> Tensor:
    """m on the block axis [B, n_rows, nk] (one contiguous matrix per sample, rows = the samples at
    t > 0), from the factors of :func:`kv_modal_factors`."""
    na, b, nk = u.shape
    ln = c_in.shape[0]
    u, w = u.transpose(0, 1), w.transpose(0, 1)  # [B, NA, nk]
    c_in, s_in = c_in.transpose(0, 1).contiguous(), s_in.transpose(0, 1).contiguous()  # [B, L, nk]
    if b <= _SMALL_BATCH or _needs_grad(u, w, c_in, s_in):
        # one broadcast expression: fewest operations (small batches, autograd); the rows past the
        # end of a range's last block are dropped
        m = torch.addcmul(u[:, :, None] * c_in[:, None], w[:, :, None], s_in[:, None]).reshape(b, na * ln, nk)
        if blocks.n_rows < na * ln:
            m = m.index_select(1, torch.as_tensor(blocks.full_rows, device=m.device))
        return m
    m = u.new_empty(b, blocks.n_rows, nk)
    # one block at a time: each operation broadcasts a single row of factors (a fast path)
    row = 0
    for a, size in enumerate(blocks.sizes):
        torch.mul(c_in[:, :size], u[:, a : a + 1], out=m[:, row : row + size])
        m[:, row : row + size].addcmul_(s_in[:, :size], w[:, a : a + 1])
        row += size
    return m


def _to_sample_times(y: Tensor, blocks: TimeBlocks) -> Tensor:
    """[B, n_rows, ...] on the block axis -> [B, nt, ...] on the samples (zeros for t <= 0)."""
    if blocks.n_zero:
        y = torch.cat([y.new_zeros(y.shape[0], blocks.n_zero, *y.shape[2:]), y], 1)
    return y


def kv_modal_velocity(kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks) -> Tensor:
    """Modal velocity m(kappa, t_n) = g(t_n) - g(t_n - T) H(t_n - T) [B, nt, nk] (Kelvin-Voigt)."""
    return _to_sample_times(kv_modal_blocks(*kv_modal_factors(kappa, c2, tau, blocks), blocks), blocks)
