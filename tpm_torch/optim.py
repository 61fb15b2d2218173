"""Batched L-BFGS with a strong Wolfe line search, one independent problem per batch row.

Each row keeps its own curvature pairs, step length and stopping state, so hundreds of small fits
run in one set of batched objective evaluations without influencing each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["BatchedLBFGSResult", "batched_lbfgs", "STATUS"]

Closure = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


@dataclass
class BatchedLBFGSResult:
    """Per-row outcome (shapes [B] or [B, P])."""

    x: Tensor
    fun: Tensor
    grad: Tensor
    nit: Tensor
    nfev: Tensor
    status: Tensor  # see STATUS
    messages: list[str]

    @property
    def converged(self) -> Tensor:
        """[B] bool: the row stopped on a convergence test (status 0 or 1)."""
        return (self.status == 0) | (self.status == 1)


#: Stopping reasons. Only 0 and 1 are convergence tests; 5 happens both at a kink minimum of a
#: piecewise-smooth objective and at a non-stationary point (e.g. a wrong gradient), so a caller
#: that needs a verified minimum must check the end point itself (``tpm_torch.fit`` does).
STATUS = {
    0: "converged: gradient norm below gtol",
    1: "converged: relative objective change below ftol, with short steps and a small gradient",
    2: "stopped: maximum number of iterations reached",
    4: "failed: objective or gradient is not finite",
    5: "stopped: the line search found no lower objective along the search direction",
}


def _two_loop(g: Tensor, s_hist: Tensor, y_hist: Tensor, count: Tensor, h0: Tensor | None = None) -> Tensor:
    """L-BFGS direction -H g for each row; histories [B, m, P], newest last; count [B].

    The initial inverse Hessian is ``h0`` [B, P, P] when given, else the usual scaled identity.
    """
    b, m, _ = s_hist.shape
    q = g.clone()
    ys = (y_hist * s_hist).sum(-1)  # [B, m]
    valid = (torch.arange(m, device=g.device)[None, :] >= (m - count)[:, None]) & (ys > 0)
    rho = torch.where(valid, 1.0 / torch.where(valid, ys, torch.ones_like(ys)), torch.zeros_like(ys))
    alpha = torch.zeros(b, m, dtype=g.dtype, device=g.device)
    for i in range(m - 1, -1, -1):
        a = rho[:, i] * (s_hist[:, i] * q).sum(-1)
        alpha[:, i] = a
        q = q - a[:, None] * y_hist[:, i]
    yy = (y_hist[:, -1] * y_hist[:, -1]).sum(-1)
    gamma = torch.where(
        valid[:, -1],
        ys[:, -1] / torch.where(valid[:, -1], yy, torch.ones_like(yy)),
        torch.ones_like(yy),
    )
    r = gamma[:, None] * q if h0 is None else (h0 @ q[:, :, None])[:, :, 0]
    for i in range(m):
        beta = rho[:, i] * (y_hist[:, i] * r).sum(-1)
        r = r + s_hist[:, i] * (alpha[:, i] - beta)[:, None]
    return -r


def batched_lbfgs(
    closure: Closure,
    x0: Tensor,
    max_iter: int = 100,
    history: int = 10,
    gtol: float = 1e-7,
    ftol: float = 1e-10,
    c1: float = 1e-4,
    c2: float = 0.9,
    max_ls: int = 20,
    max_step: float = 2.0,
    value: Callable[[Tensor, Tensor], Tensor] | None = None,
    line_search: str = "armijo",
    xtol: float = 1e-10,
    h0: Tensor | None = None,
    xtol_abs: float = 0.0,
    ftol_iters: int = 2,
) -> BatchedLBFGSResult:
    """Minimise B independent problems.

    Parameters
    ----------
    closure : callable
        ``closure(x, rows) -> (f, g)`` with x [n, P] the points of the rows ``rows`` [n] (long) and
        f [n], g [n, P] the objectives and gradients there.
    x0 : Tensor [B, P]
        Starting points.
    max_iter : int
        Iterations per row (status 2 when reached).
    history : int
        Curvature pairs kept per row.
    gtol : float
        Convergence when the largest gradient component is <= gtol (status 0).
    ftol : float
        Convergence when ``ftol_iters`` accepted steps in a row each change the objective by
        <= ftol relative, move x by <= sqrt(ftol) (1 + |x|) and end where the gradient is
        <= ftol^(1/3) (1 + |f|) (inf-norms; status 1).
    ftol_iters : int
        Consecutive small changes the ftol test needs (default 2: a single one also happens
        where the iteration crawls past a saddle or on an objective with a large offset).
    c1, c2 : float
        Sufficient-decrease (Armijo) constant; curvature constant of the strong Wolfe search.
    max_ls : int
        Objective evaluations per line search.
    max_step : float
        Largest step (inf-norm, in x units) of the first trial of each line search; the Armijo
        search extends an accepted trial that this cut short (doubling, up to the uncut step)
        while the objective keeps falling.
    value : callable, optional
        ``value(x, rows) -> f`` without the gradient, for the Armijo search's later trials (then
        the accepted point gets one gradient evaluation); without it every trial is a closure
        call and its gradient is kept.
    line_search : {"armijo", "wolfe"}
        ``"armijo"`` (default): the first trial with its gradient, then backtracking by safeguarded
        quadratic interpolation (on values only where ``value`` is given); suited to
        objectives with kinks, where curvature conditions often cannot be met. ``"wolfe"``: a
        strong Wolfe search (Nocedal & Wright, alg. 3.5/3.6), every trial with its gradient.
    h0 : Tensor [B, P, P], optional
        Initial inverse Hessian of each row (symmetric positive definite), e.g. the inverse of a
        Gauss-Newton matrix: the first step is then a Gauss-Newton step, and curvature pairs refine it.
    xtol, xtol_abs : float
        The Armijo search gives up (a failed search) once its trial step (inf-norm) is below
        ``xtol`` times its first trial step or below ``xtol_abs`` in x units, whichever is larger:
        at a kink of a piecewise-smooth objective, descent continues only in ever smaller steps
        that no longer move the point. The relative floor scales with the problem; an absolute
        one suits coordinates whose units say what step is negligible.

    Returns
    -------
    BatchedLBFGSResult
        ``status`` per row (:data:`STATUS`): a line search that fails is retried once from
        steepest descent with the memory cleared; a second failure ends the row with status 5, and
        a search whose every trial was non-finite ends it with status 4.
    """
    if line_search not in ("armijo", "wolfe"):
        raise ValueError(f"line_search must be 'armijo' or 'wolfe'; got {line_search!r}")
    if xtol < 0 or xtol_abs < 0:
        raise ValueError(f"xtol and xtol_abs must be >= 0; got {xtol}, {xtol_abs}")
    if ftol_iters < 1:
        raise ValueError(f"ftol_iters must be >= 1; got {ftol_iters}")
    x = x0.clone()
    bsz, p = x.shape
    dev, dt = x.device, x.dtype
    rows_all = torch.arange(bsz, device=dev)
    f, g = closure(x, rows_all)
    nfev = torch.ones(bsz, dtype=torch.long, device=dev)
    nit = torch.zeros(bsz, dtype=torch.long, device=dev)
    status = torch.full((bsz,), -1, dtype=torch.long, device=dev)
    bad = ~torch.isfinite(f) | ~torch.all(torch.isfinite(g), -1)
    status[bad] = 4
    status[(status < 0) & (g.abs().amax(-1) <= gtol)] = 0
    s_hist = torch.zeros(bsz, history, p, dtype=dt, device=dev)
    y_hist = torch.zeros_like(s_hist)
    count = torch.zeros(bsz, dtype=torch.long, device=dev)
    small = torch.zeros(bsz, dtype=torch.long, device=dev)

    for _ in range(max_iter):
        act = status < 0
        if not act.any():
            break
        idx = rows_all[act]
        d = _two_loop(g[idx], s_hist[idx], y_hist[idx], count[idx], None if h0 is None else h0[idx])
        gd = (g[idx] * d).sum(-1)
        # fall back to steepest descent where the direction is not a descent direction
        not_desc = ~(gd < 0)
        d[not_desc] = -g[idx][not_desc]
        gd = (g[idx] * d).sum(-1)
        # without curvature information the first step is scaled to at most 1 in x; with h0 it is a
        # Newton-like step already
        first = (count[idx] == 0) & (h0 is None)
        dn = d.abs().amax(-1)
        a0 = torch.where(first, torch.clamp(1.0 / dn, max=1.0), torch.ones_like(dn))
        a_max = a0
        a0 = torch.minimum(a0, max_step / dn.clamp_min(1e-300))
        if line_search == "armijo":
            step, f_new, g_new, ok, evals, all_nonfinite = _armijo(
                closure, value, idx, x[idx], f[idx], gd, d, a0, a_max, c1, max_ls, xtol, xtol_abs
            )
        else:
            step, f_new, g_new, ok, evals, all_nonfinite = _strong_wolfe(
                closure, idx, x[idx], f[idx], gd, d, a0, c1, c2, max_ls
            )
        nfev[idx] += evals
        nit[idx] += 1
        s = step[:, None] * d
        y = g_new - g[idx]
        decreased = f_new < f[idx]
        accept = ok | decreased
        xi = torch.where(accept[:, None], x[idx] + s, x[idx])
        fi = torch.where(accept, f_new, f[idx])
        gi = torch.where(accept[:, None], g_new, g[idx])
        rel = (f[idx] - fi).abs() / torch.clamp(torch.maximum(f[idx].abs(), fi.abs()), min=1e-300)
        # history update where the curvature condition holds
        upd = accept & ((s * y).sum(-1) > 1e-12 * (y * y).sum(-1).sqrt() * (s * s).sum(-1).sqrt())
        sh, yh = s_hist[idx], y_hist[idx]
        sh = torch.where(upd[:, None, None], torch.cat([sh[:, 1:], s[:, None]], 1), sh)
        yh = torch.where(upd[:, None, None], torch.cat([yh[:, 1:], y[:, None]], 1), yh)
        s_hist[idx], y_hist[idx] = sh, yh
        count[idx] = torch.where(upd, (count[idx] + 1).clamp(max=history), count[idx])
        x[idx], f[idx], g[idx] = xi, fi, gi
        # the relative change must stay below ftol over ftol_iters accepted steps in a row: one
        # small change also happens where the search crawls (near a saddle, or on an objective
        # with a large offset) and the next step moves on; the step and the gradient must be
        # small too: sqrt(ftol) (1 + |x|) and ftol^(1/3) (1 + |f|), inf-norms (Gill, Murray &
        # Wright's tests U2 and U3)
        short = s.abs().amax(-1) <= math.sqrt(ftol) * (1 + xi.abs().amax(-1))
        flat = gi.abs().amax(-1) <= ftol ** (1 / 3) * (1 + fi.abs())
        small[idx] = torch.where(accept & (rel <= ftol) & short & flat, small[idx] + 1, torch.zeros_like(small[idx]))
        st = torch.full_like(idx, -1)
        st = torch.where(small[idx] >= ftol_iters, torch.full_like(st, 1), st)
        st = torch.where(accept & (gi.abs().amax(-1) <= gtol), torch.full_like(st, 0), st)
        st = torch.where(~torch.isfinite(fi) | ~torch.all(torch.isfinite(gi), -1), torch.full_like(st, 4), st)
        # a failed search is retried once from steepest descent with the memory cleared
        failed = ~accept
        retry = failed & (count[idx] > 0)
        count[idx] = torch.where(retry, torch.zeros_like(count[idx]), count[idx])
        st = torch.where(failed & ~retry, torch.where(all_nonfinite, 4, 5), st)
        status[idx] = st
    status[status < 0] = 2
    msgs = [STATUS[int(s)] for s in status.tolist()]
    return BatchedLBFGSResult(x=x, fun=f, grad=g, nit=nit, nfev=nfev, status=status, messages=msgs)


def _armijo(closure, value, idx, x, f0, gd0, d, a0, a_max, c1, max_ls, xtol, xtol_abs):
    """Backtracking search for sufficient decrease, per row; a first trial cut by ``max_step``
    that is accepted is extended (doubling, up to the uncut step ``a_max``) while it keeps lowering f.

    With ``value=None`` every trial carries its gradient and the accepted point is not evaluated
    again; with a value-only function the accepted point gets one gradient evaluation.
    Returns (step, f, g, accepted, evaluations, every trial non-finite) for the rows ``idx``.
    """
    n = idx.shape[0]
    dev = x.device
    a = a0.clone()
    f1, g1 = closure(x + a[:, None] * d, idx)
    evals = torch.ones(n, dtype=torch.long, device=dev)
    finite = torch.isfinite(f1) & torch.all(torch.isfinite(g1), -1)
    n_finite = finite.long()
    ok = finite & (f1 <= f0 + c1 * a * gd0)
    best_a = torch.where(ok, a, torch.zeros_like(a))
    best_f = torch.where(ok, f1, f0)
    best_g = torch.where(ok[:, None], g1, torch.zeros_like(g1))
    fa = torch.where(finite, f1, torch.full_like(f1, math.inf))
    pending = ~ok
    need_grad = torch.zeros(n, dtype=torch.bool, device=dev)
    dn = d.abs().amax(-1)
    # the step floor: xtol of the first trial, and xtol_abs in x units
    floor = torch.maximum(xtol * a0 * dn, torch.full_like(a0, xtol_abs))

    def trial(li, a_try):
        xs = x[li] + a_try[:, None] * d[li]
        if value is None:
            ft, gt = closure(xs, idx[li])
            return ft, gt, torch.isfinite(ft) & torch.all(torch.isfinite(gt), -1)
        ft = value(xs, idx[li])
        return ft, None, torch.isfinite(ft)

    # extension of an accepted first trial that max_step cut short
    grow = ok & (a < a_max * (1 - 1e-12))
    for _ in range(max_ls - 1):
        if not grow.any():
            break
        li = torch.nonzero(grow).squeeze(-1)
        a_try = torch.minimum(2.0 * best_a[li], a_max[li])
        ft, gt, fin = trial(li, a_try)
        evals[li] += 1
        better = fin & (ft <= f0[li] + c1 * a_try * gd0[li]) & (ft < best_f[li])
        hit = li[better]
        best_a[hit], best_f[hit] = a_try[better], ft[better]
        if gt is None:
            need_grad[hit] = True
        else:
            best_g[hit] = gt[better]
        grow[li] = better & (a_try < a_max[li] * (1 - 1e-12))
    # backtracking
    for _ in range(max_ls - 1):
        if not pending.any():
            break
        li = torch.nonzero(pending).squeeze(-1)
        al, fl, f0l, gdl = a[li], fa[li], f0[li], gd0[li]
        # minimiser of the quadratic through f0, slope gd0 and f(a), kept within [0.1 a, 0.5 a]
        denom = 2.0 * (fl - f0l - gdl * al)
        quad = torch.where(torch.isfinite(denom) & (denom > 0), -gdl * al * al / denom.clamp_min(1e-300), 0.5 * al)
        a_new = torch.minimum(torch.maximum(quad, 0.1 * al), 0.5 * al)
        # steps below the floor would not move the point: the search has failed there
        too_small = a_new * dn[li] < floor[li]
        if bool(too_small.any()):
            pending[li[too_small]] = False
            keep = ~too_small
            li, a_new, f0l, gdl = li[keep], a_new[keep], f0l[keep], gdl[keep]
            if li.numel() == 0:
                break
        ft, gt, fin = trial(li, a_new)
        evals[li] += 1
        n_finite[li] += fin.long()
        acc = fin & (ft <= f0l + c1 * a_new * gdl)
        a[li] = a_new
        fa[li] = torch.where(fin, ft, torch.full_like(ft, math.inf))
        hit = li[acc]
        best_a[hit], best_f[hit] = a_new[acc], ft[acc]
        pending[hit] = False
        if gt is None:
            need_grad[hit] = True
        else:
            best_g[hit] = gt[acc]
    gi = torch.nonzero(need_grad).squeeze(-1)
    if gi.numel():
        fg, gg = closure(x[gi] + best_a[gi, None] * d[gi], idx[gi])
        evals[gi] += 1
        best_f[gi], best_g[gi] = fg, gg
    accepted = (best_a > 0) & torch.isfinite(best_f) & torch.all(torch.isfinite(best_g), -1)
    return best_a, best_f, best_g, accepted & (best_f <= f0), evals, (n_finite == 0)


def _cubic_min(a, fa, ga, b, fb, gb):
    """Minimiser of the cubic through (a, fa, ga), (b, fb, gb), safeguarded into the bracket."""
    d1 = ga + gb - 3 * (fa - fb) / (a - b)
    rad = d1 * d1 - ga * gb
    d2 = torch.sqrt(rad.clamp_min(0)) * torch.sign(b - a)
    t = b - (b - a) * (gb + d2 - d1) / (gb - ga + 2 * d2)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    mid = 0.5 * (a + b)
    good = (rad >= 0) & torch.isfinite(t) & (t > lo + 0.1 * (hi - lo)) & (t < hi - 0.1 * (hi - lo))
    return torch.where(good, t, mid)


def _strong_wolfe(closure, idx, x, f0, gd0, d, a0, c1, c2, max_ls):
    """Vectorised strong Wolfe search (Nocedal & Wright, alg. 3.5/3.6) for each row."""
    n = idx.shape[0]
    dev, dt = x.device, x.dtype
    zeros = torch.zeros(n, dtype=dt, device=dev)
    a_lo, f_lo, g_lo = zeros.clone(), f0.clone(), gd0.clone()
    a_hi, f_hi, g_hi = zeros.clone(), f0.clone(), gd0.clone()
    bracketed = torch.zeros(n, dtype=torch.bool, device=dev)
    done = torch.zeros(n, dtype=torch.bool, device=dev)
    a = a0.clone()
    best_a, best_f = zeros.clone(), f0.clone()
    best_g = torch.zeros_like(x)
    evals = torch.zeros(n, dtype=torch.long, device=dev)
    n_finite = torch.zeros(n, dtype=torch.long, device=dev)
    for _ in range(max_ls):
        live = ~done
        if not live.any():
            break
        li = torch.nonzero(live).squeeze(-1)
        fa, ga_full = closure(x[li] + a[li, None] * d[li], idx[li])
        evals[li] += 1
        ga = (ga_full * d[li]).sum(-1)
        finite = torch.isfinite(fa) & torch.isfinite(ga)
        n_finite[li] += finite.long()
        fa = torch.where(finite, fa, torch.full_like(fa, float("inf")))
        # track the best point seen (used if the search ends without Wolfe)
        better = fa < best_f[li]
        best_a[li] = torch.where(better, a[li], best_a[li])
        best_f[li] = torch.where(better, fa, best_f[li])
        best_g[li] = torch.where(better[:, None], ga_full, best_g[li])
        armijo_fail = (fa > f0[li] + c1 * a[li] * gd0[li]) | (bracketed[li] & (fa >= f_lo[li]))
        curv_ok = ga.abs() <= -c2 * gd0[li]
        accept = ~armijo_fail & curv_ok
        # update brackets
        al, fl, gl = a_lo[li], f_lo[li], g_lo[li]
        ah, fh, gh = a_hi[li], f_hi[li], g_hi[li]
        br = bracketed[li]
        # case 1: Armijo fails -> [lo, a]
        c1m = armijo_fail & ~accept
        ah = torch.where(c1m, a[li], ah)
        fh = torch.where(c1m, fa, fh)
        gh = torch.where(c1m, ga, gh)
        # case 2: sufficient decrease, curvature fails
        c2m = ~armijo_fail & ~accept
        flip = c2m & (ga * (ah - al) >= 0) & br
        ah = torch.where(flip, al, ah)
        fh = torch.where(flip, fl, fh)
        gh = torch.where(flip, gl, gh)
        # without a bracket, a positive slope at a lower value closes one at [a, lo]
        close = c2m & ~br & (ga >= 0)
        ah = torch.where(close, al, ah)
        fh = torch.where(close, fl, fh)
        gh = torch.where(close, gl, gh)
        al = torch.where(c2m, a[li], al)
        fl = torch.where(c2m, fa, fl)
        gl = torch.where(c2m, ga, gl)
        br_new = br | c1m | close
        a_lo[li], f_lo[li], g_lo[li] = al, fl, gl
        a_hi[li], f_hi[li], g_hi[li] = ah, fh, gh
        bracketed[li] = br_new
        # next trial
        extrap = ~br_new & ~accept
        nxt_ext = a[li] * 2.0
        nxt_zoom = _cubic_min(al, fl, gl, ah, fh, gh)
        nxt = torch.where(extrap, nxt_ext, nxt_zoom)
        tiny = br_new & ((ah - al).abs() < 1e-9 * torch.maximum(ah.abs(), al.abs()).clamp_min(1e-300))
        done_li = accept | tiny
        a[li] = torch.where(accept, a[li], nxt)
        done[li] = done_li
        best_a[li] = torch.where(accept, a[li], best_a[li])
        best_f[li] = torch.where(accept, fa, best_f[li])
        best_g[li] = torch.where(accept[:, None], ga_full, best_g[li])
    ok = done & torch.isfinite(best_f) & (best_a > 0)
    return best_a, best_f, best_g, ok & (best_f <= f0), evals, (n_finite == 0) & (evals > 0)
