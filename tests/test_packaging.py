"""The package builds, and what it ships is what PyPI accepts.

``python -m build`` makes the sdist, and the wheel from it, into a temporary directory (with
the installed setuptools, ``--no-isolation``: no download), ``twine check --strict``
checks their metadata and that the README renders, and the wheel's metadata and
files are read back: the project's URLs, classifiers and licence, the native kernel's
source and the ``py.typed`` marker.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import zipfile
from email.parser import Parser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> Path:
    missing = [m for m in ("build", "twine") if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"package build not checked: {', '.join(missing)} not installed (pip install -e '.[test]')")
    out = tmp_path_factory.mktemp("dist")
    run = subprocess.run(
        # no --sdist/--wheel: the wheel is built from the sdist, which so must hold everything
        [sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, f"python -m build failed:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    return out


def test_twine_check_passes(dist):
    files = sorted(dist.iterdir(), key=lambda f: f.suffix)
    assert [f.suffix for f in files] == [".gz", ".whl"], files
    run = subprocess.run(
        [sys.executable, "-m", "twine", "check", "--strict", *map(str, files)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.count("PASSED") == 2, run.stdout


def test_wheel_metadata_and_files(dist):
    wheel = next(dist.glob("*.whl"))
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        metadata_name = next(n for n in names if n.endswith(".dist-info/METADATA"))
        meta = Parser().parsestr(z.read(metadata_name).decode())
    assert meta["Name"] == "pvrnn" and meta["License-Expression"] == "Apache-2.0"
    urls = meta.get_all("Project-URL") or []
    assert any("10.1038/s41598-022-18207-7" in u for u in urls) and any("h-idei/pvrnn_sa" in u for u in urls)
    assert any("arxiv.org/abs/2111.02666" in u for u in urls)
    assert meta.get_all("Author") or meta.get_all("Author-email") or meta.get_all("Maintainer")
    classifiers = meta.get_all("Classifier") or []
    assert "Intended Audience :: Science/Research" in classifiers and "Typing :: Typed" in classifiers
    assert meta["Keywords"] and "sensory attenuation" in meta["Keywords"]
    assert meta["Description-Content-Type"] == "text/markdown"
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), names
    assert "pvrnn/py.typed" in names
    # the native kernels' sources and their shared header, compiled on first use
    assert {"pvrnn/_native/recurrence.cc", "pvrnn/_native/terms.cc", "pvrnn/_native/kernel.h"} <= set(names), names
