"""Hostile use of sweeps (the second round): nothing escapes ``--out``, signals stop the
driver, broken state files give one line, one driver per sweep directory.

Fast: the settings' runs are replaced by a stand-in for ``pipeline.reproduce`` where
a test needs a sweep to run; no network is learned.
"""

from __future__ import annotations

import http.server
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import tomli_w
from click.testing import CliRunner

from helpers import tiny_config
from pvrnn import pipeline, runlock
from pvrnn import sweep as sw
from pvrnn.cli import main
from pvrnn.config import ConfigError, load_config, to_dict
from pvrnn.errors import Interrupted
from pvrnn.sweep.names import check_name
from sweep_fakes import fake_run, fake_state


def invoke(args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def one_line(res) -> str:
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1, res.output
    return lines[0]


@pytest.fixture
def sweep_file(tmp_path):
    """Two settings, a and b, of a tiny base config."""
    (tmp_path / "tiny.toml").write_bytes(tomli_w.dumps(to_dict(tiny_config(networks=1, epochs=2))).encode())
    path = tmp_path / "s.toml"
    path.write_text(
        '[base]\nconfig = "tiny.toml"\n'
        '[[setting]]\nname = "a"\nset = { "train.seed" = 1 }\n'
        '[[setting]]\nname = "b"\nset = { "train.seed" = 2 }\n'
    )
    return path


# ------------------------------------------------------- names and directories


@pytest.mark.parametrize("name", ["a\n", "../up", "a/b", "a..b", "sweep.json", "Sweep_Report.html", "figures", ".x"])
def test_a_setting_name_is_one_safe_path_component(name):
    with pytest.raises(ConfigError, match="expected a directory name"):
        check_name(name, "setting")


def test_a_grid_value_cannot_write_outside_out(tmp_path):
    path = tmp_path / "g.toml"
    path.write_text('[grid]\n"data.test_source" = ["x/../../data_esc/test_targets", "plain"]\n')
    names = [s.name for s in sw.load_sweep(path).settings]
    assert names[1] == "test_source-plain"
    out = tmp_path / "out"
    for name in names:  # each one path component directly inside OUT
        assert check_name(name, "grid") == name and (out / name).resolve().parent == out


def test_a_run_directory_that_leads_outside_out_is_refused(sweep_file, tmp_path):
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "a").symlink_to(elsewhere)
    res = invoke(["sweep", sweep_file, "--out", out, "--local"])
    assert res.exit_code == 1 and "outside --out" in one_line(res)
    assert list(elsewhere.iterdir()) == [] and not (out / "sweep.json").exists()


# ------------------------------------------------------------- state files


@pytest.mark.parametrize("content, message", [(b"[]", "expected a JSON object"), (b"\xff{}", "byte 0xff")])
def test_a_broken_sweep_state_is_one_line(sweep_file, tmp_path, content, message):
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.json").write_bytes(content)
    for args in (["sweep-report", out], ["sweep", sweep_file, "--out", out, "--local"]):
        res = invoke(args)
        line = one_line(res)
        assert res.exit_code == 1 and "sweep.json" in line and message in line, line


def test_a_sweep_file_that_is_not_utf8_is_one_line(tmp_path):
    path = tmp_path / "s.toml"
    path.write_bytes(b'title = "\xff"\n')
    res = invoke(["sweep", path, "--out", tmp_path / "out", "--local"])
    assert res.exit_code == 1 and "not a UTF-8 text file (byte 0xff" in one_line(res)


def test_sweep_report_says_a_deleted_directory_is_missing(tmp_path):
    out = tmp_path / "sweep"
    fake_run(out / "a", [0.1, 0.2])
    fake_state(
        out,
        ["a", "b"],
        figures=[{"name": "f", "kind": "attenuation", "title": "t", "settings": ["a", "b"], "labels": ["a", "b"]}],
    )
    res = invoke(["sweep-report", out])
    assert res.exit_code == 0, res.output
    md = (out / "sweep_report.md").read_text()
    assert f"done, but its directory {out / 'b'} is missing" in md
    assert "| a | " in md and "is missing" not in md.split("| a | ")[1].split("\n")[0]


# ------------------------------------------------------------ Ray addresses


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):  # the server's request lines would mix with the command's output
        pass


def test_an_address_that_is_not_ray_fails_within_seconds(sweep_file, tmp_path):
    pytest.importorskip("ray")
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _QuietHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        t0 = time.monotonic()
        res = invoke(["sweep", sweep_file, "--out", tmp_path / "out", "--address", f"127.0.0.1:{server.server_port}"])
        elapsed = time.monotonic() - t0
    finally:
        server.shutdown()
    assert res.exit_code == 1 and "answers, but not as a Ray cluster does" in one_line(res)
    assert elapsed < 30 and not (tmp_path / "out").exists()


# --------------------------------------------------------- locks and signals


def test_one_sweep_driver_per_out(sweep_file, tmp_path):
    out = tmp_path / "out"
    code = (
        f"import sys, time; from pvrnn.runlock import acquire; acquire({str(out)!r}, 'pvrnn sweep'); "
        "print('ok'); sys.stdout.flush(); time.sleep(60)"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "ok"
        res = invoke(["sweep", sweep_file, "--out", out, "--local"])
        assert res.exit_code == 1 and f"in use by process {holder.pid} (pvrnn sweep)" in one_line(res)
        assert not (out / "a").exists()
    finally:
        holder.kill()
        holder.wait()


def _stand_in(calls, behaviour):
    """A stand-in for pipeline.reproduce: records the setting, checks its lock, then ``behaviour``."""

    def reproduce(config, run_dir, progress=True, animation=True):
        calls.append((run_dir.name, runlock.holds(run_dir)))
        behaviour(run_dir)
        (run_dir / "report.html").write_text("report")
        return run_dir / "report.html"

    return reproduce


def test_the_run_lock_is_held_for_the_whole_setting(sweep_file, tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(pipeline, "reproduce", _stand_in(calls, lambda run: None))
    res = invoke(["sweep", sweep_file, "--out", tmp_path / "out", "--local"])
    assert res.exit_code == 0, res.output
    assert calls == [("a", True), ("b", True)]


def _interrupted_by_learning(run):
    raise Interrupted("stopped by SIGTERM at epoch 1 of 2: checkpoint written", signal.SIGTERM)


def _signal_in_test_phase(run):
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(5)  # the handler raises before this ends
    raise AssertionError("SIGTERM did not stop the setting")


@pytest.mark.parametrize("behaviour", [_interrupted_by_learning, _signal_in_test_phase], ids=["learning", "test"])
def test_sigterm_stops_the_sweep_and_marks_the_setting_interrupted(sweep_file, tmp_path, monkeypatch, behaviour):
    """Whether learning's own handler turned the signal into Interrupted or the driver's
    handler got it, setting a is interrupted (not failed) and b never starts."""
    calls: list = []
    monkeypatch.setattr(pipeline, "reproduce", _stand_in(calls, behaviour))
    out = tmp_path / "out"
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    res = invoke(["sweep", sweep_file, "--out", out, "--local"])
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before  # handlers restored
    assert res.exit_code == 128 + signal.SIGTERM, res.output
    assert [c[0] for c in calls] == ["a"]
    settings = json.loads((out / "sweep.json").read_text())["settings"]
    assert settings["a"]["status"] == "interrupted" and settings["b"]["status"] == "pending"
    assert "sweep stopped by SIGTERM" in res.output and "FAILED" not in res.output


def test_indexed_keys_work_in_every_set():
    config = load_config(overrides=["model.sensory[*].z_units=2", "model.areas[*].d_units=7"])
    assert [a.z_units for a in config.model.sensory] == [2, 2]
    assert [a.d_units for a in config.model.areas] == [7, 7, 7]
    config = load_config(overrides=["model.sensory[exteroception].dim=4"])
    assert [a.dim for a in config.model.sensory] == [3, 4]
    with pytest.raises(ConfigError, match=r"model\.sensory\[touch\]\.z_units: no element named 'touch'"):
        load_config(overrides=["model.sensory[touch].z_units=2"])
