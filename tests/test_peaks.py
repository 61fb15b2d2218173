import math

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, TwinPeaks, add_noise, fk_spectrum, objective, twin_peaks


def _plane_wave(acq, f0, k0, decay_t=None):
    x = torch.tensor(acq.x_array())[:, None]
    t = torch.tensor(acq.t_array())[None, :]
    v = torch.cos(2 * math.pi * f0 * t - k0 * x)
    if decay_t:
        v = v * torch.exp(-t / decay_t)
    return v


def test_plane_wave_lands_in_outward_quadrant(paper_acq):
    f0, k0 = 300.0, 1000.0
    v = _plane_wave(paper_acq, f0, k0)
    f, k, mag = fk_spectrum(v, paper_acq)
    i, j = np.unravel_index(int(torch.argmax(mag)), mag.shape)
    assert abs(k[i].item() - k0) <= k[1].item()
    assert abs(f[j].item() - f0) <= f[1].item()
    # the inward wave cos(omega t + k x) has no peak in the quadrant
    v_in = torch.cos(
        2 * math.pi * f0 * torch.tensor(paper_acq.t_array())[None] + k0 * torch.tensor(paper_acq.x_array())[:, None]
    )
    assert fk_spectrum(v_in, paper_acq)[2].max() < 0.15 * mag.max()


def test_fk_power_is_the_squared_magnitude_of_the_f_major_transform(paper_acq):
    from tpm_torch.peaks import fk_power, fk_transform

    v = _plane_wave(paper_acq, 311.7, 1033.3, decay_t=4e-3)[None].repeat(3, 1, 1)
    v = v + 0.1 * torch.randn(v.shape, generator=torch.Generator().manual_seed(3), dtype=v.dtype)
    f, k, power = fk_power(v, paper_acq)
    f_t, k_t, spec = fk_transform(v, paper_acq, f_major=True)
    assert power.shape == tuple(spec.shape) and np.array_equal(f, f_t.numpy()) and np.allclose(k, k_t.numpy())
    ref = (spec.abs() ** 2).numpy()
    assert np.abs(power - ref).max() <= 1e-12 * ref.max()
    # the plane wave's maximum on the same bin of both
    assert np.argmax(power[0]) == int(torch.argmax(spec[0].abs()))


def test_plane_wave_peaks_sub_bin(paper_acq):
    # off-bin wave: the parabola puts the peaks within a small fraction of a bin
    f0, k0 = 311.7, 1033.3
    v = _plane_wave(paper_acq, f0, k0)
    pk = twin_peaks(v, paper_acq, (f0 - 5, f0 + 5), (k0 - 40, k0 + 40))
    nfx, nft = paper_acq.fft_shape
    df, dk = 1 / (nft * paper_acq.dt), 2 * math.pi / (nfx * paper_acq.dx)
    assert (pk.f_of_k - f0).abs().max() < 0.2 * df
    assert (pk.k_of_f - k0).abs().max() < 0.2 * dk


def test_peaks_move_continuously(paper_acq):
    ks = []
    for f0 in np.linspace(300, 302, 9):
        pk = twin_peaks(_plane_wave(paper_acq, f0, 1000.0, decay_t=5e-3), paper_acq, (290, 310), (950, 1050))
        ks.append(pk.f_of_k.mean().item())
    d = np.diff(ks)
    assert np.all(d > 0), ks
    assert d.max() < 3 * d.min() + 1e-9


def test_twin_peaks_shapes_and_bins(paper_acq):
    v = torch.randn(
        3,
        2,
        paper_acq.nx,
        paper_acq.nt,
        dtype=torch.float64,
        generator=torch.Generator().manual_seed(1),
    )
    pk = twin_peaks(v, paper_acq, (100, 500), (500, 1500))
    nfx, nft = paper_acq.fft_shape
    df, dk = 1 / (nft * paper_acq.dt), 2 * math.pi / (nfx * paper_acq.dx)
    assert pk.f_of_k.shape == (3, 2, pk.k.numel()) and pk.k_of_f.shape == (3, 2, pk.f.numel())
    assert pk.f.min() >= 100 - 1e-9 and pk.f.max() <= 500 + 1e-9 and pk.f.numel() == round(400 / df) + 1
    assert pk.k.min() >= 500 and pk.k.max() <= 1500
    torch.testing.assert_close(torch.diff(pk.k), torch.full_like(pk.k[1:], dk))
    # a batch equals its elements
    one = twin_peaks(v[1, 0], paper_acq, (100, 500), (500, 1500))
    torch.testing.assert_close(pk.f_of_k[1, 0], one.f_of_k)
    torch.testing.assert_close(pk.k_of_f[1, 0], one.k_of_f)


def test_padding_and_taper_settings_change_bins(paper_acq):
    v = _plane_wave(paper_acq, 300.0, 1000.0, decay_t=5e-3)
    a = paper_acq.replace(nfft_t=2400, nfft_x=1920, taper="hann")
    pk = twin_peaks(v, a, (250, 350), (900, 1100))
    assert pk.f.numel() > twin_peaks(v, paper_acq, (250, 350), (900, 1100)).f.numel()
    assert (pk.f_of_k - 300).abs().max() < 2.0


@pytest.mark.parametrize(
    "f_range, k_range, match",
    [
        ((500, 100), (500, 1500), "min < max"),
        ((100, 6000), (500, 1500), "Nyquist"),
        ((100, 500), (500, 20000), "Nyquist"),
        ((-5, 500), (500, 1500), ">= 0"),
        ((101, 102), (500, 1500), "no frequency bin"),
        ((100, 500), (530, 531), "no wavenumber bin"),
        ((100, float("nan")), (500, 1500), "finite"),
        ((100,), (500, 1500), "pair"),
    ],
)
def test_bad_ranges(paper_acq, f_range, k_range, match):
    v = torch.zeros(paper_acq.nx, paper_acq.nt)
    with pytest.raises(ValueError, match=match):
        twin_peaks(v, paper_acq, f_range, k_range)


def test_bad_data(paper_acq):
    with pytest.raises(ValueError, match=r"\[\.\.\., 120, 150\]"):
        twin_peaks(torch.zeros(150, 120), paper_acq, (100, 500), (500, 1500))
    from tpm_torch.protocol import prior_features

    for bad in (float("nan"), float("inf"), -float("inf")):
        v = torch.randn(3, paper_acq.nx, paper_acq.nt)
        v[1, 3, 4] = bad
        with pytest.raises(ValueError, match="1 NaN or inf"):
            twin_peaks(v, paper_acq, (100, 500), (500, 1500))
        with pytest.raises(ValueError, match="1 NaN or inf"):
            prior_features(v, paper_acq)
    # a 0.16 ms window shows none of the prior's frequencies (20-3000 Hz): no peak lines, still checked
    short = Acquisition.from_grid(1e-3, 0.25e-3, 16, 0.0, 0.01e-3, 16)
    v = torch.randn(2, 16, 16)
    v[0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="1 NaN or inf"):
        prior_features(v, short)
    with pytest.raises(ValueError, match="real"):
        twin_peaks(
            torch.zeros(paper_acq.nx, paper_acq.nt, dtype=torch.complex64),
            paper_acq,
            (100, 500),
            (500, 1500),
        )


def test_objective_closed_form():
    k = torch.tensor([1.0, 2.0])
    f = torch.tensor([1.0, 2.0, 3.0])
    m = TwinPeaks(k, torch.tensor([10.0, 20.0]), f, torch.tensor([3.0, 4.0, 12.0]))
    s = TwinPeaks(k, torch.tensor([11.0, 20.0]), f, torch.tensor([3.0, 4.0, 0.0]))
    expected = math.sqrt(144 / 169 + 1 / 500)
    assert objective(m, s).item() == pytest.approx(expected)
    assert objective(m, s, squared=True).item() == pytest.approx(expected**2)
    assert objective(m, m).item() == 0.0
    # batched simulated against one measurement
    sb = TwinPeaks(k, torch.stack([s.f_of_k, m.f_of_k]), f, torch.stack([s.k_of_f, m.k_of_f]))
    torch.testing.assert_close(objective(m, sb), torch.tensor([expected, 0.0]))
    with pytest.raises(ValueError, match="same bins"):
        objective(m, TwinPeaks(k[:1], s.f_of_k[:1], f, s.k_of_f))


def test_noise_model_statistics():
    g = torch.Generator().manual_seed(0)
    v = (
        torch.ones(4, 200, 200, dtype=torch.float64)
        * torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)[:, None, None]
    )
    n = add_noise(v, 0.30, 0.007, generator=g)
    resid = (n - v) / v.amax(dim=(-2, -1), keepdim=True)
    # var = am^2 (v/max)^2 + aa^2 = 0.09 + 0.000049 for a constant field
    assert resid.std().item() == pytest.approx(math.sqrt(0.09 + 0.007**2), rel=0.01)
    assert abs(resid.mean().item()) < 0.003
    # additive part alone scales with max|v|
    z = add_noise(torch.zeros(1, 100, 100).double() + torch.eye(100).double() * 2.0, 0.0, 0.01, generator=g)
    off = z[0][~torch.eye(100, dtype=torch.bool)]
    assert off.std().item() == pytest.approx(0.02, rel=0.03)


def test_noise_reproducible():
    v = torch.randn(2, 10, 20, generator=torch.Generator().manual_seed(3))
    a = add_noise(v, generator=torch.Generator().manual_seed(7))
    b = add_noise(v, generator=torch.Generator().manual_seed(7))
    c = add_noise(v, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(add_noise(v, 0.0, 0.0), v)
    with pytest.raises(ValueError, match=">= 0"):
        add_noise(v, -0.1)


def test_peak_smoothing_keeps_clean_peaks_and_cuts_noise_scatter(paper_acq):
    from conftest import kv

    from tpm_torch import simulate

    v = simulate("kv", kv(2000.0, 5e-4), paper_acq)
    smooth = paper_acq.replace(peak_smoothing=0.5)
    raw, sm = twin_peaks(v, paper_acq, (100, 500), (500, 1500)), twin_peaks(v, smooth, (100, 500), (500, 1500))
    assert objective(raw, sm).item() < 0.03  # broad clean peaks move little
    noisy = add_noise(v.expand(20, -1, -1), 0.3, 0.007, generator=torch.Generator().manual_seed(0))
    scatter_raw = objective(raw, twin_peaks(noisy, paper_acq, (100, 500), (500, 1500))).mean()
    scatter_sm = objective(sm, twin_peaks(noisy, smooth, (100, 500), (500, 1500))).mean()
    assert scatter_sm < 0.9 * scatter_raw, (scatter_sm, scatter_raw)
    with pytest.raises(ValueError, match="peak_smoothing"):
        paper_acq.replace(peak_smoothing=-1.0)


def test_outward_fraction_tells_the_direction(paper_acq):
    from tpm_torch import simulate
    from tpm_torch.peaks import outward_fraction

    v = simulate("kv", {"G0": torch.tensor([2000.0]), "tau": torch.tensor([5e-4])}, paper_acq).double()
    out = float(outward_fraction(v, paper_acq, (100, 500))[0])
    back = float(outward_fraction(v.flip(-2), paper_acq, (100, 500))[0])
    noise = float(outward_fraction(torch.randn(1, 120, 150, dtype=torch.float64), paper_acq, (100, 500))[0])
    assert out > 0.7 and back < 0.3 and 0.4 < noise < 0.6
    assert back == pytest.approx(1 - out, abs=0.05)


def test_peaks_do_not_depend_on_the_scale_of_v(paper_acq):
    from tpm_torch import simulate

    v = simulate("kv", {"G0": torch.tensor([2000.0]), "tau": torch.tensor([5e-4])}, paper_acq).double()
    ref = twin_peaks(v, paper_acq, (100, 500), (500, 1500))
    for s in (1e-300, 1e300):
        p = twin_peaks(v * s, paper_acq, (100, 500), (500, 1500))
        torch.testing.assert_close(p.f_of_k, ref.f_of_k, rtol=1e-10, atol=0)
        torch.testing.assert_close(p.k_of_f, ref.k_of_f, rtol=1e-10, atol=0)


@pytest.mark.parametrize("n, width", [(301, 4.0), (40, 2.0), (5, 0.7)])
def test_peak_smoothing_matches_a_convolution_and_its_gradient_is_exact(n, width):
    """The shifted-sum smoothing equals a reflect-padded Gaussian conv1d; its written-out adjoint passes gradcheck."""
    import math

    from tpm_torch.peaks import smooth_lines

    x = torch.rand(3, 2, n, dtype=torch.float64, generator=torch.Generator().manual_seed(n), requires_grad=True)
    half = int(math.ceil(3 * width))
    pad = min(half, n - 1)
    w = torch.exp(-0.5 * (torch.arange(-half, half + 1, dtype=torch.float64) / width) ** 2)
    w = w[half - pad : half + pad + 1]
    w = (w / w.sum()).view(1, 1, -1)
    flat = torch.nn.functional.pad(x.detach().reshape(-1, 1, n), (pad, pad), mode="reflect")
    ref = torch.nn.functional.conv1d(flat, w).reshape(x.shape)
    torch.testing.assert_close(smooth_lines(x.detach(), width), ref, rtol=0, atol=1e-14)
    assert torch.autograd.gradcheck(lambda t: smooth_lines(t, width), (x,))


def test_peak_smoothing_is_the_same_for_few_and_many_rows():
    """The smoothing picks conv1d for a few rows and shifted sums for many: same values, exact gradients."""
    from tpm_torch.peaks import smooth_lines

    x = torch.rand(400, 301, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    many = smooth_lines(x, 4.0)
    few = torch.cat([smooth_lines(x[i : i + 4], 4.0) for i in range(0, 400, 4)])
    torch.testing.assert_close(many, few, rtol=0, atol=1e-15)
    for rows in (3, 140):  # both sides of the switch
        xs = x[:rows, :9].clone().requires_grad_(True)
        assert torch.autograd.gradcheck(lambda t: smooth_lines(t, 1.0), (xs,))


@pytest.mark.parametrize("smoothing", [0.0, 1.0])
def test_peak_gradient_from_the_bins_at_the_maximum_equals_the_full_spectrum_route(paper_acq, smoothing):
    """With autograd, twin_peaks evaluates again only the bins its parabola reads (and their smoothing
    taps, reflections at the line ends included); its values and gradient equal autograd through the
    whole padded f-k spectrum (fk_spectrum, a reflect-padded conv1d, argmax and parabola written out)."""
    acq = paper_acq.replace(peak_smoothing=smoothing, taper="tukey")
    v0 = add_noise(
        _plane_wave(acq, 300.0, 1000.0, decay_t=4e-3)[None].repeat(3, 1, 1),
        0.3,
        0.02,
        generator=torch.Generator().manual_seed(5),
    )
    f_range, k_range = (20.0, 4000.0), (100.0, 11000.0)  # lines whose maxima lie near both ends too
    v = v0.clone().requires_grad_(True)
    pk = twin_peaks(v, acq, f_range, k_range)
    wf = torch.linspace(1.0, 2.0, pk.f_of_k.shape[-1], dtype=v.dtype)
    wk = torch.linspace(2.0, 1.0, pk.k_of_f.shape[-1], dtype=v.dtype)
    (g,) = torch.autograd.grad((pk.f_of_k * wf).sum() + (pk.k_of_f * wk).sum() * 1e-3, v)

    vr = v0.clone().requires_grad_(True)
    f, k, mag = fk_spectrum(vr, acq)  # [3, nk, nf]
    nfx, nft = acq.fft_shape

    def search(lines, width):  # lines [..., n]: refined argmax over bins >= 1
        n = lines.shape[-1]
        if width > 0:
            half = int(math.ceil(3 * width))
            pad = min(half, n - 1)
            w = torch.exp(-0.5 * (torch.arange(-half, half + 1, dtype=lines.dtype) / width) ** 2)
            w = (w[half - pad : half + pad + 1] / w[half - pad : half + pad + 1].sum()).view(1, 1, -1)
            flat = torch.nn.functional.pad(lines.reshape(-1, 1, n), (pad, pad), mode="reflect")
            lines = torch.nn.functional.conv1d(flat, w).reshape(lines.shape)
        i = torch.argmax(lines[..., 1:], -1, keepdim=True) + 1
        y0, y1 = lines.gather(-1, i - 1)[..., 0], lines.gather(-1, i)[..., 0]
        y2 = lines.gather(-1, (i + 1).clamp_max(n - 1))[..., 0]
        den = y0 - 2 * y1 + y2
        ok = (den < 0) & (i[..., 0] < n - 1)
        delta = torch.where(ok, 0.5 * (y0 - y2) / torch.where(ok, den, -torch.ones_like(den)), 0 * den)
        return i[..., 0] + delta.clamp(-0.5, 0.5)

    kb = torch.round(pk.k / k[1]).long()
    fb = torch.round(pk.f / f[1]).long()
    f_of_k = search(mag[:, kb, :], smoothing * nft / acq.nt) * f[1]
    k_of_f = search(mag[:, :, fb].transpose(1, 2), smoothing * nfx / acq.nx) * k[1]
    (g_ref,) = torch.autograd.grad((f_of_k * wf).sum() + (k_of_f * wk).sum() * 1e-3, vr)
    torch.testing.assert_close(pk.f_of_k, f_of_k, rtol=1e-10, atol=0)
    torch.testing.assert_close(pk.k_of_f, k_of_f, rtol=1e-10, atol=0)
    # some maxima lie within the smoothing's reach of both ends of their lines (the reflections)
    assert bool((pk.f_of_k < 14 * f[1]).any()) and bool((pk.k_of_f > k[-14]).any())
    torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-9 * float(g_ref.abs().max()))
