import json

import numpy as np
import pytest
import torch
from conftest import kv

from tpm_torch import Acquisition, SWEData, add_noise, fit, simulate
from tpm_torch.prior import LearnedPrior, PriorNet, from_box, save_checkpoint, to_box


def test_network_size_and_shapes():
    net = PriorNet(192, 2)
    n_weights = sum(p.numel() for p in net.parameters())
    assert n_weights <= 1_000_000
    mean, logvar = net(torch.zeros(5, 192), torch.full((5, 8), 1e-3))
    assert mean.shape == (5, 2) and logvar.shape == (5, 2)
    assert {"in_mean", "in_std"} <= set(dict(net.named_buffers()))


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
    net = PriorNet(192, 2, (32, 16))
    torch.nn.init.normal_(net.head.weight)
    cfg = json.loads((LearnedPrior.find("kv").with_suffix(".json")).read_text())
    save_checkpoint(net, cfg, tmp_path / "x")
    back = LearnedPrior.load(tmp_path / "x")
    f, d = torch.randn(3, 192), torch.full((3, 8), 1e-3)
    torch.testing.assert_close(back.net(f, d)[0], net(f, d)[0])
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "bad.safetensors").write_bytes(b"junk")
    with pytest.raises(ValueError, match="unreadable prior checkpoint"):
        LearnedPrior.load(tmp_path / "bad")
    with pytest.raises(ValueError, match="no learned prior checkpoint"):
        LearnedPrior.load("no_such_model")


@pytest.mark.parametrize("model", ["kv", "springpot"])
def test_shipped_checkpoint_metadata(model):
    cfg = json.loads(LearnedPrior.find(model).with_suffix(".json").read_text())
    assert cfg["model"] == model
    assert {"prior", "protocol", "dataset", "metrics", "version", "architecture", "feature_grid"} <= set(cfg)
    assert cfg["dataset"]["n"] >= 50_000
    assert LearnedPrior.load(model).net.training is False


def test_shipped_kv_prior_estimates(paper_acq):
    prior = LearnedPrior.load("kv")
    truths = [(1500.0, 2e-4), (3000.0, 5e-4), (8000.0, 1e-3)]
    v = simulate(
        "kv",
        {
            "G0": torch.tensor([t[0] for t in truths], dtype=torch.float64),
            "tau": torch.tensor([t[1] for t in truths], dtype=torch.float64),
        },
        paper_acq,
    )
    v = add_noise(v, 0.1, 0.003, generator=torch.Generator().manual_seed(0))
    est, valid = prior.predict(v, paper_acq, (100, 500), (500, 1500))
    assert valid.all()
    for i, (g, t) in enumerate(truths):
        assert est["G0"][i].item() == pytest.approx(g, rel=0.25)
        assert est["tau"][i].item() == pytest.approx(t, rel=0.6)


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
    with pytest.warns(UserWarning, match="outside its training domain"):
        r2 = fit(SWEData(vc.numpy(), coarse.x_array(), coarse.t_array()), "kv", (100, 400), (200, 1200), init="auto")
    assert r2.init["method"] == "grid"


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
    assert np.isfinite(list(out["metrics"]["test_median_rel_error"].values())).all()


def test_learned_start_of_a_joint_fit_uses_every_dataset(paper_acq):
    a2 = Acquisition.from_grid(1e-3, 0.2e-3, 100, 0.0, 0.1e-3, 150)
    d1 = SWEData(simulate("kv", kv(2500.0, 4e-4), paper_acq)[0].numpy(), paper_acq.x_array(), paper_acq.t_array())
    d2 = SWEData(simulate("kv", kv(2500.0, 4e-4), a2)[0].numpy(), a2.x_array(), a2.t_array())
    from tpm_torch.prior import LearnedPrior

    prior = LearnedPrior.load("kv")
    e1, _, _ = prior.predict_data([d1], (100, 500), (500, 1500), 400e-6, 0.3e-3)
    e2, _, _ = prior.predict_data([d2], (100, 500), (500, 1500), 400e-6, 0.3e-3)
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
