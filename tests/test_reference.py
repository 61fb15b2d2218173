"""Frozen float64 values (tests/data/reference.npz, made by tests/data/make_reference.py): a
refactor that moves a velocity, a twin peak or a default fit fails here."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

_HERE = Path(__file__).with_name("data")
_spec = importlib.util.spec_from_file_location("make_reference", _HERE / "make_reference.py")
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)
FROZEN = np.load(_HERE / "reference.npz")
ROUTES = [(m, r, p, d) for m, r, p in ref.CASES for d in (2, 3)]


@pytest.mark.parametrize("model,route,params,dims", ROUTES, ids=[ref.key(m, r, d) for m, r, _, d in ROUTES])
def test_velocity_and_twin_peaks_match_the_frozen_values(model, route, params, dims):
    k = ref.key(model, route, dims)
    v = ref.velocity(model, route, params, dims, ref.small())[0].numpy()
    want = FROZEN[f"v_{k}"]
    assert np.abs(v - want).max() <= 1e-9 * np.abs(want).max()
    pk = ref.tpm.twin_peaks(
        ref.velocity(model, route, params, dims, ref.paper()), ref.paper(), ref.F_RANGE, ref.K_RANGE
    )
    np.testing.assert_allclose(pk.f_of_k[0].numpy(), FROZEN[f"fk_{k}"], rtol=1e-8, atol=0)
    np.testing.assert_allclose(pk.k_of_f[0].numpy(), FROZEN[f"kf_{k}"], rtol=1e-8, atol=0)


@pytest.mark.parametrize("i", range(len(ref.FITS)), ids=[f"{m}_{d}d" for m, _, d in ref.FITS])
def test_default_fits_match_the_frozen_values(i):
    want = json.loads(str(FROZEN["fits_json"]))[i]
    got = ref.fit_case(i)
    assert got["success"] == want["success"]
    for n, val in want["params"].items():
        assert got["params"][n] == pytest.approx(val, rel=1e-5), n
    assert got["fun"] == pytest.approx(want["fun"], rel=1e-4)


def test_the_frozen_values_are_not_trivial():
    # the references are what they claim: finite, non-zero, and the routes differ where they should
    for m, r, _, d in ROUTES:
        v = FROZEN[f"v_{ref.key(m, r, d)}"]
        assert np.isfinite(v).all() and np.abs(v).max() > 0
    peak = np.abs(FROZEN["v_kv_time_2d"]).max()
    # Kelvin-Voigt's two routes agree (1e-15 here); a finite push differs from a line push (2.8 %)
    assert np.abs(FROZEN["v_kv_time_2d"] - FROZEN["v_kv_frequency_2d"]).max() < 1e-6 * peak
    assert np.abs(FROZEN["v_kv_time_2d"] - FROZEN["v_kv_time_3d"]).max() > 0.01 * peak
