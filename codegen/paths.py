"""Where uprise finds its firmware sources and keeps its build cache, in a checkout and in an
installed wheel alike.

- ``FIRMWARE_DIR``: ``firmware/`` of the checkout, or the installed package ``uprise_firmware``
  (pyproject.toml maps ``firmware/`` to that name, so a wheel carries the C sources).
- ``BUILD_DIR``: ``$UPRISE_BUILD_DIR``, else ``build/`` of the checkout, else the user's
  cache folder (``$XDG_CACHE_HOME/uprise`` or ``~/.cache/uprise``): an installed package never
  writes next to itself.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent


def _is_checkout(root: Path) -> bool:
    return (root / "pyproject.toml").is_file() and (root / "firmware" / "app" / "app.c").is_file()


def _firmware_dir() -> Path:
    if _is_checkout(_CHECKOUT):
        return _CHECKOUT / "firmware"
    spec = importlib.util.find_spec("uprise_firmware")
    if spec is not None and spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0])
    return _CHECKOUT / "firmware"     # a broken install: the first build names the missing file


def _build_dir() -> Path:
    env = os.environ.get("UPRISE_BUILD_DIR")
    if env:
        return Path(env)
    if _is_checkout(_CHECKOUT):
        return _CHECKOUT / "build"
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "uprise"


FIRMWARE_DIR = _firmware_dir()
BUILD_DIR = _build_dir()
