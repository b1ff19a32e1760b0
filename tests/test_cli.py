"""The command line, end to end on small settings (figures and report included)."""

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
from click.testing import CliRunner

from pvrnn.cli import main

TINY = ["--set", "model.association.d_units=6", "--set", "model.association.z_units=2",
        "--set", "model.sensory=[{name='proprioception', dim=3, d_units=5}, {name='exteroception', dim=2, d_units=4}]",
        "--set", "data.self_count=4", "--set", "data.length=40", "--set", "data.test_count=2",
        "--set", "train.networks=2", "--set", "train.epochs=30", "--set", "train.checkpoint_every=10",
        "--set", "train.chunk=10",
        "--set", "test.length=40", "--set", "test.switch_step=20", "--set", "test.window=5",
        "--set", "test.iterations=5", "--set", "test.trials=2"]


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
    names = ["fig2_trial", "fig3_free_energy", "fig4ab_boxplots", "fig4cd_development", "figS3ab_association",
             "figS3c_executive", "figS8_learning"]
    html = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    for name in names:
        png, svg = figs / f"{name}.png", figs / f"{name}.svg"
        assert png.is_file() and svg.is_file(), name
        img = mpimg.imread(png)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.02, f"{name} looks blank"
        assert f"<h2>{name}</h2>" in html and f"figures/{name}.png" in md
        assert "<svg" in svg.read_text()[:2000]
    assert (figs / "video_s1.gif").stat().st_size > 10_000
    assert html.count("data:image/png;base64,") == len(names)
    assert "t(9) = -3.38" in md and "posterior response" in md
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["test"]["tests"]) == {"posterior response", "prior sigma"}
    assert summary["learning"]["epoch"] == 30
    # the test phase under the other executive-KL weighting, reported side by side
    assert (out / "test_results_every_step.npz").is_file()
    assert set(summary["weightings"]) == {"once", "every_step"}
    for w in summary["weightings"].values():
        assert set(w["response"]) >= {"self", "external", "t", "p"} and set(w["sigma"]) >= {"self", "external", "t", "p"}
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
    res = run(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--epochs", "20", "--resume", "--quiet", *tiny])
    assert "epoch 20" in res.output
    res = run(["test", str(tmp_path / "run"), "--out", str(tmp_path / "results.npz"), "--quiet"])
    assert "2×2 trials" in res.output
    res = run(["forward", str(tmp_path / "run"), "--mode", "prior", "--out", str(tmp_path / "prior.npz")])
    with np.load(tmp_path / "prior.npz") as z:
        assert any(k.startswith("trajectory") for k in z.files)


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


def test_test_command_rejects_other_architecture(tmp_path):
    run(["train", "--out", str(tmp_path / "run"), "--quiet", *TINY])
    res = run(["test", str(tmp_path / "run"), "--out", str(tmp_path / "o.npz"),
               "--set", "model.association.d_units=9"], ok=False)
    assert res.exit_code == 1 and "model.association.d_units" in res.output
    assert not (tmp_path / "o.npz").exists()
    res = run(["test", str(tmp_path / "run"), "--out", str(tmp_path / "o.npz"), "--set", "test.switch_step=99"], ok=False)
    assert res.exit_code == 1 and "test.switch_step" in res.output


def test_import_and_test_the_published_network(tmp_path, published):
    pytest.importorskip("torch")
    d = published / "trained_model"
    ck = tmp_path / "imported.npz"
    run(["import", str(d / "model_00200000.pth"), str(d / "generate_00200000.npy"), "--out", str(ck)])
    res = run(["test", str(ck), "--objects", str(published / "test_targets"), "--out", str(tmp_path / "r.npz"),
               "--published-quirks", "--quiet",
               "--set", "test.trials=2", "--set", "test.length=120"])
    assert "1×2 trials of 120 steps" in res.output
    # an imported network has no data of its own: the test trajectories must be named
    res = run(["test", str(ck), "--out", str(tmp_path / "r2.npz"), "--quiet"], ok=False)
    assert res.exit_code == 1 and "--objects" in res.output
