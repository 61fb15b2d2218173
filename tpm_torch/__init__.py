"""tpm-torch: the twin-peak method (TPM) for shear wave elastography viscoelasticity, in PyTorch.

Conventions: SI units (m, s, Pa, kg/m^3, Hz), wavenumber k in rad/m, time convention e^{+i omega t},
t = 0 at the push start, data layout v[..., nx, nt].
"""

from ._version import __version__ as __version__
from .acquisition import Acquisition
from .fitting import FitOptions, FitResult, fit, fit_batch, landscape
from .forward import Simulator, inclusion_velocity, simulate, two_layer_velocity
from .io import SWEData, load, save
from .maps import MapOptions, MapResult, local_map
from .memory import retain_freed_memory
from .noise import add_noise
from .objective import objective
from .peaks import TwinPeaks, fk_spectrum, twin_peaks
from .rheology import RheologyModel, available_models, get_model, register

#: ``tpm_torch.map(data, ...)``: local maps (:func:`tpm_torch.maps.local_map`)
map = local_map  # noqa: A001

__all__ = [
    "Acquisition",
    "FitOptions",
    "FitResult",
    "MapOptions",
    "MapResult",
    "RheologyModel",
    "SWEData",
    "Simulator",
    "TwinPeaks",
    "add_noise",
    "available_models",
    "fit",
    "fit_batch",
    "fk_spectrum",
    "get_model",
    "landscape",
    "load",
    "local_map",
    "map",
    "objective",
    "register",
    "retain_freed_memory",
    "save",
    "simulate",
    "two_layer_velocity",
    "inclusion_velocity",
    "twin_peaks",
]
