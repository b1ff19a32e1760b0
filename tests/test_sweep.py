"""Sweeps (`pvrnn sweep`): sweep files, Ray and --local runs, resuming, the sweep report.

One tiny sweep (2 grid settings of 1 network × 20 epochs, plus a setting whose data
directory does not exist) runs through a real local Ray shared by the module, then
through --local; the numbers must be the same. A copy of the --local sweep is then
"killed" in one setting's learning and rerun.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner

from helpers import tiny_config
from pvrnn import parallel
from pvrnn import sweep as sw
from pvrnn.cli import main
from pvrnn.config import ConfigError, to_dict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETTINGS = ("z_units-1", "z_units-2")


def invoke(args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    """A tiny base config and a sweep over the association's latent units (+ one broken setting)."""
    root = tmp_path_factory.mktemp("sweepfile")
    cfg = to_dict(tiny_config(networks=1, epochs=20))
    # one test phase per setting: the executive KL's other weightings are reproduce's
    # (tests/test_cli.py), not the sweep's; each costs a compilation per setting
    cfg["test"]["compare_executive_kl"] = False
    (root / "tiny.toml").write_bytes(tomli_w.dumps(cfg).encode())
    (root / "sweep.toml").write_text(
        'title = "tiny"\n'
        '[base]\nconfig = "tiny.toml"\n'
        '[grid]\n"model.association.z_units" = [1, 2]\n'
        '[[setting]]\nname = "broken"\nset = { "data.source" = "/nonexistent/pvrnn-data" }\n'
    )
    return root / "sweep.toml"


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory):
    """A persistent JAX compilation cache for this module only: the --local sweep and the
    rerun reuse what the Ray workers compiled for the same settings (about half of a
    tiny setting's time is compilation). The Ray workers inherit it through the
    environment; it is removed again afterwards."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    cache = str(tmp_path_factory.mktemp("jax-cache"))
    env = {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    saved = {k: os.environ.get(k) for k in env}
    # jax.config's options are attributes made at run time, unknown to type checkers
    before = (
        jax.config.jax_compilation_cache_dir,  # type: ignore[attr-defined]
        jax.config.jax_persistent_cache_min_compile_time_secs,  # type: ignore[attr-defined]
    )
    os.environ.update(env)
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    yield
    jax.config.update("jax_compilation_cache_dir", before[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
    cc.reset_cache()
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def ray_session():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def ray_run(ray_session, sweep_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("ray") / "sweep"
    res = invoke(["sweep", sweep_file, "--out", out, "--no-animation"])  # joins the module's Ray
    return out, res


@pytest.fixture(scope="module")
def local_run(sweep_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "sweep"
    # 3 kernel threads, against the Ray tasks' 1: the numbers must not change
    res = invoke(["sweep", sweep_file, "--out", out, "--local", "--no-animation", "--threads", "3"])
    parallel.set_threads(None)
    return out, res


def _differences(a, b, where=""):
    """The first few paths where two JSON trees differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}.{k}: only one side" for k in set(a) ^ set(b)]
        for k in sorted(set(a) & set(b)):
            out += _differences(a[k], b[k], f"{where}.{k}")
        return out[:5]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _differences(x, y, f"{where}[{i}]")][:5]
    return [] if a == b else [f"{where}: {a!r} vs {b!r}"]


def _summary(out, name):
    return json.loads((out / name / "summary.json").read_text())


# ------------------------------------------------------------------ sweep files


BAD = {
    "unknown top-level key": (
        '[base]\nconfig = "tiny.toml"\nsettngs = 1\n[[setting]]\nname = "a"\n',
        "settngs: unknown key",
    ),
    "unknown base key": ('[base]\nprofil = "x.toml"\n[[setting]]\nname = "a"\n', "base.profil: unknown key"),
    "empty grid": ('[base]\nconfig = "tiny.toml"\n[grid]\n', "the grid is empty"),
    "grid without values": ('[base]\nconfig = "tiny.toml"\n[grid]\n"train.seed" = []\n', "non-empty list"),
    "no settings": ('[base]\nconfig = "tiny.toml"\n', "no settings"),
    "duplicate names": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\nset = { "train.seed" = 1 }\n'
        '[[setting]]\nname = "a"\nset = { "train.seed" = 2 }\n',
        "'a' appears 2 times",
    ),
    "unknown config key": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\nset = { "model.association.z_unit" = 2 }\n',
        "model.association.z_unit: unknown key",
    ),
    "bad config value": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\nset = { "train.epochs" = -1 }\n',
        "train.epochs: expected >= 0",
    ),
    "index out of range": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\nset = { "model.sensory[5].d_units" = 2 }\n',
        "index 5 of a list of 2",
    ),
    "unknown area": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\nset = { "model.sensory[touch].d_units" = 2 }\n',
        "no element named 'touch'",
    ),
    "missing base config": ('[base]\nconfig = "nope.toml"\n[[setting]]\nname = "a"\n', "base.config: no such file"),
    "bad setting name": ('[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "../up"\n', "expected a directory name"),
    "figure of an unknown setting": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\n'
        '[[figure]]\nname = "f"\nkind = "attenuation"\nsettings = ["b"]\n',
        "no setting named 'b'",
    ),
    "same config twice": (
        '[base]\nconfig = "tiny.toml"\n[[setting]]\nname = "a"\n[[setting]]\nname = "b"\n',
        "have the same config",
    ),
    "not TOML": ("[base\n", "not a valid TOML file"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_sweep_file_one_line_nothing_written(case, sweep_file, tmp_path):
    text, message = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    shutil.copy(sweep_file.parent / "tiny.toml", tmp_path / "tiny.toml")
    out = tmp_path / "out"
    res = invoke(["sweep", path, "--out", out, "--local"])
    assert res.exit_code == 1
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("Error: "), res.output
    assert message in lines[0] and str(path) in lines[0], lines[0]
    assert not out.exists()


def test_bad_set_on_the_command_line(sweep_file, tmp_path):
    res = invoke(["sweep", sweep_file, "--out", tmp_path / "out", "--local", "--set", "train.epoch=3"])
    assert res.exit_code == 1 and "train.epoch: unknown key" in res.output
    assert not (tmp_path / "out").exists()


def test_without_ray_one_clear_error(sweep_file, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    res = invoke(["sweep", sweep_file, "--out", tmp_path / "out"])
    assert res.exit_code == 1
    assert "pip install 'pvrnn[ray]'" in res.output and "--local" in res.output
    assert not (tmp_path / "out").exists()


def test_unreachable_cluster_one_line_nothing_written(sweep_file, tmp_path):
    pytest.importorskip("ray")
    res = invoke(["sweep", sweep_file, "--out", tmp_path / "out", "--address", "127.0.0.1:1"])
    assert res.exit_code == 1 and "no Ray cluster answers at 127.0.0.1:1" in res.output
    assert not (tmp_path / "out").exists()


def test_overrides_reach_every_area():
    spec = sw.load_sweep(os.path.join(ROOT, "configs", "sweeps", "all.toml"))
    configs = {s.name: c for s, c in sw.plan(spec)}
    assert len(configs) == 15  # the baseline of the included files once
    assert [f.name for f in spec.figures] == [
        "S4a",
        "S4b",
        "S5-S7_sensory",
        "S5-S7_association",
        "S5-S7_executive",
        "S8",
        "S9a",
        "S9b",
    ]
    base = configs["baseline"]
    assert (base.train.epochs, base.train.learning_rate, base.train.networks) == (20000, 0.005, 10)  # fast profile
    assert [a.meta_prior for a in configs["sensory_w0.025"].model.sensory] == [0.025, 0.025]
    assert configs["sensory_w0.025"].model.association.meta_prior == 0.005
    assert [a.d_units for a in configs["units20"].model.areas] == [20, 20, 20]
    assert all(a.tau == (2.0,) for a in configs["single_timescale"].model.areas)
    assert configs["executive_z0"].model.executive_z_units == 0
    full = dict((s.name, c) for s, c in sw.plan(sw.load_sweep(spec.path, full=True)))["baseline"]
    assert (full.train.epochs, full.train.learning_rate) == (200000, 0.001)  # --full: the paper
    # one sensory area by name; a table merges into it
    one = sw.Setting("x", (("model.sensory[exteroception].d_units", 7), ("model.sensory[0]", {"z_units": 2})))
    c = sw.setting_config(spec, one)
    assert [(a.d_units, a.z_units) for a in c.model.sensory] == [(15, 2), (7, 1)]
    # a relative data directory is taken from here, as pvrnn reproduce takes it, and sent on absolute
    c = sw.setting_config(spec, sw.Setting("x"), sw.parse_sets(["data.source=some/recordings"]))
    assert c.data.source == os.path.join(os.getcwd(), "some", "recordings")


def test_a_task_that_cannot_see_the_sweep_directory_fails_clearly(tmp_path):
    (tmp_path / sw.TOKEN_FILE).write_text("token-of-another-sweep")
    result = sw.run_setting("a", "{}", str(tmp_path / "a"), token="this-sweep")
    assert result["status"] == "failed" and "storage every node sees" in result["error"]
    assert not (tmp_path / "a").exists()


def test_grid_names(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text(
        '[grid]\n"model.association.z_units" = [1, 2]\n"model.sensory[*].z_units" = [1, 3]\n'
        "train.learning_rate = [0.001]\n"
    )
    names = [s.name for s in sw.load_sweep(path).settings]
    assert names[0] == "association.z_units-1_sensory.z_units-1_learning_rate-0.001" and len(names) == 4
    with pytest.raises(ConfigError, match="no such directory"):
        sw.load_sweep(path, data=tmp_path / "missing")


# ------------------------------------------------------------- running sweeps


def test_ray_sweep(ray_run):
    out, res = ray_run
    assert res.exit_code == 1, res.output  # one setting failed ...
    assert "broken: FAILED: DataError" in res.output and "sweep: 2 done" in res.output
    state = json.loads((out / "sweep.json").read_text())
    assert {n: e["status"] for n, e in state["settings"].items()} == {
        "broken": "failed",
        **{n: "done" for n in SETTINGS},
    }
    assert "/nonexistent/pvrnn-data" in state["settings"]["broken"]["error"]
    for name in SETTINGS:  # ... the others went on
        run = out / name
        assert (run / "report.html").is_file() and (run / "test_results.npz").is_file()
        assert json.loads((run / "stages.json").read_text())["learn"]["epoch"] == 20
        # each task ran the kernels on the one CPU it declared (--cpus-per-setting 1), not on every core
        assert json.loads((run / "sweep_task.json").read_text())["threads"] == 1
    for fig in ("attenuation", "development", "learning"):
        assert (out / "figures" / f"{fig}.png").is_file() and (out / "figures" / f"{fig}.svg").is_file()
    html = (out / "sweep_report.html").read_text()
    md = (out / "sweep_report.md").read_text()
    assert "z_units-1/report.html" in html and "[report](z_units-2/report.md)" in md
    assert "DataError" in md
    before = (out / "sweep_report.md").stat().st_mtime_ns
    res = invoke(["sweep-report", out])  # redrawn from the directory alone
    assert res.exit_code == 0 and (out / "sweep_report.md").stat().st_mtime_ns > before


def test_local_sweep_gives_the_same_numbers(ray_run, local_run):
    (ray_out, _), (local_out, res) = ray_run, local_run
    assert res.exit_code == 1 and "sweep: 2 done" in res.output
    for name in SETTINGS:
        assert json.loads((local_out / name / "sweep_task.json").read_text())["threads"] == 3
        a, b = _summary(ray_out, name), _summary(local_out, name)
        for part in ("test", "learning"):
            assert a[part] == b[part], f"{name}: {part} differs: {_differences(a[part], b[part])}"
        ha, hb = (np.load(o / name / "history.npz") for o in (ray_out, local_out))
        for k in ha.files:
            if k != "__meta__":
                np.testing.assert_array_equal(ha[k], hb[k], err_msg=f"{name}: {k}")


def test_rerun_skips_finished_and_resumes_a_killed_setting(local_run, tmp_path):
    src, _ = local_run
    out = tmp_path / "sweep"
    shutil.copytree(src, out)
    done, killed = SETTINGS
    original = _summary(src, killed)
    # the killed setting: learning stopped after its epoch-10 checkpoint, nothing after it
    run = out / killed
    ckpts = sorted((run / "checkpoints").glob("epoch_*.npz"))
    assert [c.name for c in ckpts] == ["epoch_00000010.npz", "epoch_00000020.npz"]
    ckpts[-1].unlink()
    for f in ("test_results.npz", "report.html", "report.md", "summary.json"):
        (run / f).unlink()
    stages = json.loads((run / "stages.json").read_text())
    (run / "stages.json").write_text(json.dumps({"data": stages["data"]}))
    state = json.loads((out / "sweep.json").read_text())
    state["settings"][killed]["status"] = "running"
    (out / "sweep.json").write_text(json.dumps(state))
    untouched = {f: (out / done / f).stat().st_mtime_ns for f in ("stages.json", "report.html", "summary.json")}
    kept = ckpts[0].stat().st_mtime_ns

    res = invoke(["sweep", out.parent / "nowhere.toml", "--out", out, "--local"])  # a missing file: one line
    assert res.exit_code == 1 and "cannot read sweep file" in res.output
    sweep_file = state["sweep_file"]
    res = invoke(["sweep", sweep_file, "--out", out, "--local", "--no-animation", "--only", done, "--only", killed])
    assert res.exit_code == 0, res.output
    assert f"{done}: done already with this config, skipped" in res.output
    assert ckpts[0].stat().st_mtime_ns == kept and ckpts[1].is_file()  # resumed from its checkpoint
    assert {f: (out / done / f).stat().st_mtime_ns for f in untouched} == untouched
    state = json.loads((out / "sweep.json").read_text())
    assert state["settings"][killed]["status"] == "done" and state["settings"]["broken"]["status"] == "failed"
    resumed = _summary(out, killed)
    assert resumed["test"] == original["test"] and resumed["learning"] == original["learning"]
