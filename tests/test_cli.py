import json
import math
import subprocess
import sys

import numpy as np
import pytest

from tpm_torch import load
from tpm_torch.cli import main


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    out = d / "phantom.npz"
    rc = main(
        [
            "simulate",
            "--model",
            "kv",
            "--param",
            "G0=2000",
            "--param",
            "tau=5e-4",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    return out


def test_simulate_writes_loadable_file(phantom):
    data = load(phantom)
    assert data.v.shape == (120, 150)
    assert data.x[0] == pytest.approx(0.25e-3) and data.t[1] == pytest.approx(1e-4)


def test_fit_json_is_one_object(phantom, capsys):
    rc = main(
        [
            "fit",
            str(phantom),
            "--model",
            "kv",
            "--f-range",
            "100",
            "500",
            "--k-range",
            "500",
            "1500",
            "--init",
            "grid",
            "--json",
        ]
    )
    assert rc == 0
    out = capsys.readouterr().out
    obj = json.loads(out)
    assert set(obj) == {"model", "params", "objective", "converged", "n_iter", "time_s", "init", "ranges", "quality"}
    assert obj["quality"] == {"poor": False, "notes": []}
    assert obj["ranges"]["f"] == [100.0, 500.0] and obj["ranges"]["how"] == "given"
    assert obj["params"]["G0"] == pytest.approx(2000.0, rel=5e-3)
    assert obj["params"]["tau"] == pytest.approx(5e-4, rel=5e-3)
    assert obj["converged"] is True and obj["init"]["method"] == "grid"


def test_fit_table_plot_and_result(phantom, tmp_path, capsys):
    png, res = tmp_path / "fit.png", tmp_path / "res.json"
    rc = main(["fit", str(phantom), "--init", "grid", "--plot", str(png), "--out", str(res)])
    assert rc == 0
    assert "G0" in capsys.readouterr().out
    assert png.stat().st_size > 10_000
    saved = json.loads(res.read_text())
    assert "fitted_peaks" in saved and saved["params"]["G0"] == pytest.approx(2000.0, rel=5e-3)
    rc = main(["plot", str(phantom), "--result", str(res), "--out", str(tmp_path / "p.png")])
    assert rc == 0 and (tmp_path / "p.png").exists()


def test_joint_and_batch_fit(phantom, tmp_path, capsys):
    noisy = tmp_path / "noisy.npz"
    assert (
        main(
            [
                "simulate",
                "--param",
                "G0=2000",
                "--param",
                "tau=5e-4",
                "--noise",
                "0.05",
                "0.001",
                "--seed",
                "3",
                "--out",
                str(noisy),
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert main(["fit", str(phantom), str(noisy), "--init", "grid", "--json"]) == 0
    joint = json.loads(capsys.readouterr().out)
    assert joint["params"]["G0"] == pytest.approx(2000.0, rel=0.05)
    assert main(["fit", str(phantom), str(noisy), "--init", "grid", "--batch", "--json"]) == 0
    many = json.loads(capsys.readouterr().out)
    assert isinstance(many, list) and len(many) == 2


def test_landscape_json(phantom, capsys):
    rc = main(
        [
            "landscape",
            str(phantom),
            "--grid",
            "G0=1800:2200:5",
            "--grid",
            "tau=4e-4:6e-4:5",
            "--json",
        ]
    )
    assert rc == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["best"] == {"G0": 2000.0, "tau": 5e-4}
    assert np.asarray(obj["objective"]).shape == (5, 5)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["fit", "missing.npz"], "no such file"),
        (["fit", "{p}", "--model", "nope"], "unknown rheology model"),
        (["fit", "{p}", "--f-range", "500", "100"], "min < max"),
        (["fit", "{p}", "--k-range", "500", "90000"], "Nyquist"),
        (["fit", "{p}", "--dims", "3"], "push_sigma_z"),
        (["simulate", "--param", "G0=abc", "--out", "x.npz"], "expected a number"),
        (["simulate", "--param", "G0=2000", "--out", "x.npz"], "missing"),
        (
            ["simulate", "--param", "G0=2000", "--param", "tau=1e-4", "--out", "x.csv"],
            "unsupported output",
        ),
        (["landscape", "{p}", "--grid", "G0=1:2"], "NAME=LO:HI:N"),
    ],
)
def test_bad_input_exit_2_one_line(phantom, tmp_path, argv, match):
    argv = [a.replace("{p}", str(phantom)) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "tpm_torch.cli", *argv], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert match in lines[0]
    assert "Traceback" not in proc.stderr


def test_usage_error_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tpm_torch.cli", "fit"], capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr


def test_corrupt_file(tmp_path):
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"\x00" * 300)
    proc = subprocess.run([sys.executable, "-m", "tpm_torch.cli", "fit", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.startswith("error: ") and "Traceback" not in proc.stderr


def test_demo(tmp_path, capsys):
    rc = main(["demo", "--out", str(tmp_path / "demo")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| TPM 2D |" in out and "| TPM 3D |" in out
    assert (tmp_path / "demo" / "fit_2d.png").exists() and (tmp_path / "demo" / "results.json").exists()
    res = json.loads((tmp_path / "demo" / "results.json").read_text())
    g3 = res["fits"]["3D"]["params"]["G0"]
    assert abs(g3 / 2000.0 - 1) < 0.2


def test_generate_command(tmp_path, capsys):
    rc = main(
        [
            "generate",
            "--model",
            "kv",
            "--n",
            "32",
            "--out",
            str(tmp_path / "ds"),
            "--shard-size",
            "16",
            "--group-size",
            "16",
            "--workers",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert "wrote 32 samples" in capsys.readouterr().out
    assert len(list((tmp_path / "ds").glob("shard_*.h5"))) == 2


def test_warnings_reach_stderr_once_and_quiet_silences_them(tmp_path):
    argv = ["simulate", "--param", "G0=60000", "--param", "tau=1e-4", "--out", str(tmp_path / "stiff.npz")]
    proc = subprocess.run([sys.executable, "-m", "tpm_torch.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    warn = [ln for ln in proc.stderr.splitlines() if ln.startswith("warning: ")]
    assert len(warn) == 1 and "max_wave_speed" in warn[0], proc.stderr
    quiet = subprocess.run(
        [sys.executable, "-m", "tpm_torch.cli", "--quiet", "--force", *argv], capture_output=True, text=True
    )
    assert quiet.returncode == 0 and quiet.stderr == ""


def test_fit_that_does_not_converge_exits_3_with_its_json(phantom, capsys):
    rc = main(["fit", str(phantom), "--init", "grid", "--max-iter", "1", "--json", "--quiet"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 3 and out["converged"] is False


def test_processing_flags_reach_the_fit(phantom, tmp_path, capsys):
    out = {}
    runs = (
        ("default", []),
        ("default_3d", ["--dims", "3", "--push-sigma-z", "5e-3"]),
        ("raw", ["--raw"]),
        ("taper", ["--taper", "tukey", "--peak-smoothing", "1"]),
        ("auto", ["--raw", "--peak-smoothing", "auto"]),
    )
    for name, flags in runs:
        res = tmp_path / f"{name}.json"
        rc = main(["fit", str(phantom), "--init", "grid", "--quiet", "--json", "--out", str(res), *flags])
        assert rc == 0
        capsys.readouterr()
        out[name] = json.loads(res.read_text())
    proc = {k: v["processing"] for k, v in out.items()}
    # a 2D fit's automatic smoothing is none: the default is the raw processing
    assert proc["default"]["taper"] is None and proc["default"]["peak_smoothing"] == 0.0
    assert proc["default"]["peak_smoothing_k"] == 0.0
    assert proc["raw"] == proc["default"] == proc["auto"]
    assert proc["taper"]["taper"] == "tukey" and proc["taper"]["peak_smoothing"] == 1.0
    # a 3D fit: half the lower end of each range in native cells (paper grid: 66.7 Hz, 209.4 rad/m),
    # at most one cell, in eighths of a cell
    f_lo, k_lo = out["default_3d"]["ranges"]["f"][0], out["default_3d"]["ranges"]["k"][0]
    want_f = math.floor(8 * min(1.0, 0.5 * f_lo * 150 * 1e-4) + 1e-9) / 8
    want_k = math.floor(8 * min(1.0, 0.5 * k_lo * 120 * 0.25e-3 / (2 * math.pi)) + 1e-9) / 8
    assert proc["default_3d"]["peak_smoothing"] == want_f and proc["default_3d"]["peak_smoothing_k"] == want_k
    assert want_f > 0 or want_k > 0
    assert out["default"]["ranges"]["how"].startswith("one acquisition")


def test_predict_reports_automatic_ranges(phantom, capsys):
    rc = main(["predict", str(phantom), "--push-sigma-z", "line", "--f-range", "auto", "--k-range", "auto", "--json"])
    assert rc == 0
    obj = json.loads(capsys.readouterr().out)
    assert set(obj["ranges"]) == {"f", "k", "how"} and obj["ranges"]["f"][0] < obj["ranges"]["f"][1]
    with pytest.raises(SystemExit) as exc:  # only "auto" is a choice here
        main(["predict", str(phantom), "--f-range", "100"])
    assert exc.value.code == 2


def test_plot_draws_the_candidates_of_a_model_selection(phantom, tmp_path, capsys):
    res = tmp_path / "sel.json"
    rc = main(["fit", str(phantom), "--model", "kv,springpot", "--init", "grid", "--quiet", "--out", str(res)])
    assert rc in (0, 3)
    saved = json.loads(res.read_text())
    assert {c["model"] for c in saved["candidates"]} == {"kv", "springpot"}
    assert main(["plot", str(phantom), "--result", str(res), "--out", str(tmp_path / "sel.png")]) == 0
    assert (tmp_path / "sel.png").stat().st_size > 10_000


def _tpm(*argv, cwd=None, umask=None):
    pre = (lambda: __import__("os").umask(umask)) if umask is not None else None
    return subprocess.run(
        [sys.executable, "-m", "tpm_torch.cli", *map(str, argv)],
        capture_output=True,
        text=True,
        cwd=cwd,
        preexec_fn=pre,
    )


def test_no_command_overwrites_its_input_or_an_existing_output(phantom, tmp_path):
    import hashlib
    import shutil

    src = tmp_path / "d.npz"
    shutil.copy(phantom, src)
    before = hashlib.sha256(src.read_bytes()).hexdigest()
    for argv in (
        ["fit", src, "--out", src],
        ["fit", src, "--out", tmp_path / "." / "d.npz"],
        ["landscape", src, "--grid", "G0=1000:3000:3", "--grid", "tau=1e-4:1e-3:3", "--out", src],
        ["plot", src, "--out", src],
        ["simulate", "--param", "G0=2000", "--param", "tau=5e-4", "--out", src],
    ):
        proc = _tpm(*argv)
        assert proc.returncode == 2, (argv, proc.stderr)
        assert proc.stderr.count("\n") == 1 and ("is the input" in proc.stderr or "exists" in proc.stderr), proc.stderr
    assert hashlib.sha256(src.read_bytes()).hexdigest() == before
    # an existing output needs --force; a link is written through, and the mode follows the umask
    target = tmp_path / "target.npz"
    target.write_bytes(b"old")
    link = tmp_path / "link.npz"
    link.symlink_to(target)
    sim = ["simulate", "--param", "G0=2000", "--param", "tau=5e-4", "--nx", "8", "--nt", "16", "--out", link]
    assert "pass --force" in _tpm(*sim).stderr and target.read_bytes() == b"old"
    assert _tpm("--force", *sim, umask=0o022).returncode == 0
    target.chmod(0o640)
    assert _tpm("--force", *sim, umask=0o022).returncode == 0
    assert link.is_symlink() and load(target).v.shape == (8, 16)
    assert target.stat().st_mode & 0o777 == 0o640  # a replaced file keeps its mode
    fresh = tmp_path / "fresh.npz"
    assert _tpm(*sim[:-1], fresh, umask=0o022).returncode == 0
    assert fresh.stat().st_mode & 0o777 == 0o644
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "results.json").write_text("{}")
    proc = _tpm("demo", "--out", demo)
    assert proc.returncode == 2 and "results.json exists" in proc.stderr
    assert (demo / "results.json").read_text() == "{}"


def test_batch_fits_the_good_files_and_names_each_bad_one(phantom, tmp_path, capsys):
    from tpm_torch import SWEData, save

    good = load(phantom)
    files = [tmp_path / "a.npz", tmp_path / "b.npz"]
    for f in files:
        save(f, good)
    v = good.v.copy()
    v[3, 7] = np.nan
    nan_file = tmp_path / "nan.npz"
    np.savez(nan_file, v=v, x=good.x, t=good.t)
    noise = tmp_path / "noise.npz"
    save(noise, SWEData(np.random.default_rng(0).normal(size=good.v.shape), good.x, good.t))
    missing = tmp_path / "missing.npz"
    capsys.readouterr()
    rc = main(["fit", "--batch", "--dims", "2", "--json", *map(str, [files[0], nan_file, noise, missing, files[1]])])
    cap = capsys.readouterr()
    assert rc == 4
    out = json.loads(cap.out)
    by_file = {o["file"]: o for o in out}
    assert set(by_file) == {str(f) for f in (files[0], nan_file, noise, missing, files[1])}
    assert "NaN" in by_file[str(nan_file)]["error"] and "no such file" in by_file[str(missing)]["error"]
    for f in files:
        assert by_file[str(f)]["params"]["G0"] == pytest.approx(2000, rel=0.1)
        assert by_file[str(f)]["quality"]["poor"] is False
    assert by_file[str(noise)]["quality"]["poor"] is True
    err = cap.err.splitlines()
    assert any(line.startswith(f"error: {nan_file}: ") for line in err)
    assert any(line.startswith(f"warning: {noise}: poor fit") for line in err), cap.err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["generate", "--samples", "1000000000000", "--out", "{d}/g"], "n must be at most 1000000000"),
        (["generate", "--samples", "100", "--group-size", "100000", "--out", "{d}/g"], "group_size must be at most"),
        (["fit", "{p}", "--bootstrap", "10000"], "n_boot must be an integer in 2-1000"),
        (
            ["simulate", "--param", "G0=2000", "--param", "tau=5e-4", "--push-sigma", "1e-6", "--out", "{d}/s.npz"],
            "wavenumbers x 150 time samples",
        ),
    ],
)
def test_sizes_a_user_sets_have_upper_limits(phantom, tmp_path, argv, match):
    proc = _tpm(*[a.replace("{p}", str(phantom)).replace("{d}", str(tmp_path)) for a in argv])
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and match in proc.stderr, proc.stderr
    assert not (tmp_path / "g").exists() or not list((tmp_path / "g").glob("shard_*"))


@pytest.mark.parametrize(
    "argv, match",
    [
        (["fit", "--model"], "argument --model: expected one argument (see tpm fit --help)"),
        (["fitt"], "invalid choice: 'fitt'"),
        (["fit", "{p}", "--bogus"], "unrecognized arguments: --bogus"),
        (["fit", "{p}", "--push-duration", "0.1"], "push_duration 100 ms lasts past the record's end (14.9 ms)"),
    ],
)
def test_usage_and_push_errors_are_one_line_that_names_the_cause(phantom, argv, match):
    proc = _tpm(*[a.replace("{p}", str(phantom)) for a in argv])
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and match in proc.stderr, proc.stderr
