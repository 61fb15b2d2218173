r"""Forward models: particle velocity v(x, t) along the tracking line for a Gaussian ARF push.

The push is f(r, z, t) = exp(-r^2 / (2 sigma^2)) exp(-z^2 / (2 sigma_z^2)) f_t(t) (unit peak body
force density, N/m^3; the axial factor is absent for the 2D model), with f_t the rectangular pulse of
duration T (paper eqs. 2-3). The medium is homogeneous and unbounded, so each wavenumber magnitude
kappa is an independent damped oscillator (paper eqs. 13-20). The response on the line z = 0,
y = 0 is then a single radial sum over kappa,

.. math:: v(x_j, t) = \sum_m K_{jm}\, m(\kappa_m, t),

with the acquisition-only kernel K (Hankel weights, push spectrum, density and the quadrature) and the
modal velocity m(kappa, t) = g(t) - g(t - T) H(t - T), g the impulse response of
u'' + (G*/rho) kappa^2 u = delta.

* 2D (infinitely long push): K_jm = (1/2pi) kappa_m J0(kappa_m x_j) F2(kappa_m) dkappa / rho with
  F2(k) = 2 pi sigma^2 exp(-k^2 sigma^2 / 2).
* 3D (finite push): the kz integral is folded into K over the sphere |k| = kappa,
  K_jm = (1/2pi^2) kappa_m \int_0^{min(kappa, kz_max)} F2(k_r) F_z(kz) J0(k_r x_j) dkz dkappa / rho,
  k_r = sqrt(kappa^2 - kz^2), F_z(kz) = sqrt(2 pi) sigma_z exp(-kz^2 sigma_z^2 / 2), by Gauss-Legendre
  quadrature in kz. The 3D model therefore costs the same per evaluation as the 2D model once K is
  built, and it tends to the 2D model as sigma_z grows.

Discretisation rule (:func:`wavenumber_grid`): a midpoint rule in kappa with step
dkappa = 2 pi / R where R = 1.2 (x_max + c_max t_max + 4 sigma [+ min(4 sigma_z, c_max t_max)]),
so the spurious images of a uniform radial quadrature (which sit R away) cannot reach the window
before t_max for any wave speed up to ``Acquisition.max_wave_speed`` (c_max). In 2D the integrand is
odd in kappa, and the midpoint rule's endpoint error (the Euler-Maclaurin series in dkappa^2, whose
first term is uniform in x and the same for every rheology and whose later terms hold the medium's
modal moments) is subtracted up to six terms (:func:`endpoint_series`); the sum stops where the
push spectrum has decayed to 1e-4 (kappa_max = 4.29 / sigma, and sqrt(that^2 + (4.29/sigma_z)^2) in
3D): on the paper grid, a cut-off at 1e-7 instead changes v by < 2e-5 and the twin peaks by < 5e-6
in eq. 23 terms.

Two temporal routes share K:

* ``method="time"`` (Kelvin-Voigt only): closed-form g from paper eqs. 19-20, evaluated in a form that
  is finite for under-, critically and over-damped modes (no overflow, no 0/0):
  underdamped e^{-a t} sin(q t) / q; overdamped e^{-lambda_s t} (1 - e^{-2 s t}) / (2 s) with
  lambda_s = omega_n^2 / (a + s) (no cancellation); critical t e^{-a t}. Its gradient in G0 and tau
  is analytic: with C = e^{-a t} cos(q t) and S = g, dC/da = -t C, dS/da = -t S, dC/db = -t S / 2,
  dS/db = (t C - S) / (2 b) (b = q^2; a power series where |b| t^2 < 1), evaluated on the values
  the forward pass made, so the backward pass costs a few elementwise passes. Through the fused
  twin peaks, the gradient of each factor of the modal response is a contraction of the lines'
  adjoint with the other factor (:class:`fused.KVLines`), so the modal response is never kept.
* ``method="frequency"`` (any model): M(kappa, omega) = (1 - e^{-i omega T}) / (G*(omega) kappa^2 / rho
  - omega^2) on a periodic frequency grid evaluated at omega - i eta (period P >= 2.5 t_max with the
  closed-form reference, 3 t_max without; eta set so wrap-around is damped by 1e-4, 1e-5), inverse
  real FFT, undo the e^{-eta t} weight, and sample at the acquisition times (without the reference,
  the time step resolves c_max kappa_max, so content above the acquisition Nyquist aliases exactly
  as it does in sampled data). With the closed-form reference (the default) only the
  difference S to a matched Kelvin-Voigt oscillator goes through the FFT; its gradient is analytic:
  S is holomorphic in g = G*/rho with dS/dg = -num kappa^2 / (g kappa^2 - omega^2)^2, and the adjoint
  of the sampled inverse FFT is a forward FFT, so the backward pass costs about what the forward does.
  The reference is held constant in the gradient (m depends on where it sits only through the
  truncation of the Fourier series): on the paper grid the gradients of spring-pot twin peaks agree
  with central differences of the forward to 7e-4 relative.

Modules: :mod:`.quadrature` (kappa nodes, radial kernel), :mod:`.endpoint` (the 2D endpoint series
and the modal moments), :mod:`.kelvin_voigt` (the closed-form time route), :mod:`.frequency` (the
frequency route of any model, functions of a frozen plan), :mod:`.modal` (the layouts of m),
:mod:`.fused` (the twin peaks from m and their adjoint) and :mod:`.simulator` (the module that holds
an acquisition's buffers, the cache of simulators, :func:`simulate`).
"""

from __future__ import annotations

from .endpoint import ENDPOINT_TERMS, endpoint_correction, endpoint_series, endpoint_weights, kv_moments, push_integrals
from .frequency import FrequencyPlan
from .inclusion import inclusion_velocity
from .kelvin_voigt import (
    TimeBlocks,
    damped_pair,
    kv_impulse_response,
    kv_modal_blocks,
    kv_modal_factors,
    kv_modal_velocity,
    time_blocks,
)
from .layered import two_layer_velocity
from .modal import ModalParts
from .quadrature import MAX_MODAL_ELEMENTS, Quadrature, gl_nodes, radial_kernel, wavenumber_grid
from .simulator import Simulator, get_simulator, simulate

__all__ = [
    "Quadrature",
    "wavenumber_grid",
    "radial_kernel",
    "endpoint_series",
    "endpoint_correction",
    "push_integrals",
    "kv_moments",
    "ENDPOINT_TERMS",
    "kv_impulse_response",
    "kv_modal_velocity",
    "damped_pair",
    "time_blocks",
    "Simulator",
    "simulate",
    "two_layer_velocity",
    "inclusion_velocity",
    "get_simulator",
    "endpoint_weights",
    "kv_modal_blocks",
    "kv_modal_factors",
    "gl_nodes",
    "TimeBlocks",
    "ModalParts",
    "FrequencyPlan",
    "MAX_MODAL_ELEMENTS",
]
