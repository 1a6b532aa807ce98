"""portopt's data files: the robot (URDF + STL meshes) and the shipped scenes.

This folder is installed as the package ``portopt_core.assets`` (pyproject.toml maps
it), so a wheel carries these files as package data and an editable install reads them
here in the checkout. Code finds them through :func:`path`, never relative to a source
file: relative to ``__file__`` only the checkout has them where they are looked for.
"""

from __future__ import annotations

import atexit
from contextlib import ExitStack
from functools import cache
from importlib.resources import as_file, files
from pathlib import Path

# Paths handed out stay valid for the whole process (pinocchio and the app keep opening
# the URDF and meshes); the stack only frees a temporary copy, made when the package is
# not on a filesystem (e.g. imported from a zip), at exit.
_extracted = ExitStack()
atexit.register(_extracted.close)


@cache
def path(*parts: str) -> Path:
    """A filesystem path of the asset ``parts`` (e.g. ``path("scenes", "default.json")``).

    pinocchio's URDF loader and trimesh open files by name, so a real path is needed;
    ask for a directory (``path("robot")``) when the files in it refer to each other (the
    URDF names its meshes relative to itself).
    """
    return _extracted.enter_context(as_file(files(__name__).joinpath(*parts)))
