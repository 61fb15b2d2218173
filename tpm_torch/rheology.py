"""Rheology models: complex shear moduli in the e^{+i omega t} convention.

Each model names its parameters, their units and bounds, and maps an unconstrained vector to the
bounded physical parameters (used by the fit). ``complex_modulus(omega, params)`` accepts real or
complex angular frequencies (the frequency-domain simulator evaluates it slightly below the real
axis, at omega - i eta, to suppress wrap-around).

Add a model by subclassing :class:`RheologyModel` and calling :func:`register`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

__all__ = [
    "Parameter",
    "RheologyModel",
    "KelvinVoigt",
    "SpringPot",
    "FractionalKelvinVoigt",
    "Zener",
    "Maxwell",
    "register",
    "get_model",
    "available_models",
]


@dataclass(frozen=True)
class Parameter:
    """One model parameter.

    Attributes
    ----------
    name : str
        Key in the params dict.
    unit : str
        SI unit ("Pa", "s", "1/s", "" for dimensionless).
    lower, upper : float
        Bounds used by the fit and by the learned prior's validity domain.
    log : bool
        Whether the fit searches this parameter on a logarithmic scale.
    physical : (float, float)
        The range in which the model is defined at all (checked by the simulator).
    """

    name: str
    unit: str
    lower: float
    upper: float
    log: bool = True
    physical: tuple[float, float] = (0.0, math.inf)

    def __post_init__(self) -> None:
        if not (self.upper > self.lower) or (self.log and self.lower <= 0):
            raise ValueError(f"bad bounds for {self.name}: [{self.lower}, {self.upper}]")


class RheologyModel:
    """Base class. Subclasses set ``name``, ``parameters`` and implement :meth:`complex_modulus`."""

    name: ClassVar[str] = ""
    parameters: ClassVar[tuple[Parameter, ...]] = ()

    # ----------------------------------------------------------- interface
    def complex_modulus(self, omega: Tensor, params: Mapping[str, Tensor]) -> Tensor:
        """G*(omega), Pa. ``omega`` (rad/s) broadcasts against the parameter tensors."""
        raise NotImplementedError

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def units(self) -> dict[str, str]:
        return {p.name: p.unit for p in self.parameters}

    def bounds(self, overrides: Mapping[str, tuple[float, float]] | None = None) -> dict[str, tuple[float, float]]:
        """Bounds per parameter, optionally overridden (validated)."""
        out = {p.name: (p.lower, p.upper) for p in self.parameters}
        for k, (lo, hi) in (overrides or {}).items():
            if k not in out:
                raise ValueError(f"bounds given for unknown parameter {k!r}; {self.name} has {self.names}")
            p = self.parameter(k)
            if not (float(hi) > float(lo)) or (p.log and float(lo) <= 0):
                raise ValueError(f"bounds for {k} must satisfy 0 < lower < upper; got ({lo}, {hi})")
            out[k] = (float(lo), float(hi))
        return out

    def parameter(self, name: str) -> Parameter:
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(name)

    def elastic_modulus(self, params: Mapping[str, Tensor]) -> Tensor:
        """The modulus that sets the wave-speed scale, Pa (``G0`` unless a model says otherwise)."""
        return params["G0"]

    # ------------------------------------------------- parameter handling
    def check_params(
        self,
        params: Mapping[str, object],
        dtype: torch.dtype | None = None,
        device: torch.device | None = None,
    ) -> dict[str, Tensor]:
        """Validate a params dict and return 1-D tensors of a common batch size B."""
        if not isinstance(params, Mapping):
            raise TypeError(f"params must be a dict of {self.names}; got {type(params).__name__}")
        missing = [n for n in self.names if n not in params]
        extra = [k for k in params if k not in self.names]
        if missing or extra:
            raise ValueError(
                f"model {self.name!r} takes parameters {self.names} ({self.units}); "
                f"missing {missing}, unexpected {extra}"
            )
        out: dict[str, Tensor] = {}
        for n in self.names:
            v = params[n]
            v = v if isinstance(v, Tensor) else torch.as_tensor(v, dtype=dtype or torch.float64)
            if dtype is not None and v.dtype != dtype:
                v = v.to(dtype)
            if device is not None:
                v = v.to(device)
            if v.ndim > 1:
                raise ValueError(f"parameter {n} must be a scalar or shape [B]; got shape {tuple(v.shape)}")
            out[n] = v.reshape(-1)
        sizes = {v.shape[0] for v in out.values()}
        if 0 in sizes:
            empty = [k for k, v in out.items() if v.shape[0] == 0]
            raise ValueError(f"parameters {empty} are empty: give at least one value per parameter (shape [B], B >= 1)")
        b = max(sizes)
        if not sizes <= {1, b}:
            raise ValueError(f"parameter batch sizes differ: { {k: v.shape[0] for k, v in out.items()} }")
        out = {k: v.expand(b) for k, v in out.items()}
        # one fused test (NaN fails every comparison); the loop below only names the culprit
        stacked = torch.stack([v.detach() for v in out.values()])
        lo = stacked.new_tensor([self.parameter(n).physical[0] for n in out])[:, None]
        hi = stacked.new_tensor([self.parameter(n).physical[1] for n in out])[:, None]
        if not bool(((stacked >= lo) & (stacked <= hi)).all()):
            for n, v in out.items():
                vd = v.detach()
                if not torch.all(torch.isfinite(vd)):
                    raise ValueError(f"parameter {n} contains NaN or inf")
                p = self.parameter(n)
                lo_n, hi_n = p.physical
                if torch.any(vd < lo_n) or torch.any(vd > hi_n):
                    bad = vd[(vd < lo_n) | (vd > hi_n)][0].item()
                    raise ValueError(f"parameter {n} must lie in [{lo_n:g}, {hi_n:g}] {p.unit}; got {bad:.6g}")
        return out

    def to_unconstrained(
        self, params: Mapping[str, Tensor], bounds: Mapping[str, tuple[float, float]] | None = None
    ) -> Tensor:
        """Map params (dict of [B]) to u [B, P]: a scaled logit inside the bounds."""
        bnd = self.bounds(bounds)
        cols = []
        for p in self.parameters:
            lo, hi = bnd[p.name]
            v = torch.as_tensor(params[p.name], dtype=torch.float64).reshape(-1)
            if p.log:
                lo, hi, v = math.log(lo), math.log(hi), torch.log(v.clamp_min(1e-300))
            s = ((v - lo) / (hi - lo)).clamp(1e-9, 1 - 1e-9)
            cols.append(torch.log(s) - torch.log1p(-s))
        return torch.stack(torch.broadcast_tensors(*cols), dim=-1)

    def from_unconstrained(
        self, u: Tensor, bounds: Mapping[str, tuple[float, float]] | None = None
    ) -> dict[str, Tensor]:
        """Inverse of :meth:`to_unconstrained`: u [B, P] -> dict of [B] inside the bounds."""
        bnd = self.bounds(bounds)
        out = {}
        for i, p in enumerate(self.parameters):
            lo, hi = bnd[p.name]
            s = torch.sigmoid(u[..., i])
            if p.log:
                out[p.name] = torch.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * s)
            else:
                out[p.name] = lo + (hi - lo) * s
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, parameters={self.names})"


def _iw(omega: Tensor) -> Tensor:
    """i * omega as a complex tensor."""
    omega = omega if omega.is_complex() else omega.to(torch.promote_types(omega.dtype, torch.float32)) + 0j
    return 1j * omega


def _cplx(x: Tensor, like: Tensor) -> Tensor:
    return x.to(like.dtype) if x.is_complex() else x.to(like.real.dtype)


def _power(base: Tensor, exponent: Tensor) -> Tensor:
    """base ** exponent (complex base, principal branch) as exp(exponent log base), with 0 ** 0 = 1:
    the same values as torch.pow, about 3x faster on CPU for a real exponent."""
    zero = base == 0
    if not bool(zero.any()):
        return torch.exp(exponent * torch.log(base))
    out = torch.exp(exponent * torch.log(torch.where(zero, torch.ones_like(base), base)))
    return torch.where(zero, (exponent == 0).to(out.dtype), out)


class KelvinVoigt(RheologyModel):
    """Kelvin-Voigt: G* = G0 (1 + i omega tau). G0 in Pa, tau in s (tau = 0 is elastic)."""

    name = "kv"
    parameters = (
        Parameter("G0", "Pa", 100.0, 5e4, physical=(1e-3, math.inf)),
        Parameter("tau", "s", 1e-6, 1e-2),
    )

    def complex_modulus(self, omega, params):
        iw = _iw(omega)
        return _cplx(params["G0"], iw) * (1 + iw * _cplx(params["tau"], iw))


class SpringPot(RheologyModel):
    """Spring-pot (paper eq. 25): G* = G0 (i omega / omega0)^alpha, omega0 fixed (rad/s)."""

    name = "springpot"
    parameters = (
        Parameter("G0", "Pa", 100.0, 5e4, physical=(1e-3, math.inf)),
        Parameter("alpha", "", 0.01, 0.99, log=False, physical=(0.0, 1.0)),
    )

    def __init__(self, omega0: float = 2 * math.pi * 200.0) -> None:
        if not omega0 > 0:
            raise ValueError(f"omega0 must be > 0 rad/s; got {omega0}")
        self.omega0 = float(omega0)

    def complex_modulus(self, omega, params):
        iw = _iw(omega)
        return _cplx(params["G0"], iw) * _power(iw / self.omega0, _cplx(params["alpha"], iw))


class FractionalKelvinVoigt(RheologyModel):
    """Fractional Kelvin-Voigt: G* = G0 (1 + (i omega tau)^alpha)."""

    name = "fkv"
    parameters = (
        Parameter("G0", "Pa", 100.0, 5e4),
        Parameter("tau", "s", 1e-6, 1e-2),
        Parameter("alpha", "", 0.01, 0.99, log=False, physical=(0.0, 1.0)),
    )

    def complex_modulus(self, omega, params):
        iw = _iw(omega)
        tau = _cplx(params["tau"], iw)
        return _cplx(params["G0"], iw) * (1 + _power(iw * tau, _cplx(params["alpha"], iw)))


class Zener(RheologyModel):
    """Standard linear solid, G(t) = Ginf + (G0 - Ginf) e^{-beta t}.

    G* = Ginf + (G0 - Ginf) i omega / (beta + i omega). G0 is the instantaneous modulus (Pa),
    Ginf the relaxed modulus (Pa, Ginf < G0 for a physical solid), beta the relaxation rate (1/s).
    """

    name = "zener"
    parameters = (
        Parameter("G0", "Pa", 100.0, 2e5),
        Parameter("Ginf", "Pa", 50.0, 1e5),
        Parameter("beta", "1/s", 10.0, 1e6),
    )

    def complex_modulus(self, omega, params):
        iw = _iw(omega)
        g0, ginf, beta = (_cplx(params[n], iw) for n in ("G0", "Ginf", "beta"))
        return ginf + (g0 - ginf) * iw / (beta + iw)


class Maxwell(RheologyModel):
    """Maxwell fluid, G(t) = G0 e^{-t/tau}: G* = G0 i omega tau / (1 + i omega tau)."""

    name = "maxwell"
    parameters = (Parameter("G0", "Pa", 100.0, 5e4), Parameter("tau", "s", 1e-5, 1.0))

    def complex_modulus(self, omega, params):
        iw = _iw(omega)
        g0, tau = _cplx(params["G0"], iw), _cplx(params["tau"], iw)
        return g0 * iw * tau / (1 + iw * tau)


_REGISTRY: dict[str, type[RheologyModel]] = {}


def register(cls: type[RheologyModel]) -> type[RheologyModel]:
    """Register a model class under ``cls.name`` (usable as a decorator)."""
    if not cls.name:
        raise ValueError("a rheology model needs a non-empty class attribute 'name'")
    _REGISTRY[cls.name] = cls
    return cls


for _cls in (KelvinVoigt, SpringPot, FractionalKelvinVoigt, Zener, Maxwell):
    register(_cls)


def available_models() -> list[str]:
    """Names of the registered models."""
    return sorted(_REGISTRY)


def get_model(model: str | RheologyModel, **kwargs) -> RheologyModel:
    """A model instance from a name or an instance (returned as is)."""
    if isinstance(model, RheologyModel):
        return model
    if not isinstance(model, str) or model.lower() not in _REGISTRY:
        raise ValueError(f"unknown rheology model {model!r}; available: {available_models()}")
    return _REGISTRY[model.lower()](**kwargs)
