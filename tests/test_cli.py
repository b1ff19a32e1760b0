"""The command line, end to end on small settings (figures and report included)."""

import dataclasses
import json
import shlex

import matplotlib.image as mpimg
import numpy as np
import pytest
from click.testing import CliRunner

from pvrnn.cli import main

TINY = [
    "--set",
    "model.association.d_units=6",
    "--set",
    "model.association.z_units=2",
    "--set",
    "model.sensory=[{name='proprioception', dim=3, d_units=5}, {name='exteroception', dim=2, d_units=4}]",
    "--set",
    "data.self_count=4",
    "--set",
    "data.length=40",
    "--set",
    "data.test_count=2",
    "--set",
    "train.networks=2",
    "--set",
    "train.epochs=30",
    "--set",
    "train.checkpoint_every=10",
    "--set",
    "train.chunk=10",
    "--set",
    "test.length=40",
    "--set",
    "test.switch_step=20",
    "--set",
    "test.window=5",
    "--set",
    "test.iterations=5",
    "--set",
    "test.trials=2",
]


def run(args, ok=True):
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    if ok:
        assert result.exit_code == 0, result.output
    return result


@pytest.mark.slow
def test_reproduce_end_to_end(tmp_path):
    out = tmp_path / "run"
    res = run(["reproduce", "--out", str(out), "--quiet", *TINY])
    assert "report" in res.output
    figs = out / "figures"
    names = [
        "fig2_trial",
        "fig3_free_energy",
        "fig4ab_boxplots",
        "fig4cd_development",
        "figS3ab_association",
        "figS3c_executive",
        "figS8_learning",
    ]
    html = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    for name in names:
        png, svg = figs / f"{name}.png", figs / f"{name}.svg"
        assert png.is_file() and svg.is_file(), name
        img = mpimg.imread(png)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.02, f"{name} looks blank"
        assert f'<figure id="{name}">' in html and f"figures/{name}.png" in md
        assert "<svg" in svg.read_text()[:2000]
    assert (figs / "video_s1.gif").stat().st_size > 10_000
    assert html.count("data:image/png;base64,") == len(names)
    assert "t(9) = -3.38" in md and "posterior response" in md
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["test"]["tests"]) == {"posterior response", "prior sigma"}
    assert summary["learning"]["epoch"] == 30
    # the test phase under the other executive-KL weighting, reported side by side
    assert (out / "test_results_every_step.npz").is_file()
    assert set(summary["weightings"]) == {"once", "every_step", "published"}
    # what made the run, recorded when it was made
    # the arguments given to pvrnn, not those of the program that called it (pytest here)
    assert summary["command"] == shlex.join(["pvrnn", "reproduce", "--out", str(out), "--quiet", *TINY])
    assert summary["command"] in md
    assert summary["git_commit"] is None or len(summary["git_commit"]) == 40
    for w in summary["weightings"].values():
        assert set(w["response"]) >= {"self", "external", "t", "p"} and set(w["sigma"]) >= {
            "self",
            "external",
            "t",
            "p",
        }
    assert summary["weightings"]["once"]["response"]["t"] == summary["test"]["tests"]["posterior response"]["t"]
    assert summary["weightings"]["once"]["response"] != summary["weightings"]["every_step"]["response"]
    assert "once per window" in md and "at every window step" in md
    # a second run skips what is done
    again = run(["reproduce", "--out", str(out), *TINY])
    assert "learning: done already" in again.output and "test phase: done already" in again.output
    # analyze and report on the existing run
    assert "Paired two-tailed" in run(["analyze", str(out)]).output
    assert "report.html" in run(["report", str(out)]).output
    # export for publishing: markdown, summary, PNG figures and the command; no checkpoints or GIF
    pub = tmp_path / "docs" / "results" / "tiny"
    run(["report", str(out), "--export", str(pub), "--command", "pvrnn reproduce --out run"])
    assert "pvrnn reproduce --out run" in (pub / "README.md").read_text()
    assert json.loads((pub / "summary.json").read_text()) == json.loads((out / "summary.json").read_text())
    exported = (pub / "report.md").read_text()
    assert sorted(p.name for p in (pub / "figures").iterdir()) == sorted(f"{n}.png" for n in names)
    assert ".gif" not in exported and all(f"figures/{n}.png" in exported for n in names)
    assert not list(pub.rglob("*.npz"))
    # bad input: a truncated results file, results of another architecture
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    data = (bad / "test_results.npz").read_bytes()
    (bad / "test_results.npz").write_bytes(data[: len(data) // 2])
    res = run(["analyze", str(bad)], ok=False)
    assert res.exit_code == 1 and "test_results.npz: not a readable pvrnn file" in res.output
    shutil.copy(out / "test_results.npz", bad / "test_results.npz")
    cfg = json.loads((bad / "config.json").read_text())
    cfg["model"]["association"]["d_units"] = 7
    (bad / "config.json").write_text(json.dumps(cfg))
    res = run(["report", str(bad)], ok=False)
    assert res.exit_code == 1 and "another architecture" in res.output


def test_data_synth_train_resume_test_forward(tmp_path):
    data = tmp_path / "data"
    run(["data", "synth", str(data), "--self-count", "4", "--length", "40", "--test-count", "2"])
    assert len(list((data / "training_targets").glob("target_*.txt"))) == 8
    assert len(list((data / "test_targets").glob("target_*.txt"))) == 2
    values = [v for v in TINY[1::2] if not v.startswith("data.")]
    tiny = [x for v in values for x in ("--set", v)]
    run(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--epochs", "10", "--quiet", *tiny])
    res = run(
        ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--epochs", "20", "--resume", "--quiet", *tiny]
    )
    assert "epoch 20" in res.output
    res = run(["test", str(tmp_path / "run"), "--out", str(tmp_path / "results.npz"), "--quiet"])
    assert "2×2 trials" in res.output
    res = run(["forward", str(tmp_path / "run"), "--mode", "prior", "--out", str(tmp_path / "prior.npz")])
    # named by area, as the test results are: (N, T, S, ...) per area, (N, S, z_C) for the executive
    areas, sensory = ["association", "proprioception", "exteroception"], ["proprioception", "exteroception"]
    expected = (
        {f"{f}.{a}" for f in ("d", "h", "posterior_mu", "posterior_sigma", "prior_mu", "prior_sigma") for a in areas}
        | {f"prediction.{a}" for a in sensory}
        | {"executive_mu", "executive_sigma"}
    )
    with np.load(tmp_path / "prior.npz") as z:
        assert set(z.files) - {"__meta__"} == expected
        assert z["prediction.exteroception"].shape == (2, 40, 8, 2)
        assert z["d.association"].shape == (2, 40, 8, 6)
        # a prior pass: its posterior is its prior
        np.testing.assert_array_equal(z["posterior_mu.proprioception"], z["prior_mu.proprioception"])
    with np.load(tmp_path / "results.npz") as results:
        assert {k for k in expected if k.split(".")[0] in ("posterior_mu", "prediction")} <= set(results.files)


def test_data_synth_defaults_come_from_the_data_config(tmp_path):
    from pvrnn.config import DataConfig
    from pvrnn.data import read_directory

    default = DataConfig()
    out = tmp_path / "default"
    res = run(["data", "synth", str(out)])
    train, _ = read_directory(out / "training_targets", 5)
    test, _ = read_directory(out / "test_targets", 5)
    assert train.shape == (2 * default.self_count, default.length, 5)
    assert test.shape == (default.test_count, default.length, 5)
    assert f"{default.self_count} self-produced" in res.output
    # --set and --config set the data section; an option overrides both (and only the
    # data section is built from them: test.length need not follow --length)
    cfg = tmp_path / "data.toml"
    cfg.write_text("[data]\nself_count = 2\nseed = 5\n")
    run(["data", "synth", str(tmp_path / "a"), "--config", str(cfg), "--set", "data.test_count=3"])
    run(["data", "synth", str(tmp_path / "b"), "--config", str(cfg), "--test-count", "3", "--length", "12"])
    a, _ = read_directory(tmp_path / "a" / "training_targets", 5)
    b, _ = read_directory(tmp_path / "b" / "training_targets", 5)
    assert a.shape == (4, default.length, 5) and b.shape == (4, 12, 5)
    assert len(list((tmp_path / "a" / "test_targets").glob("target_*.txt"))) == 3
    # the same config writes the same numbers as the library's synthetic default
    from pvrnn.data import synthetic_sequences

    expected, _ = synthetic_sequences(DataConfig(self_count=2, test_count=3, seed=5))
    np.testing.assert_allclose(a, expected.targets, atol=1e-6)
    res = run(["data", "synth", str(tmp_path / "a")], ok=False)
    assert res.exit_code == 1 and "exists already" in res.output
    res = run(["data", "synth", str(tmp_path / "c"), "--set", "train.epochs=3"], ok=False)
    assert res.exit_code == 1 and "data.* keys only" in res.output
    res = run(["data", "synth", str(tmp_path / "c"), "--self-count", "0"], ok=False)
    assert res.exit_code == 1 and "data.self_count" in res.output and not (tmp_path / "c").exists()


def test_reproduce_reports_its_stages_through_logging(tmp_path, caplog, capsys):
    """pvrnn.pipeline prints nothing itself: its stage lines go to the ``pvrnn.pipeline`` logger."""
    import logging

    from helpers import tiny_config
    from pvrnn import pipeline

    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "epoch_00000010.npz").write_bytes(b"")
    (run_dir / "stages.json").write_text(json.dumps({"learn": {"key": "of another config"}}))
    caplog.set_level(logging.INFO, logger="pvrnn.pipeline")
    from pvrnn.errors import OutputError

    with pytest.raises(OutputError, match="another config"):
        pipeline.reproduce(tiny_config(networks=1), run_dir, progress=False)
    lines = [(r.name, r.levelno, r.getMessage()) for r in caplog.records]
    assert lines == [
        ("pvrnn.pipeline", logging.INFO, "[1/4] data: 8 sequences × 20 steps (4 self-produced) from synthetic(seed=0)")
    ]
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def test_stage_estimates_read_in_seconds_minutes_or_hours():
    """``pvrnn reproduce``'s stage estimates (and a sweep's progress lines): a test phase
    of seconds is not announced as "roughly 0.0 min", nor --full's learning as a hundred
    minutes."""
    from pvrnn.sweep.progress import duration

    seconds = (2.3, 59.4, 150.0, 5399.0, 6144.0, float("nan"))
    assert [duration(x) for x in seconds] == ["2 s", "59 s", "2 min", "90 min", "1.7 h", "–"]


def test_bad_input_gives_one_clear_line(tmp_path):
    res = run(["train", "--out", str(tmp_path / "r"), "--set", "train.epochz=3"], ok=False)
    assert res.exit_code == 1 and "train.epochz: unknown key" in res.output and "Traceback" not in res.output
    res = run(["train", "--out", str(tmp_path / "r"), "--data", str(tmp_path / "missing")], ok=False)
    assert res.exit_code == 1 and "not a directory" in res.output
    assert not (tmp_path / "r").exists()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "target_0000.txt").write_text("0.1 0.2 0.3 0.4\n")
    res = run(["train", "--out", str(tmp_path / "r"), "--data", str(bad)], ok=False)
    assert res.exit_code == 1 and "target_0000.txt:1: expected 5 columns, found 4" in res.output
    assert not (tmp_path / "r").exists()
    res = run(["test", str(tmp_path / "nothing.npz"), "--out", str(tmp_path / "o.npz")], ok=False)
    assert res.exit_code == 1 and "no such file" in res.output
    assert not (tmp_path / "o.npz").exists()


def test_threads_option_sets_the_kernels_thread_count(tmp_path):
    from helpers import NATIVE_REQUIRED
    from pvrnn import _native, parallel

    if not _native.available() and not NATIVE_REQUIRED:
        pytest.skip(_native.status())
    try:  # 3: neither the default of a 2-core machine nor the kernel-less 1
        run(["train", "--out", str(tmp_path / "run"), "--quiet", "--threads", "3", *TINY, "--set", "train.epochs=10"])
        assert parallel.threads() == 3
    finally:
        parallel.set_threads(None)


def test_test_command_rejects_other_architecture(tmp_path):
    run(["train", "--out", str(tmp_path / "run"), "--quiet", *TINY])
    res = run(
        ["test", str(tmp_path / "run"), "--out", str(tmp_path / "o.npz"), "--set", "model.association.d_units=9"],
        ok=False,
    )
    assert res.exit_code == 1 and "model.association.d_units" in res.output
    assert not (tmp_path / "o.npz").exists()
    res = run(
        ["test", str(tmp_path / "run"), "--out", str(tmp_path / "o.npz"), "--set", "test.switch_step=99"], ok=False
    )
    assert res.exit_code == 1 and "test.switch_step" in res.output


def test_import_and_test_the_published_network(tmp_path, published):
    pytest.importorskip("torch")
    d = published / "trained_model"
    ck = tmp_path / "imported.npz"
    run(["import", str(d / "model_00200000.pth"), str(d / "generate_00200000.npy"), "--out", str(ck)])
    res = run(
        [
            "test",
            str(ck),
            "--objects",
            str(published / "test_targets"),
            "--out",
            str(tmp_path / "r.npz"),
            "--published-quirks",
            "--quiet",
            "--set",
            "test.trials=2",
            "--set",
            "test.length=120",
        ]
    )
    assert "1×2 trials of 120 steps" in res.output
    # an imported network has no data of its own: the test trajectories must be named
    res = run(["test", str(ck), "--out", str(tmp_path / "r2.npz"), "--quiet"], ok=False)
    assert res.exit_code == 1 and "--objects" in res.output


@pytest.mark.parametrize(
    ("kind", "learning", "test"),
    [("AVX-512", "51 min", "1 s"), ("AVX2-pair", "1.8 h", "2 s"), ("plain JAX", "5.9 h", "11 s")],
)
def test_full_estimates_follow_what_this_machine_runs(monkeypatch, kind, learning, test):
    """``pvrnn reproduce --full`` announces the learning and test phase that this machine's
    kernels were measured at (docs/speed.md): 51 min with AVX-512 vectors, 1.8 h with AVX2
    pairs, 5.9 h on the plain JAX path; nothing off the CPU or for vectors never measured."""
    import jax

    from pvrnn import _native
    from pvrnn.pipeline import _roughly, _stage_costs, default_config

    config = default_config(full=True)
    native = kind != "plain JAX"
    monkeypatch.setattr(_native, "available", lambda: native)
    monkeypatch.setattr(_native, "vector_kind", lambda: kind if native else "unavailable")
    costs = _stage_costs(config)
    assert costs is not None
    got_kind, per_step, per_iteration = costs
    assert got_kind == kind
    n, E, k = config.train.networks, config.train.epochs, 8
    assert _roughly(n * E * 48 * 200 * per_step, kind) == f"roughly {learning} on 2 cores ({kind})"
    iterations = n * k / 80 * config.test.length * config.test.iterations * 80
    assert _roughly(iterations * per_iteration, kind).startswith(f"roughly {test} ")
    scan = dataclasses.replace(config, model=dataclasses.replace(config.model, recurrence="scan"))
    assert (_stage_costs(scan) or ("none",))[0] == "plain JAX"
    if native:
        monkeypatch.setattr(_native, "vector_kind", lambda: "generic")
        assert _stage_costs(config) is None
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert _stage_costs(config) is None
