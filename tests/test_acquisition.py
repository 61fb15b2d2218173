import numpy as np
import pytest

from tpm_torch import Acquisition
from tpm_torch.acquisition import next_fast_len


def test_grid_descriptors(paper_acq):
    a = paper_acq
    assert (a.nx, a.nt) == (120, 150)
    assert a.dx == pytest.approx(0.25e-3) and a.x0 == pytest.approx(0.25e-3)
    assert a.x_max == pytest.approx(30e-3)
    assert a.f_nyquist == pytest.approx(5000.0)
    assert a.k_nyquist == pytest.approx(np.pi / 0.25e-3)


def test_fft_shape_rules(paper_acq):
    assert paper_acq.fft_shape == (480, 600)
    assert paper_acq.replace(nfft_x=1024, nfft_t=2048).fft_shape == (1024, 2048)
    # df / dk targets reach the requested resolution
    a = paper_acq.replace(df=5.0, dk=20.0)
    nfx, nft = a.fft_shape
    assert 1 / (nft * a.dt) <= 5.0 and 2 * np.pi / (nfx * a.dx) <= 20.0
    assert next_fast_len(481) == 486 and next_fast_len(7) == 8


def test_hashable_and_equal(paper_acq):
    b = Acquisition.paper()
    assert b == paper_acq and hash(b) == hash(paper_acq)
    assert paper_acq.replace(push_sigma=0.5e-3) != paper_acq
    d = paper_acq.describe()
    assert Acquisition.from_description(d) == paper_acq


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(x=np.linspace(0, 1e-2, 20), t=np.arange(50) * 1e-4), "x must be > 0"),
        (dict(x=np.r_[1e-3, 2e-3, 2.5e-3, 4e-3, 5e-3], t=np.arange(50) * 1e-4), "uniformly spaced"),
        (dict(x=np.linspace(1e-3, 2e-2, 20)[::-1], t=np.arange(50) * 1e-4), "strictly increasing"),
        (dict(x=np.linspace(1, 30, 20), t=np.arange(50) * 1e-4), "metres"),
        (dict(x=np.linspace(1e-3, 2e-2, 20), t=np.arange(50) * 0.1), "seconds"),
        (dict(x=np.linspace(1e-3, 2e-2, 20), t=np.r_[0.0, np.nan, 2e-4, 3e-4, 4e-4]), "NaN"),
        (dict(x=np.linspace(1e-3, 2e-2, 3), t=np.arange(50) * 1e-4), "at least 4"),
        (
            dict(x=np.linspace(1e-3, 2e-2, 20), t=np.arange(50) * 1e-4, push_sigma=-1.0),
            "push_sigma",
        ),
        (dict(x=np.linspace(1e-3, 2e-2, 20), t=np.arange(50) * 1e-4, taper="bartlett"), "taper"),
        (dict(x=np.linspace(1e-3, 2e-2, 20), t=np.arange(50) * 1e-4, nfft_t=10), "nfft_t"),
        (dict(x=np.zeros((3, 3)), t=np.arange(50) * 1e-4), "1-D"),
    ],
)
def test_bad_acquisitions(kw, match):
    with pytest.raises(ValueError, match=match):
        Acquisition(**kw)


def test_equal_acquisitions_hash_alike():
    """Grids rebuilt from start/step/count and read back from arrays differ in the last bits only."""
    a = Acquisition.from_grid(0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150)
    x = 0.25e-3 * np.arange(1, 121) * (1 + 1e-15)
    t = np.arange(150) * 0.1e-3
    b = Acquisition(x=x, t=t)
    assert a.dx != b.dx or a.x0 != b.x0  # really different floats
    assert a == b and hash(a) == hash(b)
    assert len({a, b}) == 1 and {a: 1}[b] == 1
    c = Acquisition.from_grid(0.25e-3, 0.2501e-3, 120, 0.0, 0.1e-3, 150)
    assert c != a
