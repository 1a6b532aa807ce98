"""Import segmentations (TotalSegmentator, 3D Slicer) into portopt scenes.

Public API (what ``portopt import segmentation`` and the app call): :func:`import_segmentation`,
:class:`ImportOptions`, :class:`ImportResult`, :func:`check_dependencies`; docs/imaging.md.
The imaging libraries (nibabel, scikit-image, slicerio, pynrrd, fast-simplification) are the
optional extra ``portopt[imaging]``, imported only when an import runs. Modules:
:mod:`.labels` (names, class map, defaults), :mod:`.volumes` (files → masks, voxel → RAS mm),
:mod:`.surfaces` (masks → meshes), :mod:`.models` (Slicer model files), :mod:`.registration`
(RAS → base, the torso), :mod:`.tumor`, :mod:`.ct_body` (the skin from a CT),
:mod:`.importer` (the whole import).
"""

from __future__ import annotations

import importlib

from ..errors import InputError
from .importer import ImportOptions, ImportResult, StructureInfo, import_segmentation

__all__ = [
    "EXTRA_MODULES",
    "ImportOptions",
    "ImportResult",
    "StructureInfo",
    "check_dependencies",
    "import_segmentation",
]

#: Module → the package of the ``imaging`` extra that provides it.
EXTRA_MODULES = {
    "nibabel": "nibabel",
    "skimage": "scikit-image",
    "slicerio": "slicerio",
    "nrrd": "pynrrd",
    "fast_simplification": "fast-simplification",
}


def check_dependencies() -> None:
    """Raise one InputError naming the missing packages and the pip command, if any."""
    missing = []
    for module, package in EXTRA_MODULES.items():
        try:
            importlib.import_module(module)
        except ImportError:
            missing.append(package)
    if missing:
        raise InputError(
            f"portopt import needs the imaging extra ({', '.join(missing)} missing): "
            "pip install 'portopt[imaging]'"
        )
