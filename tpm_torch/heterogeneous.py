r"""A heterogeneous forward model for validating local maps: the 2D antiplane Kelvin-Voigt wave equation.

A line push along the depth axis z drives a displacement u_z(x, y, t) that obeys, in the plane
normal to the push,

.. math:: \rho u_{tt} = \nabla \cdot (G \nabla u + G \tau \nabla u_t + G_r \xi) + f(x, y, t),
   \qquad \xi_t = \nabla u_t - \beta \xi,

with G(x, y), tau(x, y), G_r(x, y) and beta(x, y) maps of the medium: a Kelvin-Voigt part
G* = G (1 + i omega tau) and, where G_r > 0, one relaxation mechanism G_r i omega / (beta + i omega)
(the memory variable xi, on the faces). Kelvin-Voigt is G_r = 0; a standard linear solid (Zener,
G0, Ginf, beta) is G = Ginf, tau = 0, G_r = G0 - Ginf (:meth:`Medium.zener`). f is the push of the
analytic models (a Gaussian of std ``push_sigma`` in x and y, unit peak force density, lasting
``push_duration``). For a uniform
medium this is the field of ``simulate(..., dims=2)``; the medium here may vary in x and y (a medium
that is uniform in z: layers parallel to the push, cylinders along it).

Discretisation (:func:`simulate_medium`):

* space: a staggered grid of step h, nodes at x = i h (the push axis on a node) and y = j h >= 0,
  fourth-order differences (9/8, -1/24); G and G tau on the faces as the harmonic mean of the
  medium across each face's cell (the flux-continuous average at an interface);
* y >= 0 only, with a mirror at y = 0 (the line y = 0 holds the tracking line): the medium is
  taken symmetric about the imaging plane;
* absorbing sponges (a damping -gamma v with a quadratic profile) on the two x sides and at the
  largest y, zero displacement beyond them;
* time: classical Runge-Kutta 4 on (u, v), a step that divides the acquisition's sample interval
  and is split where the push ends, so v is sampled at the acquisition's times exactly;
  the step obeys the stability bound of both the wave and the viscous term;
* output: v on y = 0 at the acquisition's x (4-point Lagrange interpolation between nodes).

Its cost is O(n_x n_y n_t): nodes times steps, with steps ~ 1 / h^2 once viscosity sets the
step (the usual case for soft tissue), so halving h costs 16x; the figures are in
``docs/benchmarks/maps.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from .acquisition import Acquisition, positive
from .iqsim import frames_displacement

__all__ = [
    "Region",
    "Medium",
    "SolverGrid",
    "default_step",
    "solver_grid",
    "simulate_medium",
    "displacement_field",
    "interface_coefficients",
]

_C1, _C2 = 9.0 / 8.0, -1.0 / 24.0  # fourth-order staggered first difference
_PAD = 3  # ghost nodes each side (the long stencil reaches 3 nodes from a node through 2 faces)
_RK4_REAL = 2.78  # RK4's stability limit on the negative real axis
_SUBSAMPLES = 8  # sub-samples across a face's cell for the harmonic mean


def _check_mechanism(tau: float, g_relax: float, beta: float) -> None:
    for name, val, unit, upper in (("tau", tau, "s", 0.1), ("G_relax", g_relax, "Pa", 1e7), ("beta", beta, "1/s", 1e7)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and 0 <= val <= upper):
            raise ValueError(f"{name} must be a finite number in 0-{upper:g} {unit}; got {val!r}")
    if g_relax > 0 and not beta > 0:
        raise ValueError(f"a relaxation mechanism (G_relax {g_relax:g} Pa) needs a rate beta > 0 1/s; got {beta!r}")


@dataclass(frozen=True)
class Region:
    """A part of the medium with its own parameters (SI units): Kelvin-Voigt, and optionally one
    relaxation mechanism.

    Parameters
    ----------
    shape : {"halfplane", "disc"}
        ``"halfplane"``: every point with x >= ``x0`` (m); ``"disc"``: a circle of radius ``radius``
        (m) centred at (``x0``, ``y0``) in the plane normal to the push (a cylinder along it).
    G0 : float
        Shear modulus, Pa.
    tau : float
        Viscous time G1 / G0, s (0 for none).
    G_relax, beta : float
        A relaxation mechanism G_relax i omega / (beta + i omega) added to G0 (1 + i omega tau):
        its strength (Pa, 0 for none) and rate (1/s).
    """

    shape: str
    G0: float
    tau: float
    x0: float
    y0: float = 0.0
    radius: float = 0.0
    G_relax: float = 0.0
    beta: float = 0.0

    def __post_init__(self) -> None:
        if self.shape not in ("halfplane", "disc"):
            raise ValueError(f"Region shape must be 'halfplane' or 'disc'; got {self.shape!r}")
        positive(self.G0, "G0", "Pa", lower=1.0, upper=1e7)
        _check_mechanism(self.tau, self.G_relax, self.beta)
        for name in ("x0", "y0"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and abs(val) <= 0.5):
                raise ValueError(f"Region {name} must be a finite position in m (|{name}| <= 0.5); got {val!r}")
        if self.shape == "disc":
            positive(self.radius, "radius", "m", upper=0.5)

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.shape == "halfplane":
            return x >= self.x0
        return (x - self.x0) ** 2 + (np.abs(y) - abs(self.y0)) ** 2 <= self.radius**2


@dataclass(frozen=True)
class Medium:
    """A medium that varies in the plane normal to a line push: Kelvin-Voigt (``G0`` Pa, ``tau`` s)
    plus, where ``G_relax`` > 0, a relaxation mechanism (``G_relax`` Pa, ``beta`` 1/s; see
    :class:`Region` and :meth:`zener`).

    The background holds wherever no region does; later regions win where
    regions overlap. Media are symmetric about the imaging plane y = 0 (a disc centred at y0 is
    mirrored to -y0).
    """

    G0: float
    tau: float
    regions: tuple[Region, ...] = ()
    density: float = 1000.0
    G_relax: float = 0.0
    beta: float = 0.0

    def __post_init__(self) -> None:
        positive(self.G0, "G0", "Pa", lower=1.0, upper=1e7)
        _check_mechanism(self.tau, self.G_relax, self.beta)
        positive(self.density, "density", "kg/m^3", lower=1.0, upper=1e5)
        object.__setattr__(self, "regions", tuple(self.regions))
        for r in self.regions:
            if not isinstance(r, Region):
                raise TypeError(f"regions must be Region objects; got {type(r).__name__}")

    # ------------------------------------------------------------------ common media
    @classmethod
    def uniform(cls, G0: float, tau: float, density: float = 1000.0) -> Medium:
        return cls(G0, tau, (), density)

    @classmethod
    def zener(cls, G0: float, Ginf: float, beta: float, density: float = 1000.0) -> Medium:
        """A uniform standard linear solid: G* = Ginf + (G0 - Ginf) i omega / (beta + i omega), the
        ``"zener"`` model of :mod:`tpm_torch.rheology` (G0 > Ginf, Pa; beta 1/s)."""
        if not G0 > Ginf:
            raise ValueError(f"a Zener solid needs G0 > Ginf (instantaneous above relaxed); got {G0!r}, {Ginf!r}")
        return cls(Ginf, 0.0, (), density, G0 - Ginf, beta)

    @classmethod
    def two_regions(
        cls, interface: float, near: tuple[float, float], far: tuple[float, float], density: float = 1000.0
    ) -> Medium:
        """(G0, tau) ``near`` for x < ``interface`` (m) and ``far`` beyond it: a flat interface
        parallel to the push."""
        return cls(near[0], near[1], (Region("halfplane", far[0], far[1], interface),), density)

    @classmethod
    def inclusion(
        cls,
        centre: float,
        radius: float,
        inside: tuple[float, float],
        background: tuple[float, float],
        density: float = 1000.0,
    ) -> Medium:
        """A cylindrical inclusion of ``radius`` (m) centred ``centre`` (m) from the push on the
        imaging plane, with (G0, tau) ``inside``, in a ``background`` (G0, tau)."""
        return cls(background[0], background[1], (Region("disc", inside[0], inside[1], centre, 0.0, radius),), density)

    # ------------------------------------------------------------------ sampling
    def sample(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G0, tau) at the points (x, y), m (arrays broadcast together)."""
        return self._sample(x, y, ("G0", "tau"))

    def sample_relaxation(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G_relax Pa, beta 1/s) at the points (x, y), m."""
        return self._sample(x, y, ("G_relax", "beta"))

    def _sample(self, x: np.ndarray, y: np.ndarray, names: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        out = [np.full(x.shape, float(getattr(self, n))) for n in names]
        for r in self.regions:
            m = r.inside(x, y)
            for a, n in zip(out, names):
                a[m] = getattr(r, n)
        return out[0], out[1]

    @property
    def relaxes(self) -> bool:
        """Whether any part of the medium has a relaxation mechanism."""
        return self.G_relax > 0 or any(r.G_relax > 0 for r in self.regions)

    @property
    def max_rate(self) -> float:
        """The largest relaxation rate beta of a mechanism, 1/s (0 without one)."""
        parts = [(self.G_relax, self.beta)] + [(r.G_relax, r.beta) for r in self.regions]
        return max([b for gr, b in parts if gr > 0], default=0.0)

    def profile(self, x: Sequence[float] | np.ndarray) -> dict[str, np.ndarray]:
        """The true G0 and tau along the imaging line y = 0 at ``x`` (m)."""
        g, tau = self.sample(np.asarray(x, dtype=float), np.zeros(len(x)))
        return {"G0": g, "tau": tau}

    @property
    def max_speed(self) -> float:
        """The fastest wave, m/s: that of the instantaneous modulus G0 + G_relax."""
        moduli = [self.G0 + self.G_relax] + [r.G0 + r.G_relax for r in self.regions]
        return math.sqrt(max(moduli) / self.density)

    @property
    def max_diffusivity(self) -> float:
        """max(G0 tau) / rho, m^2/s: the viscous term's diffusivity, which bounds the time step."""
        return max([self.G0 * self.tau] + [r.G0 * r.tau for r in self.regions]) / self.density


@dataclass(frozen=True)
class SolverGrid:
    """The solver's grid: node step ``h`` (m), node counts, the first node's x (m), the sponge
    width in nodes and the time step (s)."""

    h: float
    nx: int
    ny: int
    x_first: float
    sponge: int
    dt: float

    @property
    def nodes(self) -> int:
        return self.nx * self.ny


def default_step(acq: Acquisition, media: Sequence[Medium]) -> float:
    """The node step, m: a quarter of the shortest wavelength the media carry to the line (the
    slowest speed at the highest frequency that survives, min(1 / push_duration, 1 / (2 pi tau))),
    an eighth where a relaxation mechanism is present (it hardly damps what is above its rate, so
    more of the push's spectrum reaches the line), at most 0.25 mm, and a divisor of the line
    spacing where that is coarser (lines on nodes)."""
    c_min = min(math.sqrt(min([m.G0] + [r.G0 for r in m.regions]) / m.density) for m in media)
    tau_min = min(min([m.tau] + [r.tau for r in m.regions]) for m in media)
    f_hi = 1.0 / acq.push_duration
    if tau_min > 0:
        f_hi = min(f_hi, 1.0 / (2 * math.pi * tau_min))
    per_wavelength = 8 if any(m.relaxes for m in media) else 4
    h = min(0.25e-3, c_min / (per_wavelength * f_hi))
    if acq.dx >= h:
        h = acq.dx / math.ceil(acq.dx / h - 1e-9)
    return h


def solver_grid(
    acq: Acquisition,
    media: Sequence[Medium],
    h: float | None = None,
    sponge: float = 10e-3,
    margin: float | None = None,
    behind: float | None = None,
    lateral: float | None = None,
) -> SolverGrid:
    """The grid :func:`simulate_medium` uses: nodes from ``behind`` (m) on the far side of the push
    to ``margin`` past the last line, and up to ``lateral`` in y, each side then closed by a sponge
    of ``sponge`` (m). By default each side is far enough that nothing the fastest wave sends into a
    sponge returns to the line before the record ends (c_max t_max / 2 from the push, 2 mm more).
    The time step is the largest that keeps RK4 stable for the stiffest and most viscous point of
    the media (each sample interval is then cut into equal steps no longer than it)."""
    h = default_step(acq, media) if h is None else h
    positive(h, "h", "m", upper=5e-3)
    c = max(m.max_speed for m in media)
    # 2D fields keep a slowly decaying near-push tail that zero walls distort; 3/4 of the fastest
    # wave's reach keeps the line clear of both the sponges' echoes and that distortion
    reach = 0.75 * c * acq.t_max + 2e-3
    behind = max(reach, 6e-3) if behind is None else behind
    lateral = max(reach, 6e-3) if lateral is None else lateral
    margin = max(reach - 0.5 * acq.x_max, 4e-3) if margin is None else margin
    if acq.push_sigma < 0.5 * h:
        raise ValueError(
            f"h = {h * 1e3:.3g} mm does not resolve the push (push_sigma {acq.push_sigma * 1e3:.3g} mm); "
            "use h <= 2 push_sigma"
        )
    ns = int(math.ceil(sponge / h))
    lo = -int(math.ceil(behind / h)) - ns
    hi = int(math.ceil((acq.x_max + margin) / h)) + ns
    ny = int(math.ceil(lateral / h)) + ns + 1
    # the largest eigenvalue of the discrete -Laplacian: (2/h)^2 (c1 - c2)^2 per axis
    mu = 2 * (2 / h) ** 2 * (_C1 - _C2) ** 2
    nu = max(m.max_diffusivity for m in media)
    gamma = _sponge_strength(c, ns * h)
    beta = max(m.max_rate for m in media)
    dt_max = 0.8 * _RK4_REAL / (nu * mu + c * math.sqrt(mu) + gamma + beta)
    return SolverGrid(h, hi - lo + 1, ny, lo * h, ns, dt_max)


def _sponge_strength(c: float, width: float) -> float:
    """Peak damping rate of the sponge, 1/s: a wave that crosses it and back at ``c`` keeps 1e-4
    of its amplitude (the quadratic profile integrates to gamma width / 3 each way)."""
    return 3 * c * math.log(1e4) / width


def _face_values(medium: Medium, xs: np.ndarray, ys: np.ndarray, axis: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """G and G tau on the faces between nodes along ``axis`` (0: x, 1: y): the harmonic mean over
    the face's cell. ``xs``, ``ys`` are the node coordinates of the padded grid."""
    g, tau = medium.sample(*_face_cells(xs, ys, axis, h))
    return _harmonic(g), _harmonic(g * tau)


def _face_cells(xs: np.ndarray, ys: np.ndarray, axis: int, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) of :data:`_SUBSAMPLES` points across each face's cell along ``axis`` (the last axis)."""
    s = (np.arange(_SUBSAMPLES) + 0.5) / _SUBSAMPLES * h
    if axis == 0:
        return xs[:, None, None] + s[None, None, :], ys[None, :, None]
    return xs[:, None, None], ys[None, :, None] + s[None, None, :]


def _harmonic(a: np.ndarray) -> np.ndarray:
    """The harmonic mean over the last axis; 0 where any sub-sample is 0 (a face with no viscosity
    on part of its cell carries none)."""
    out = np.zeros(a.shape[:-1])
    pos = (a > 0).all(-1)
    out[pos] = 1.0 / np.mean(1.0 / a[pos], -1)
    return out


def _face_relaxation(
    medium: Medium, xs: np.ndarray, ys: np.ndarray, axis: int, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """G_relax and beta on the faces (the means over the face's cell, as :func:`_face_values`)."""
    gr, beta = medium.sample_relaxation(*_face_cells(xs, ys, axis, h))
    return gr.mean(-1), beta.mean(-1)


def _lagrange_weights(x_out: np.ndarray, x_first: float, h: float, n: int) -> np.ndarray:
    """[len(x_out), n] weights of 4-point Lagrange interpolation on nodes x_first + i h (exact on nodes)."""
    w = np.zeros((len(x_out), n))
    for r, x in enumerate(x_out):
        s = (x - x_first) / h
        i = int(round(s))
        if abs(s - i) < 1e-9:
            w[r, i] = 1.0
            continue
        base = int(math.floor(s)) - 1
        nodes = np.arange(base, base + 4)
        for a, ia in enumerate(nodes):
            w[r, ia] = np.prod([(s - ib) / (ia - ib) for b, ib in enumerate(nodes) if b != a])
    return w


def _pad(u: Tensor, plane: bool = False) -> Tensor:
    """Ghost nodes: a mirror at y = 0 (even in y), zero beyond the sponges; with ``plane`` a mirror
    at the last y node too (a field uniform in y: the 1D problem of a plane wave)."""
    p = _PAD
    top = u[..., -p - 1 : -1].flip(-1) if plane else torch.zeros_like(u[..., :p])
    u = torch.cat([u[..., 1 : p + 1].flip(-1), u, top], -1)
    return torch.nn.functional.pad(u, (0, 0, p, p))


def _diff(u: Tensor, dim: int) -> Tensor:
    """Fourth-order staggered difference along ``dim`` (times h): entry a is the face a + 1/2."""
    n = u.shape[dim]
    a = u.narrow(dim, 2, n - 3) - u.narrow(dim, 1, n - 3)
    b = u.narrow(dim, 3, n - 3) - u.narrow(dim, 0, n - 3)
    return _C1 * a + _C2 * b


def simulate_medium(
    media: Medium | Sequence[Medium],
    acquisition: Acquisition,
    *,
    h: float | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    grid: SolverGrid | None = None,
) -> Tensor:
    """Particle velocity v [B, nx, nt] on the acquisition's line for each medium (m/s for a unit
    peak push force density, N/m^3): the field :func:`tpm_torch.simulate` gives with ``dims=2``
    for a uniform medium, here for media that vary in the plane normal to the push.

    Parameters
    ----------
    media : Medium or list of Medium
        Simulated together (one batch; they share the grid and the time step).
    acquisition : Acquisition
        Lines (x > 0, m), sample times (s) and the push (``push_duration``, ``push_sigma``); the
        media's density must match ``acquisition.density``.
    h : float, optional
        Node step, m; default :func:`default_step` (``docs/benchmarks/maps.md`` has the grid
        convergence).
    dtype, device
        The solver's precision and device.
    grid : SolverGrid, optional
        An explicit grid (:func:`solver_grid`).
    """
    media = [media] if isinstance(media, Medium) else list(media)
    if not media or not all(isinstance(m, Medium) for m in media):
        raise TypeError("media must be a Medium or a non-empty list of Medium")
    if not isinstance(acquisition, Acquisition):
        raise TypeError(f"acquisition must be a tpm_torch.Acquisition; got {type(acquisition).__name__}")
    acq = acquisition
    for m in media:
        if abs(m.density - acq.density) > 1e-9 * acq.density:
            raise ValueError(f"medium density {m.density:g} kg/m^3 differs from the acquisition's {acq.density:g}")
    return _solve(media, acq, grid or solver_grid(acq, media, h=h), dtype, device)


def _solve(
    media: list[Medium], acq: Acquisition, g: SolverGrid, dtype: torch.dtype, device, plane: bool = False
) -> Tensor:
    """The time stepping of :func:`simulate_medium` on grid ``g``; ``plane`` drives a plane wave
    (a push uniform in y on a grid of ``g.ny`` >= 4 rows mirrored at both ends, no sponge in y)."""
    if plane and g.ny < _PAD + 1:
        raise ValueError(f"a plane-wave run needs at least {_PAD + 1} rows in y; got {g.ny}")
    hh, p = g.h, _PAD
    xs = g.x_first + hh * np.arange(-p, g.nx + p)
    ys = hh * np.arange(-p, g.ny + p)
    kw = {"dtype": dtype, "device": device}

    def on_faces(values) -> tuple[Tensor, ...]:
        """The two fields of ``values(medium, xs, ys, axis, h)`` on the x faces and the y faces,
        [B, nx + 3, ny] and [B, nx, ny + 3]: face a along an axis sits between padded nodes a and
        a + 1, and only those the divergence reads are kept."""
        cut = ((slice(1, 1 + g.nx + 3), slice(p, p + g.ny)), (slice(p, p + g.nx), slice(1, 1 + g.ny + 3)))
        out = []
        for axis in (0, 1):
            per_medium = [values(m, xs, ys, axis, hh) for m in media]
            rows, cols = cut[axis]
            out += [torch.tensor(np.stack([f[j] for f in per_medium])[:, rows, cols], **kw) for j in (0, 1)]
        return tuple(out)

    gx, ex, gy, ey = on_faces(_face_values)
    relax = any(m.relaxes for m in media)
    if relax:
        rx, bx, ry, by = on_faces(_face_relaxation)
    rho = acq.density
    X, Y = np.meshgrid(xs[p:-p], ys[p:-p], indexing="ij")
    r2 = X**2 if plane else X**2 + Y**2
    push = torch.tensor(np.exp(-r2 / (2 * acq.push_sigma**2)) / rho, **kw)
    # sponge damping: quadratic in the depth into each absorbing layer
    width = g.sponge * hh
    dx_lo = np.clip((g.x_first + g.sponge * hh - X) / width, 0, None)
    dx_hi = np.clip((X - (g.x_first + (g.nx - 1 - g.sponge) * hh)) / width, 0, None)
    dy_hi = 0.0 if plane else np.clip((Y - (g.ny - 1 - g.sponge) * hh) / width, 0, None)
    gamma0 = _sponge_strength(max(m.max_speed for m in media), width)
    gamma = torch.tensor(gamma0 * (dx_lo**2 + dx_hi**2 + dy_hi**2), **kw)

    def rate(state: tuple[Tensor, ...], on: bool) -> tuple[Tensor, ...]:
        u, v = state[0], state[1]
        uv = _pad(torch.stack([u, v]), plane)
        # x faces: along dim -2 of the padded [2, B, NX, NY], rows restricted to the real y nodes
        dxs = _diff(uv[..., p : p + g.ny], -2)  # [2, B, nx + 3, ny]
        dys = _diff(uv[..., p : p + g.nx, :], -1)  # [2, B, nx, ny + 3]
        qx = gx * dxs[0] + ex * dxs[1]
        qy = gy * dys[0] + ey * dys[1]
        if relax:
            # the memory variables (times h, like the differences) on the faces
            xi_x, xi_y = state[2], state[3]
            qx = qx + rx * xi_x
            qy = qy + ry * xi_y
        div = (_C1 * (qx[:, 2:-1] - qx[:, 1:-2]) + _C2 * (qx[:, 3:] - qx[:, :-3])) + (
            _C1 * (qy[..., 2:-1] - qy[..., 1:-2]) + _C2 * (qy[..., 3:] - qy[..., :-3])
        )
        a = div / (rho * hh * hh) - gamma * v
        if on:
            a = a + push
        if relax:
            return v, a, dxs[1] - bx * xi_x, dys[1] - by * xi_y
        return v, a

    def step(state: tuple[Tensor, ...], dt: float, on: bool) -> tuple[Tensor, ...]:
        def shifted(k: tuple[Tensor, ...], c: float) -> tuple[Tensor, ...]:
            return tuple(s_ + c * k_ for s_, k_ in zip(state, k))

        k1 = rate(state, on)
        k2 = rate(shifted(k1, 0.5 * dt), on)
        k3 = rate(shifted(k2, 0.5 * dt), on)
        k4 = rate(shifted(k3, dt), on)
        return tuple(s_ + dt / 6 * (a + 2 * b + 2 * c + d) for s_, a, b, c, d in zip(state, k1, k2, k3, k4))

    T = acq.push_duration

    def advance(state: tuple[Tensor, ...], ta: float, tb: float) -> tuple[Tensor, ...]:
        # split where the push ends, so the forcing is smooth within every step
        cuts = [ta] + ([T] if ta < T < tb else []) + [tb]
        for a, b in zip(cuts[:-1], cuts[1:]):
            n = max(1, math.ceil((b - a) / g.dt - 1e-9))
            d = (b - a) / n
            on = a < T
            for _ in range(n):
                state = step(state, d, on)
        return state

    weights = torch.tensor(_lagrange_weights(np.asarray(acq.x), g.x_first, hh, g.nx), **kw)
    B = len(media)
    u = torch.zeros(B, g.nx, g.ny, **kw)
    state: tuple[Tensor, ...] = (u, torch.zeros_like(u))
    if relax:
        state = (*state, torch.zeros(B, g.nx + 3, g.ny, **kw), torch.zeros(B, g.nx, g.ny + 3, **kw))
    out = torch.zeros(B, acq.nx, acq.nt, **kw)
    t_now = 0.0
    for k, tk in enumerate(acq.t):
        if tk <= 0:
            continue
        state = advance(state, t_now, tk)
        t_now = tk
        out[:, :, k] = state[1][:, :, 0] @ weights.T
    return out


def displacement_field(
    medium: Medium,
    x: np.ndarray,
    t: np.ndarray,
    depths: np.ndarray,
    *,
    push_duration: float = 400e-6,
    push_sigma: float = 0.3e-3,
    oversample: int = 8,
    h: float | None = None,
) -> np.ndarray:
    """u [frames, depths, lines] (m for a unit peak push force density) of a line push in ``medium``
    at lateral distances ``x`` (m, > 0) and frame times ``t`` (s; 0 at and before the push start):
    the velocity of :func:`simulate_medium` on a time grid ``oversample`` times finer than the
    frames, integrated by the trapezoid rule. A line push's field is the same at every depth, so
    ``depths`` only sets the output's shape (the ``field`` of :func:`tpm_torch.iqsim.simulate_iq`)."""
    x, t = np.asarray(x, dtype=float), np.asarray(t, dtype=float)
    frame = float(np.median(np.diff(t)))
    dt_f = frame / int(oversample)
    nt = int(math.ceil(float(t.max()) / dt_f)) + 1
    acq = Acquisition(
        x=tuple(x),
        t=tuple(dt_f * np.arange(1, nt + 1)),
        push_duration=push_duration,
        push_sigma=push_sigma,
        density=medium.density,
    )
    v = simulate_medium(medium, acq, h=h)[0].numpy()  # [lines, nt]
    out = frames_displacement(np.concatenate([np.zeros((x.size, 1)), v], -1), dt_f, t)  # v = 0 at t = 0
    return np.broadcast_to(out[:, None, :], (t.size, np.asarray(depths).size, x.size)).copy()


def interface_coefficients(
    near: tuple[float, float],
    far: tuple[float, float],
    frequencies: Sequence[float],
    *,
    h: float = 0.25e-3,
    interface: float = 12e-3,
    offset: float = 2e-3,
    density: float = 1000.0,
) -> dict[str, np.ndarray | float]:
    """The solver's reflection and transmission of a plane wave at a flat interface, at each of
    ``frequencies`` (Hz): a push uniform in y, media (G0 Pa, tau s) ``near`` before ``interface``
    (m) and ``far`` beyond it, against a run in the near medium alone. R is the displacement ratio
    of the reflected to the incident wave at the interface, T that of the transmitted one, both
    read ``offset`` (m) either side and carried to the interface with the media's complex
    wavenumbers. Returns ``{"R", "T"}`` (complex, one per frequency) and ``"tail"``: the largest
    |v| of the record's last 50 samples over its peak (the transforms need the whole pulse)."""
    acq = Acquisition.from_grid(interface - offset, offset, 4, 0.0, 0.05e-3, 800, push_sigma=0.5e-3, density=density)
    hom = Medium.uniform(*near, density=density)
    het = Medium.two_regions(interface, near, far, density=density)
    g = replace(solver_grid(acq, [hom, het], h=h, behind=60e-3, margin=100e-3), ny=_PAD + 1)
    v = _solve([hom, het], acq, g, torch.float64, None, plane=True).numpy()
    w = 2 * np.pi * np.asarray(frequencies, dtype=float)
    V = np.einsum("mjt,ft->fmj", v, np.exp(-1j * w[:, None] * np.asarray(acq.t)))  # [nf, 2 media, 4 lines]
    k1, k2 = (w * np.sqrt(density / (g0 * (1 + 1j * w * tau))) for g0, tau in (near, far))
    r = (V[:, 1, 0] - V[:, 0, 0]) / V[:, 0, 0] * np.exp(2j * k1 * offset)
    t = V[:, 1, 2] / V[:, 0, 0] * np.exp(1j * (k1 + k2) * offset)
    return {"R": r, "T": t, "tail": float(np.abs(v[:, :, -50:]).max() / np.abs(v).max())}
