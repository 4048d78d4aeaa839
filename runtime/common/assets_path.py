"""Where the shipped files live: ``runtime/assets/`` of the installed package.

Found through ``importlib.resources``, so it works from any working directory, editable
install or not. Every module that reads a shipped model, parameter file or split asks here.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def asset_path(name: str) -> Path:
    """The shipped file ``runtime/assets/<name>``."""
    return Path(str(resources.files("runtime").joinpath("assets", name)))
