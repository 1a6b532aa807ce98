"""How the page names and colours a case's organs, and which meshes it has already sent.

A /1 case (sphere organs only) keeps today's look: every organ the kidney red. As soon
as a case has a mesh organ, each organ gets its own colour, fixed by its name for the
organs a segmentation usually holds (the conventions of surgical 3D reconstructions:
arteries red, veins blue, bone ivory, the liver dark brown) and from a fixed
categorical palette otherwise, never two organs of one case the same colour. The
legend, the organ list and the 3D view use these colours and the same words.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from portopt_core.case.anatomy import MeshOrgan
from portopt_core.case.meshes import MeshData
from portopt_core.case.scene import Scene

from .messages import pretty_name

#: Sphere organs of a case without meshes (today's kidneys).
KIDNEY_RGB = (225, 45, 45)
#: Organs a segmentation usually holds, by name (RGB 0-255).
ANATOMY_RGB: dict[str, tuple[int, int, int]] = {
    "kidney_right": (196, 98, 78),
    "kidney_left": (232, 152, 72),
    "liver": (122, 56, 38),
    "spleen": (140, 90, 185),
    "aorta": (222, 32, 42),
    "inferior_vena_cava": (42, 92, 212),
    "lumbar_spine": (236, 226, 196),
    "spine": (236, 226, 196),
    "gallbladder": (72, 150, 62),
    "pancreas": (238, 196, 96),
    "stomach": (206, 140, 164),
    "bladder": (228, 210, 120),
    "adrenal_right": (160, 120, 40),
    "adrenal_left": (180, 150, 60),
}
#: Any other organ, in order of appearance (distinct from the tumour's magenta, the
#: region's cyan and the cutting plane's orange).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (44, 160, 44),
    (148, 103, 189),
    (140, 86, 75),
    (188, 189, 34),
    (127, 127, 127),
    (23, 110, 90),
    (120, 30, 60),
    (90, 60, 160),
    (170, 110, 40),
    (60, 60, 60),
    (100, 170, 210),
    (200, 80, 30),
    (110, 140, 60),
    (170, 150, 200),
    (80, 40, 20),
)
#: Two organs' colours closer than this (RGB distance) count as the same colour.
MIN_COLOUR_DISTANCE = 40.0


def has_meshes(scene: Scene) -> bool:
    """Whether any organ is a mesh (then every organ gets its own colour)."""
    return any(isinstance(o, MeshOrgan) for o in scene.organs)


def organ_colours(scene: Scene) -> list[tuple[int, int, int]]:
    """One display colour per organ of ``scene``, in its order (see the module's note)."""
    if not has_meshes(scene):
        return [KIDNEY_RGB] * len(scene.organs)
    out: list[tuple[int, int, int]] = []
    spare = iter(PALETTE)

    def free(rgb: tuple[int, int, int]) -> bool:
        return all(np.linalg.norm(np.subtract(rgb, c)) >= MIN_COLOUR_DISTANCE for c in out)

    for o in scene.organs:
        want = ANATOMY_RGB.get(o.name.lower())
        if want is None or not free(want):
            want = next((c for c in spare if free(c)), None)
        if want is None:  # more organs than colours (not reachable with 16 organs)
            want = PALETTE[len(out) % len(PALETTE)]
        out.append(want)
    return out


@dataclass(frozen=True)
class OrganInfo:
    """What the page says about one organ.

    Attributes:
        name: the scene's id; label: the page's words ("right kidney").
        kind: "sphere" or "mesh"; colour: RGB 0-255.
        extent_m: the field's extent δ [m]; triangles: the mesh's count (0 for a sphere).
    """

    name: str
    label: str
    kind: str
    colour: tuple[int, int, int]
    extent_m: float
    triangles: int


def organ_infos(scene: Scene) -> list[OrganInfo]:
    """One :class:`OrganInfo` per organ of ``scene``, in its order."""
    out = []
    for o, rgb in zip(scene.organs, organ_colours(scene), strict=True):
        out.append(
            OrganInfo(
                o.name,
                pretty_name(o.name),
                "mesh" if isinstance(o, MeshOrgan) else "sphere",
                rgb,
                float(o.field_extent_m),
                int(len(o.faces)) if isinstance(o, MeshOrgan) else 0,
            )
        )
    return out


_KEYS: dict[int, tuple[MeshData, str]] = {}


def mesh_key(data: MeshData) -> str:
    """Identity of the triangles a mesh node shows [base frame]: the sha1 of its vertex
    and face arrays (the file's sha256 is not enough: units and frame.to_base change the
    vertices). Memoised per MeshData object (a moved organ shares its data)."""
    got = _KEYS.get(id(data))
    if got is not None and got[0] is data:
        return got[1]
    h = hashlib.sha1(np.ascontiguousarray(data.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(data.faces, dtype=np.int64).tobytes())
    key = h.hexdigest()
    if len(_KEYS) > 64:
        _KEYS.clear()
    _KEYS[id(data)] = (data, key)
    return key
