"""MkDocs hook: the site typesets its formulas without a network.

MathJax 2.7 ships inside the ``jupyter-server-mathjax`` package (the Jupyter
project's offline MathJax, a dependency of the ``docs`` extra). After each build
this hook copies its files into ``assets/mathjax/`` of the site, where
``mkdocs.yml``'s ``extra_javascript`` loads it; nothing is committed to the
repository and no page asks a CDN for anything.
"""

from __future__ import annotations

import shutil
from pathlib import Path

#: The one locale the pages use; MathJax's other 40 stay out of the site (2 MB).
_LOCALE = "en"


def _mathjax_source() -> Path:
    try:
        import jupyter_server_mathjax
    except ImportError as err:  # the docs extra is not installed
        raise SystemExit(
            "docs/_hooks/offline_math.py: jupyter-server-mathjax is not installed (pip install -e '.[docs]')"
        ) from err
    return Path(jupyter_server_mathjax.__file__).parent / "static"


def _keep(directory: str, names: list[str]) -> list[str]:
    """The names ``shutil.copytree`` leaves out: every locale but :data:`_LOCALE`."""
    return [n for n in names if Path(directory).name == "localization" and n != _LOCALE]


def on_post_build(config, **kwargs) -> None:
    """Copy MathJax into ``<site>/assets/mathjax`` (replacing an older copy)."""
    dest = Path(config["site_dir"]) / "assets" / "mathjax"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(_mathjax_source(), dest, ignore=_keep)
