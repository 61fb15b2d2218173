import json
import math

import numpy as np
import pytest
import torch
from conftest import kv

from tpm_torch import Acquisition, FitOptions, SWEData, add_noise, fit, fit_batch, simulate
from tpm_torch.prior import LearnedPrior, PriorEnsemble, PriorNet, build_net, from_box, save_checkpoint, to_box
from tpm_torch.protocol import DEFAULT_GRID, descriptors

F = DEFAULT_GRID.n_features


def _desc(n):
    return torch.as_tensor(descriptors(Acquisition.paper(push_sigma_z=5e-3)), dtype=torch.float32)[None].expand(n, -1)


def test_network_size_and_shapes():
    net = PriorNet(F, 2)
    n_weights = sum(p.numel() for p in net.parameters())
    assert n_weights <= 1_000_000
    mean, logvar = net(torch.zeros(5, F), _desc(5))
    assert mean.shape == (5, 2) and logvar.shape == (5, 2)
    assert {"in_mean", "in_std"} <= set(dict(net.named_buffers()))


@pytest.mark.parametrize("floor", [-9.0, -16.0])
def test_log_variance_floor_is_part_of_the_architecture(floor):
    """The floor of the log-variance holds, travels with the architecture record, and a record
    without it (written before it existed) builds the -9 floor those networks were trained with."""
    net = PriorNet(F, 2, (8,), logvar_min=floor)
    with torch.no_grad():
        net.head.bias.fill_(-40.0)
    _, logvar = net(torch.zeros(3, F), _desc(3))
    assert torch.all(logvar == floor)
    assert build_net(net.config()).logvar_min == floor
    assert PriorEnsemble.of([net, net]).config()["logvar_min"] == floor
    old = {k: v for k, v in net.config().items() if k != "logvar_min"}
    assert build_net(old).logvar_min == -9.0


def test_box_transform_round_trip():
    prior = {"G0": (500.0, 20000.0, True), "alpha": (0.05, 0.95, False)}
    p = {
        "G0": torch.tensor([600.0, 15000.0], dtype=torch.float64),
        "alpha": torch.tensor([0.1, 0.9], dtype=torch.float64),
    }
    back = from_box(to_box(p, prior, ["G0", "alpha"]), prior, ["G0", "alpha"])
    for k in p:
        torch.testing.assert_close(back[k], p[k])


def test_checkpoint_round_trip_and_errors(tmp_path):
    net = PriorNet(F, 2, (32, 16))
    torch.nn.init.normal_(net.head.weight)
    cfg = json.loads((LearnedPrior.find("kv").with_suffix(".json")).read_text())
    save_checkpoint(net, cfg, tmp_path / "x")
    back = LearnedPrior.load(tmp_path / "x")
    f, d = torch.randn(3, F), _desc(3)
    torch.testing.assert_close(back.net(f, d)[0], net(f, d)[0])
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "bad.safetensors").write_bytes(b"junk")
    with pytest.raises(ValueError, match="unreadable prior checkpoint"):
        LearnedPrior.load(tmp_path / "bad")
    with pytest.raises(ValueError, match="no learned prior checkpoint"):
        LearnedPrior.load("no_such_model")


def test_ensemble_is_the_mixture_of_its_members(tmp_path):
    torch.manual_seed(0)
    nets = [PriorNet(F, 2, (16,)) for _ in range(3)]
    for n in nets:
        torch.nn.init.normal_(n.head.weight)
    ens = PriorEnsemble.of(nets)
    f, d = torch.randn(4, F), _desc(4)
    outs = [n(f, d) for n in nets]
    mean, logvar = ens(f, d)
    # mixture of three equally weighted Gaussians: mean of means; E[var] + Var[mean]
    m = [o[0] for o in outs]
    v = [torch.exp(o[1]) for o in outs]
    mu = (m[0] + m[1] + m[2]) / 3
    var = (v[0] + v[1] + v[2]) / 3 + ((m[0] - mu) ** 2 + (m[1] - mu) ** 2 + (m[2] - mu) ** 2) / 3
    torch.testing.assert_close(mean, mu)
    torch.testing.assert_close(torch.exp(logvar), var)
    assert bool((torch.exp(logvar) >= torch.stack(v).amin(0)).all())
    # one checkpoint, loaded back as the same ensemble
    cfg = json.loads((LearnedPrior.find("kv").with_suffix(".json")).read_text())
    save_checkpoint(ens, cfg, tmp_path / "ens")
    back = LearnedPrior.load(tmp_path / "ens")
    assert isinstance(back.net, PriorEnsemble) and len(back.net.members) == 3
    assert json.loads((tmp_path / "ens.json").read_text())["architecture"]["members"] == 3
    torch.testing.assert_close(back.net(f, d)[1], logvar)
    with pytest.raises(ValueError, match="members >= 2"):
        PriorEnsemble(F, 2, (16,), members=1)


@pytest.mark.parametrize("model", ["kv", "springpot", "maxwell", "zener", "fkv"])
def test_shipped_checkpoint_metadata(model):
    cfg = json.loads(LearnedPrior.find(model).with_suffix(".json").read_text())
    assert cfg["model"] == model
    keys = {"prior", "protocol", "dataset", "metrics", "version", "architecture", "feature_grid", "calibration"}
    assert keys <= set(cfg)
    assert cfg["dataset"]["n"] >= (1_000_000 if model == "kv" else 200_000)
    assert len(cfg["calibration"]["sigma_scale"]) == len(cfg["parameter_names"])
    assert LearnedPrior.load(model).net.training is False


def _held_out(model, n, seed, grid=(0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150)):
    """Noisy cases with finite pushes (2-10 mm), drawn like the benchmark's (another seed)."""
    rng = np.random.default_rng(seed)
    g0 = np.exp(rng.uniform(np.log(1000), np.log(10000), n))
    other = {
        "kv": lambda: {"tau": np.exp(rng.uniform(np.log(0.1e-3), np.log(1.2e-3), n))},
        "maxwell": lambda: {"tau": np.exp(rng.uniform(np.log(1e-3), np.log(10e-3), n))},
        "springpot": lambda: {"alpha": rng.uniform(0.1, 0.8, n)},
        "zener": lambda: {
            "Ginf": g0 * rng.uniform(0.3, 0.9, n),
            "beta": np.exp(rng.uniform(np.log(200.0), np.log(2000.0), n)),
        },
        "fkv": lambda: {
            "tau": np.exp(rng.uniform(np.log(0.1e-3), np.log(1.2e-3), n)),
            "alpha": rng.uniform(0.3, 0.9, n),
        },
    }[model]()
    truth = {"G0": g0, **other}
    sz = np.exp(rng.uniform(np.log(2e-3), np.log(10e-3), n))
    cases = []
    for i in range(n):
        acq = Acquisition.from_grid(*grid, push_sigma_z=float(sz[i]))
        v = simulate(model, {k: torch.tensor([x[i]], dtype=torch.float64) for k, x in truth.items()}, acq, dims=3)
        cases.append((add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(seed + i))[0], acq))
    return truth, cases


@pytest.mark.parametrize(
    "grid",
    [
        (0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150),
        (4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40),
        (5e-3, 0.2e-3, 51, 0.0, 0.1e-3, 201),
    ],
    ids=["paper_grid", "ex_vivo_window", "in_vivo_window"],
)
def test_shipped_kv_prior_accuracy_and_coverage(grid):
    """64 held-out noisy finite-push cases: accuracy and a calibrated one-sigma interval."""
    prior = LearnedPrior.load("kv")
    truth, cases = _held_out("kv", 64, 321, grid)
    est = [prior.predict(v, a, warn=False) for v, a in cases]
    g = np.array([float(e.params["G0"][0]) for e in est])
    t = np.array([float(e.params["tau"][0]) for e in est])
    eg, et = np.abs(g / truth["G0"] - 1), np.abs(t / truth["tau"] - 1)
    assert np.median(eg) < 0.05 and np.median(et) < 0.15, (np.median(eg), np.median(et))
    ut = to_box({k: torch.as_tensor(v) for k, v in truth.items()}, prior.prior, prior.names)
    um = torch.stack([e.u_mean[0] for e in est])
    us = torch.stack([e.u_sigma[0] for e in est])
    cover = ((ut - um).abs() <= us).double().mean(0)
    assert bool(((cover > 0.5) & (cover < 0.9)).all()), cover
    assert all(bool(e.valid[0]) for e in est)


@pytest.mark.parametrize(
    "model, median_below, cover_within",
    [
        # tau is seen by the 100-1500 Hz band only through a small loss: tens of percent
        ("maxwell", {"G0": 0.02, "tau": 0.3}, {"G0": (0.45, 0.85), "tau": (0.5, 0.98)}),
        (
            "zener",
            {"G0": 0.02, "Ginf": 0.25, "beta": 0.35},
            {"G0": (0.4, 0.85), "Ginf": (0.45, 0.95), "beta": (0.45, 0.95)},
        ),
        # G0, tau and alpha trade off in (i omega tau)^alpha: G0 to a few percent
        (
            "fkv",
            {"G0": 0.08, "tau": 0.3, "alpha": 0.08},
            {"G0": (0.45, 0.88), "tau": (0.45, 0.88), "alpha": (0.45, 0.88)},
        ),
    ],
)
def test_shipped_prior_accuracy_and_coverage(model, median_below, cover_within):
    """64 held-out noisy finite-push cases on the paper grid: median errors and how often the
    one-sigma interval covers the truth."""
    prior = LearnedPrior.load(model)
    truth, cases = _held_out(model, 64, 321)
    est = [prior.predict(v, a, warn=False) for v, a in cases]
    err = {n: np.abs(np.array([float(e.params[n][0]) for e in est]) / truth[n] - 1) for n in prior.names}
    medians = {n: float(np.median(x)) for n, x in err.items()}
    assert all(medians[n] < lim for n, lim in median_below.items()), medians
    ut = to_box({k: torch.as_tensor(v) for k, v in truth.items()}, prior.prior, prior.names)
    um = torch.stack([e.u_mean[0] for e in est])
    us = torch.stack([e.u_sigma[0] for e in est])
    cover = dict(zip(prior.names, ((ut - um).abs() <= us).double().mean(0).tolist()))
    assert all(lo < cover[n] < hi for n, (lo, hi) in cover_within.items()), cover
    assert all(bool(e.valid[0]) for e in est)


def test_unknown_push_length_widens_the_interval(paper_acq):
    prior = LearnedPrior.load("kv")
    truth, cases = _held_out("kv", 16, 11)
    told = [prior.predict(v, a, warn=False) for v, a in cases]
    unknown = [prior.predict(v, a, push_sigma_z_known=False, warn=False) for v, a in cases]
    s_told = np.median([float(e.u_sigma[0, 0]) for e in told])
    s_unknown = np.median([float(e.u_sigma[0, 0]) for e in unknown])
    assert s_unknown >= s_told * 0.95  # marginal over the push lengths: at least as wide
    # and still an estimate: the hidden descriptor is an input the network was trained on
    for name, limit in (("G0", 0.06), ("tau", 0.2)):
        err = np.median([abs(float(e.params[name][0]) / truth[name][i] - 1) for i, e in enumerate(unknown)])
        assert err < limit, (name, err)


def test_prior_flags_data_outside_its_domain_with_the_reason():
    prior = LearnedPrior.load("kv")
    coarse = Acquisition.from_grid(1.2e-3, 1.2e-3, 20, 0.0, 0.1e-3, 150)
    v = simulate("kv", kv(2500.0, 4e-4), coarse)
    with pytest.warns(UserWarning, match="not valid"):
        e = prior.predict(v, coarse)
    assert not bool(e.valid[0]) and any(r.startswith("dx 1.2 mm") for r in e.reasons[0])


def test_learned_init_in_fit_and_fallback(paper_acq):
    v = simulate("kv", kv(2500.0, 4e-4), paper_acq)[0]
    d = SWEData(v.numpy(), paper_acq.x_array(), paper_acq.t_array())
    r = fit(d, "kv", (100, 500), (500, 1500), init="learned")
    assert r.init["method"] == "learned"
    assert r.params["G0"] == pytest.approx(2500.0, rel=5e-3)
    assert r.init["params"]["G0"] == pytest.approx(2500.0, rel=0.3)
    # outside the training protocol (dx 1.2 mm): a warning, and grid init instead
    coarse = Acquisition.from_grid(1.2e-3, 1.2e-3, 20, 0.0, 0.1e-3, 150)
    vc = simulate("kv", kv(2500.0, 4e-4), coarse)[0]
    with pytest.warns(UserWarning, match="not valid"):
        r2 = fit(SWEData(vc.numpy(), coarse.x_array(), coarse.t_array()), "kv", (100, 400), (200, 1200), init="auto")
    assert r2.init["method"] == "grid"


def test_fallback_takes_the_grid_starts_and_batches_like_single_fits(paper_acq):
    """Outside the prior's domain (dt 48 us) the start is init="grid"'s: its two best distinct grid
    points. One alone (the learned start's count) ended at G0 -93 % (not verified) on this window;
    batched with an acquisition the prior covers, each fit equals its single fit."""
    acq = Acquisition.from_grid(3.78e-3, 0.274e-3, 163, -0.179e-3, 0.0484e-3, 135, push_sigma=0.396e-3,
                                push_duration=523e-6, max_wave_speed=12.0)  # fmt: skip
    truth = {"G0": 5235.6, "tau": 5.737e-4}
    v = simulate("kv", kv(*truth.values()), acq, method="frequency")[0]
    far = SWEData(v.numpy(), acq.x_array(), acq.t_array())
    pushed = paper_acq.replace(push_sigma=0.396e-3, push_duration=523e-6)
    near = SWEData(simulate("kv", kv(2500.0, 4e-4), pushed)[0].numpy(), pushed.x_array(), pushed.t_array())
    opts = {"push_sigma": 0.396e-3, "push_duration": 523e-6, "uncertainty": "none"}
    with pytest.warns(UserWarning, match="not valid"):
        auto = fit(far, "kv", **opts)
    grid = fit(far, "kv", init="grid", **opts)
    assert auto.init["method"] == "grid" and auto.init["n_starts"] == 2 and auto.success
    for name, value in truth.items():
        assert auto.params[name] == pytest.approx(value, rel=1e-3)
        assert auto.params[name] == pytest.approx(grid.params[name], rel=1e-9)
    single_near = fit(near, "kv", **opts)
    with pytest.warns(UserWarning, match="not valid"):
        both = fit_batch([near, far], "kv", **opts)
    assert [r.init["method"] for r in both] == ["learned", "grid"]
    assert [r.init["n_starts"] for r in both] == [1, 2]
    for name in truth:
        assert both[0].params[name] == pytest.approx(single_near.params[name], rel=1e-9)
        assert both[1].params[name] == pytest.approx(auto.params[name], rel=1e-9)


def test_cli_predict_json(tmp_path, capsys):
    import subprocess
    import sys

    from tpm_torch.cli import main

    f = tmp_path / "p.npz"
    assert (
        main(["simulate", "--param", "G0=3000", "--param", "tau=4e-4", "--noise", "0.1", "0.003", "--out", str(f)]) == 0
    )
    capsys.readouterr()
    assert main(["predict", str(f), "--json", "--push-sigma-z", "line"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"file", "model", "params", "std", "interval_1sigma", "valid", "reason", "calibration"}
    assert out["calibration"] == "eq24"  # a simulated file: the calibration on eq. 24 noise
    assert out["valid"] is True and out["reason"] == ""
    assert out["params"]["G0"] == pytest.approx(3000.0, rel=0.25)
    lo, hi = out["interval_1sigma"]["G0"]
    assert lo < out["params"]["G0"] < hi
    assert main(["predict", str(f), str(f), "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 2
    proc = subprocess.run([sys.executable, "-m", "tpm_torch", "predict", str(tmp_path / "none.npz")],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr


def test_training_smoke(tmp_path):
    """One batch of training and validation through Lightning on a tiny generated dataset."""
    pytest.importorskip("lightning")
    from training.train import load_config, run

    cfg = load_config(None)
    cfg["dataset"].update(root=str(tmp_path / "ds"), n=64, shard_size=32, group_size=16, workers=1)
    cfg["data"].update(batch_size=16)
    cfg["trainer"].update(default_root_dir=str(tmp_path / "runs"), accelerator="cpu")
    out = run(cfg, fast_dev_run=True)
    assert set(out["metrics"]["test_median_rel_error"]) == {"G0", "tau"}
    assert set(out["metrics"]["test_median_rel_error_unknown_push"]) == {"G0", "tau"}
    assert len(out["calibration"]["sigma_scale_unknown_push"]) == 2
    assert np.isfinite(list(out["metrics"]["test_median_rel_error"].values())).all()


def test_training_ensemble_members_saved_and_reused(tmp_path, capsys):
    """Two seeds give two members in one checkpoint; a second run reuses the saved members."""
    pytest.importorskip("lightning")
    from training.train import load_config, run

    cfg = load_config(None)
    cfg["dataset"].update(root=str(tmp_path / "ds"), n=96, shard_size=48, group_size=16, workers=1)
    cfg["data"].update(batch_size=16, val_fraction=0.2, test_fraction=0.2)
    cfg["network"].update(hidden=[16])
    cfg["trainer"].update(default_root_dir=str(tmp_path / "runs"), accelerator="cpu", max_epochs=1)
    cfg["export"].update(path=str(tmp_path / "ck"))
    cfg["ensemble"] = {"seeds": [3, 4]}
    out = run(cfg)
    assert out["metrics"]["members"] == 2 and out["metrics"]["member_seeds"] == [3, 4]
    assert (tmp_path / "runs/kv/member3/net.safetensors").is_file()
    prior = LearnedPrior.load(tmp_path / "ck/kv")
    assert isinstance(prior.net, PriorEnsemble)
    a, b = (m.head.weight for m in prior.net.members)
    assert not torch.equal(a, b)  # different seeds, different members
    again = run(cfg, reuse_members=True)
    assert again["metrics"]["val_nll"] == pytest.approx(out["metrics"]["val_nll"], rel=1e-6)
    assert again["calibration"]["sigma_scale"] == pytest.approx(out["calibration"]["sigma_scale"], rel=1e-6)
    assert capsys.readouterr().out.count("reusing member") == 2
    # other data under the same size and seed (another grouping): the members are trained again
    cfg["dataset"].update(root=str(tmp_path / "ds2"), group_size=8)
    run(cfg, reuse_members=True)
    assert "reusing member" not in capsys.readouterr().out


def test_learned_start_of_a_joint_fit_uses_every_dataset(paper_acq):
    a2 = Acquisition.from_grid(1e-3, 0.2e-3, 100, 0.0, 0.1e-3, 150)
    d1 = SWEData(simulate("kv", kv(2500.0, 4e-4), paper_acq)[0].numpy(), paper_acq.x_array(), paper_acq.t_array())
    d2 = SWEData(simulate("kv", kv(2500.0, 4e-4), a2)[0].numpy(), a2.x_array(), a2.t_array())
    from tpm_torch.prior import LearnedPrior

    prior = LearnedPrior.load("kv")
    push = {"push_duration": 400e-6, "push_sigma": 0.3e-3, "push_sigma_z": None, "density": 1000.0}
    e1, e2 = prior.predict_data([d1], push).params, prior.predict_data([d2], push).params
    r12 = fit([d1, d2], "kv", (100, 500), (500, 1500), init="learned", uncertainty="none")
    r21 = fit([d2, d1], "kv", (100, 500), (500, 1500), init="learned", uncertainty="none")
    g12, g21 = r12.init["params"]["G0"], r21.init["params"]["G0"]
    assert g12 == pytest.approx(g21, rel=1e-9)  # symmetric in the datasets
    lo, hi = sorted([float(e1["G0"][0]), float(e2["G0"][0])])
    assert lo < hi and lo <= g12 <= hi  # between the two single estimates, i.e. both are used
    r3 = fit([d1, d2], "kv", (100, 500), (500, 1500), init="learned", n_starts=3, uncertainty="none")
    assert r3.init["n_starts"] == 3 and r12.init["n_starts"] == 1
    assert r3.params["G0"] == pytest.approx(2500.0, rel=5e-3)


def _copy_checkpoint(tmp_path, name="kv"):
    import shutil

    src = LearnedPrior.find(name)
    for suf in (".json", ".safetensors"):
        shutil.copy(src.with_suffix(suf), tmp_path / f"c{suf}")
    return tmp_path / "c"


def test_checkpoint_integrity(tmp_path, monkeypatch):
    stem = _copy_checkpoint(tmp_path)
    weights, meta = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
    good = weights.read_bytes()
    cfg = json.loads(meta.read_text())
    # loading never unpickles
    import pickle

    def no_pickle(*a, **k):
        raise AssertionError("a checkpoint load must not unpickle")

    monkeypatch.setattr(pickle, "load", no_pickle)
    monkeypatch.setattr(pickle, "loads", no_pickle)
    monkeypatch.setattr(torch, "load", no_pickle)
    LearnedPrior.load(stem)
    # one flipped byte, a truncated file
    weights.write_bytes(good[:-100] + bytes([good[-100] ^ 1]) + good[-99:])
    with pytest.raises(ValueError, match="SHA-256"):
        LearnedPrior.load(stem)
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="SHA-256"):
        LearnedPrior.load(stem)
    weights.write_bytes(good)
    # another architecture in the JSON (the hash matches, the shapes do not)
    meta.write_text(json.dumps(dict(cfg, architecture=dict(cfg["architecture"], hidden=[64, 64]))))
    with pytest.raises(ValueError, match="do not fit the architecture"):
        LearnedPrior.load(stem)
    # another format version
    meta.write_text(json.dumps(dict(cfg, format=1)))
    with pytest.raises(ValueError, match="format 1"):
        LearnedPrior.load(stem)
    # the weights of another model under this JSON
    sp = LearnedPrior.find("springpot").with_suffix(".safetensors").read_bytes()
    meta.write_text(json.dumps(cfg))
    weights.write_bytes(sp)
    with pytest.raises(ValueError, match="SHA-256"):
        LearnedPrior.load(stem)
    # a kv checkpoint asked for by another model's name
    weights.write_bytes(good)
    (tmp_path / "springpot.json").write_text(meta.read_text())
    (tmp_path / "springpot.safetensors").write_bytes(good)
    monkeypatch.setenv("TPM_CHECKPOINTS", str(tmp_path))
    with pytest.raises(ValueError, match="not 'springpot'"):
        LearnedPrior.load("springpot")


def test_checkpoint_json_is_checked_before_anything_is_built_or_read(tmp_path, monkeypatch):
    import os

    import tpm_torch.checkpoint as tp

    stem = _copy_checkpoint(tmp_path)
    meta = stem.with_suffix(".json")
    cfg = json.loads(meta.read_text())
    built = []
    monkeypatch.setattr(tp, "build_net", lambda arch: built.append(arch))
    for arch, what in (
        (dict(cfg["architecture"], hidden=[60000] * 3), "outside what a prior can be"),
        (dict(cfg["architecture"], members=100000), "outside what a prior can be"),
    ):
        meta.write_text(json.dumps(dict(cfg, architecture=arch)))
        with pytest.raises(ValueError, match=what):
            LearnedPrior.load(stem)
    assert not built
    meta.write_text(json.dumps(dict(cfg, calibration=dict(cfg["calibration"], sigma_scale=[float("nan"), 1.0]))))
    with pytest.raises(ValueError, match="sigma_scale must be 2 finite positive factors"):
        LearnedPrior.load(stem)
    meta.write_text(json.dumps({k: v for k, v in cfg.items() if k != "protocol"}))
    with pytest.raises(ValueError, match=r"missing protocol"):
        LearnedPrior.load(stem)
    monkeypatch.setattr(tp, "MAX_WEIGHTS_BYTES", 1000)
    meta.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="above the 0 MiB a prior can take"):
        LearnedPrior.load(stem)
    # what stands under a checkpoint's name and cannot be one is an error, never the shipped file instead
    odd = tmp_path / "odd"
    odd.mkdir()
    (odd / "kv.json").write_text(json.dumps(cfg))
    (odd / "kv.safetensors").mkdir()
    loop = tmp_path / "loop"
    loop.mkdir()
    (loop / "kv.json").write_text(json.dumps(cfg))
    os.symlink(loop / "kv.safetensors", loop / "kv.safetensors.b")
    os.symlink(loop / "kv.safetensors.b", loop / "kv.safetensors")
    fifo = tmp_path / "fifo"
    fifo.mkdir()
    (fifo / "kv.json").write_text(json.dumps(cfg))
    os.mkfifo(fifo / "kv.safetensors")
    for d in (odd, loop, fifo):
        with pytest.raises(ValueError, match="not a re"):
            LearnedPrior.load(d / "kv")
        monkeypatch.setenv("TPM_CHECKPOINTS", str(d))
        with pytest.raises(ValueError, match="not a re"):
            LearnedPrior.load("kv")


def test_a_broken_checkpoint_under_init_auto_warns_and_starts_from_the_grid(tmp_path, monkeypatch, paper_acq):
    from tpm_torch import fit, simulate

    stem = _copy_checkpoint(tmp_path)
    stem.with_suffix(".json").rename(tmp_path / "kv.json")
    (tmp_path / "kv.safetensors").write_bytes(b"broken")
    monkeypatch.setenv("TPM_CHECKPOINTS", str(tmp_path))
    v = simulate("kv", {"G0": 3000.0, "tau": 4e-4}, paper_acq)[0]
    data = SWEData(v.numpy(), paper_acq.x_array(), paper_acq.t_array())
    with pytest.warns(UserWarning, match="no usable learned prior checkpoint for model 'kv'.*SHA-256"):
        r = fit(data, dims=2, init="auto")
    assert r.init["method"] == "grid" and r.params["G0"] == pytest.approx(3000, rel=0.02)


def test_predict_data_batches_by_grid_and_keeps_the_order(paper_acq):
    """Datasets on two grids, interleaved: one batch per grid, results back in the input order,
    equal to one prediction at a time."""
    prior = LearnedPrior.load("kv")
    truth, cases = _held_out("kv", 4, 5)
    short = Acquisition.from_grid(0.25e-3, 0.25e-3, 80, 0.0, 0.1e-3, 150)
    data = []
    for v, a in cases:
        data.append(SWEData(v.numpy(), a.x_array(), a.t_array()))
        data.append(SWEData(v[:80].numpy(), short.x_array(), short.t_array()))
    opts = FitOptions(push_sigma_z=5e-3)
    push = {k: getattr(opts, k) for k in ("push_duration", "push_sigma", "push_sigma_z", "density")}
    got = prior.predict_data(data, push)
    for j, d in enumerate(data):
        one = prior.predict(d.v, d.acquisition(**push), warn=False)
        for n in prior.names:
            assert float(got.params[n][j]) == pytest.approx(float(one.params[n][0]), rel=1e-5)
            assert float(got.std[n][j]) == pytest.approx(float(one.std[n][0]), rel=1e-5)
        assert bool(got.valid[j]) == bool(one.valid[0]) and got.reasons[j] == one.reasons[0]


# ------------------------------------------------------------------ calibration on tracked velocity


def test_tracked_covariates_are_the_documented_ones():
    from tpm_torch.prior import TRACKED_COVARIATES, tracked_covariates
    from tpm_torch.protocol import descriptors

    acq = Acquisition.from_grid(0.5e-3, 0.5e-3, 61, 0.0, 2e-4, 76, push_sigma_z=10e-3)
    u = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    cov = tracked_covariates(torch.as_tensor(descriptors(acq))[None], u)
    assert cov.shape == (1, 2, len(TRACKED_COVARIATES))
    # 1, ln(0.2 / 0.1), ln(30 / 25), ln(15 / 15), ln(10 / 5), the estimate
    want = [1.0, math.log(2.0), math.log(1.2), 0.0, math.log(2.0)]
    torch.testing.assert_close(cov[0, 0], torch.tensor(want + [0.3], dtype=torch.float64))
    torch.testing.assert_close(cov[0, 1], torch.tensor(want + [-1.2], dtype=torch.float64))
    line = tracked_covariates(torch.as_tensor(descriptors(acq.replace(push_sigma_z=None)))[None], u)
    assert float(line[0, 0, 4]) == 0.0  # a line push (or an unknown length): the reference length


def test_tracked_sigma_follows_the_calibration_and_only_for_tracked_data(tmp_path, paper_acq):
    from tpm_torch.prior import TRACKED_COVARIATES, tracked_covariates
    from tpm_torch.protocol import descriptors

    stem = _copy_checkpoint(tmp_path)
    meta = stem.with_suffix(".json")
    cfg = json.loads(meta.read_text())
    coef = [[0.5, -1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.2]]
    bias = [[0.01, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.1]]
    cal = dict(cfg["calibration"], tracked={"covariates": list(TRACKED_COVARIATES), "mean_coef": bias, "coef": coef})
    meta.write_text(json.dumps(dict(cfg, calibration=cal)))
    prior = LearnedPrior.load(stem)
    acq = paper_acq.replace(push_sigma_z=5e-3)
    v = simulate("kv", kv(2000.0, 4e-4), acq, dims=3)
    plain = prior.predict(v, acq, warn=False)
    tracked = prior.predict(v, acq, warn=False, tracked=True)
    net = plain.u_sigma / prior.sigma_scale
    cov = tracked_covariates(torch.as_tensor(descriptors(acq))[None], plain.u_mean)
    # the tracker's bias comes off the network's estimate: 0.01 on G0, 0.1 x the estimate on tau
    shift = torch.stack([torch.full_like(plain.u_mean[:, 0], 0.01), 0.1 * plain.u_mean[:, 1]], -1)
    torch.testing.assert_close(tracked.u_mean, plain.u_mean - shift)
    want = net * torch.exp((cov * torch.tensor(coef, dtype=torch.float64)).sum(-1))
    torch.testing.assert_close(tracked.u_sigma, want)
    # the paper grid's dt is 0.1 ms: G0's factor is exp(0.5)
    assert float(tracked.u_sigma[0, 0] / net[0, 0]) == pytest.approx(math.exp(0.5), rel=1e-9)
    data = SWEData(v[0].numpy(), acq.x_array(), acq.t_array())
    assert not prior.is_tracked(data)
    data.meta["tracking"] = {"estimator": "loupas"}
    assert prior.is_tracked(data)
    # a checkpoint without the calibration refuses tracked=True and says so
    untracked = {k: v for k, v in cfg["calibration"].items() if k != "tracked"}
    meta.write_text(json.dumps(dict(cfg, calibration=untracked)))
    bare = LearnedPrior.load(stem)
    assert not bare.is_tracked(data)
    with pytest.raises(ValueError, match="no calibration on tracked velocity"):
        bare.predict(v, acq, tracked=True)
    for bad, what in (
        ({"covariates": ["1"], "mean_coef": bias, "coef": coef}, "must name the covariates"),
        ({"covariates": list(TRACKED_COVARIATES), "mean_coef": bias, "coef": [[math.nan] * 6] * 2}, "coef must be"),
        ({"covariates": list(TRACKED_COVARIATES), "mean_coef": bias[:1], "coef": coef}, "mean_coef must be 2 rows"),
        ({"covariates": list(TRACKED_COVARIATES), "coef": coef}, "mean_coef must be"),
    ):
        meta.write_text(json.dumps(dict(cfg, calibration=dict(cfg["calibration"], tracked=bad))))
        with pytest.raises(ValueError, match=what):
            LearnedPrior.load(stem)


def test_the_shipped_kv_prior_is_calibrated_on_tracked_velocity():
    from tpm_torch.prior import TRACKED_COVARIATES

    prior = LearnedPrior.load("kv")
    cal = prior.config["calibration"]["tracked"]
    assert cal["covariates"] == list(TRACKED_COVARIATES) and cal["draws"] >= 300
    assert [c.shape for c in prior.tracked_calibration] == [(2, len(TRACKED_COVARIATES))] * 2


def test_a_file_tracked_with_other_settings_is_warned_about(paper_acq):
    prior = LearnedPrior.load("kv")
    acq = paper_acq.replace(push_sigma_z=5e-3)
    v = simulate("kv", kv(2000.0, 4e-4), acq, dims=3)
    data = SWEData(v[0].numpy(), acq.x_array(), acq.t_array())
    data.meta["tracking"] = {"estimator": "loupas", "lowpass": 1000.0}
    assert prior.tracking_mismatch(data) == []
    data.meta["tracking"] = {"estimator": "kasai", "lowpass": None}
    assert [m.split()[0] for m in prior.tracking_mismatch(data)] == ["estimator", "lowpass"]
    with pytest.warns(UserWarning, match="other settings than its calibration"):
        est = prior.predict_data([data], {"push_duration": 4e-4, "push_sigma": 3e-4, "push_sigma_z": 5e-3})
    assert bool(est.valid[0])
