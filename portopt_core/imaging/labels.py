"""Structure names: TotalSegmentator's class map, the default organs, body masks, groups.

Names are compared after :func:`canonical` (lower case, spaces and hyphens as ``_``), so
a 3D Slicer segment called "Kidney left" matches TotalSegmentator's ``kidney_left``; the
canonical name is the one written in the scene.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

from ..errors import InputError

__all__ = [
    "BODY_NAMES",
    "DEFAULT_ORGANS",
    "GROUPS",
    "TOTAL_CLASSES",
    "canonical",
    "group_members",
    "read_label_table",
]


def _total_classes() -> dict[int, str]:
    """TotalSegmentator v2's task "total" (its default CT task, 117 classes), label → name.

    Source: the TotalSegmentator repository (wasserth/TotalSegmentator),
    ``totalsegmentator/map_to_binary.py``, ``class_map["total"]`` (read for this table in
    2026; v1 outputs used a different numbering, ``class_map["total_v1"]``: give those a
    ``--label-table``). The runs of vertebrae and ribs are generated below; the test
    ``test_total_classes_match_the_published_map`` pins a sample of labels.
    """
    table: dict[int, str] = {
        1: "spleen", 2: "kidney_right", 3: "kidney_left", 4: "gallbladder", 5: "liver",
        6: "stomach", 7: "pancreas", 8: "adrenal_gland_right", 9: "adrenal_gland_left",
        10: "lung_upper_lobe_left", 11: "lung_lower_lobe_left", 12: "lung_upper_lobe_right",
        13: "lung_middle_lobe_right", 14: "lung_lower_lobe_right", 15: "esophagus",
        16: "trachea", 17: "thyroid_gland", 18: "small_bowel", 19: "duodenum", 20: "colon",
        21: "urinary_bladder", 22: "prostate", 23: "kidney_cyst_left", 24: "kidney_cyst_right",
        25: "sacrum",
        51: "heart", 52: "aorta", 53: "pulmonary_vein", 54: "brachiocephalic_trunk",
        55: "subclavian_artery_right", 56: "subclavian_artery_left",
        57: "common_carotid_artery_right", 58: "common_carotid_artery_left",
        59: "brachiocephalic_vein_left", 60: "brachiocephalic_vein_right",
        61: "atrial_appendage_left", 62: "superior_vena_cava", 63: "inferior_vena_cava",
        64: "portal_vein_and_splenic_vein", 65: "iliac_artery_left", 66: "iliac_artery_right",
        67: "iliac_vena_left", 68: "iliac_vena_right", 69: "humerus_left", 70: "humerus_right",
        71: "scapula_left", 72: "scapula_right", 73: "clavicula_left", 74: "clavicula_right",
        75: "femur_left", 76: "femur_right", 77: "hip_left", 78: "hip_right",
        79: "spinal_cord", 80: "gluteus_maximus_left", 81: "gluteus_maximus_right",
        82: "gluteus_medius_left", 83: "gluteus_medius_right", 84: "gluteus_minimus_left",
        85: "gluteus_minimus_right", 86: "autochthon_left", 87: "autochthon_right",
        88: "iliopsoas_left", 89: "iliopsoas_right", 90: "brain", 91: "skull",
        116: "sternum", 117: "costal_cartilages",
    }  # fmt: skip
    # 26..50: vertebrae S1, L5..L1, T12..T1, C7..C1 (caudal to cranial).
    spine = ["S1"] + [f"L{i}" for i in range(5, 0, -1)] + [f"T{i}" for i in range(12, 0, -1)]
    spine += [f"C{i}" for i in range(7, 0, -1)]
    table.update({26 + k: f"vertebrae_{v}" for k, v in enumerate(spine)})
    # 92..103: left ribs 1..12, 104..115: right ribs 1..12.
    table.update({91 + i: f"rib_left_{i}" for i in range(1, 13)})
    table.update({103 + i: f"rib_right_{i}" for i in range(1, 13)})
    return dict(sorted(table.items()))


#: TotalSegmentator "total" task: label value → structure name (see :func:`_total_classes`).
TOTAL_CLASSES: dict[int, str] = _total_classes()

#: Body masks, in order of preference: the trunk without the arms is what the torso
#: cylinder and the ports need (TotalSegmentator's ``--task body`` writes body_trunc.nii.gz
#: and body.nii.gz; ``skin`` is a Slicer-style name for the same surface).
BODY_NAMES: tuple[str, ...] = ("body_trunc", "body", "skin")

#: Merged structures: scene name → the name prefix of its members (one mesh each group:
#: a scene holds at most 16 organs, and TotalSegmentator has 25 vertebrae and 24 ribs).
GROUPS: dict[str, str] = {"vertebrae": "vertebrae_", "ribs": "rib_"}

#: What lies near a renal approach (the default ``--organs``): the kidneys, the organs
#: and vessels next to them, the bowel a flank port could meet, and the bones that bound
#: the approach (merged, see GROUPS). Missing ones are warnings, not errors.
DEFAULT_ORGANS: tuple[str, ...] = (
    "kidney_right",
    "kidney_left",
    "liver",
    "spleen",
    "aorta",
    "inferior_vena_cava",
    "pancreas",
    "duodenum",
    "colon",
    "vertebrae",
    "ribs",
)

#: Organs the surgeon may push aside (retract), so that the tool crossing one is a warning
#: on the port, not infeasibility (``"displaceable": true``; see docs/imaging.md): the
#: hollow, mobile bowel. Solid organs, vessels and bones are never displaceable.
DISPLACEABLE_ORGANS: frozenset[str] = frozenset({"colon", "small_bowel", "duodenum", "stomach"})

_SEP = re.compile(r"[\s\-]+")


def canonical(name: str) -> str:
    """The name as the scene writes it: stripped, lower case, runs of spaces/hyphens → ``_``."""
    return _SEP.sub("_", str(name).strip()).lower()


def group_members(group: str, names: Iterable[str]) -> list[str]:
    """The names (canonical) that belong to ``group`` (a key of :data:`GROUPS`), sorted."""
    prefix = GROUPS[group]
    return sorted(n for n in names if n.startswith(prefix))


def read_label_table(path: Path) -> dict[int, str]:
    """``--label-table FILE.json``: ``{"1": "kidney_left", ...}`` → {1: "kidney_left", ...}.

    Keys are whole numbers 1..65535 (0 is the background), values non-empty names, no
    name twice. Names are made :func:`canonical`.
    """
    where = f"--label-table {path}"
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"--label-table: file not found: {path}") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(f"{where} is not a readable JSON file: {err}") from None
    if not isinstance(doc, Mapping) or not doc:
        raise InputError(f'{where} must be a JSON object {{"1": "kidney_left", ...}}')
    out: dict[int, str] = {}
    seen: dict[str, int] = {}
    for key, value in doc.items():
        try:
            label = int(key)
        except ValueError:
            raise InputError(f"{where}: key {key!r} is not a label number") from None
        if not 1 <= label <= 65535 or str(label) != key.strip():
            raise InputError(f"{where}: label {key!r} must be a whole number 1..65535")
        if not isinstance(value, str) or not canonical(value):
            raise InputError(f"{where}: label {key} must name a structure, got {value!r}")
        name = canonical(value)
        if name in seen:
            raise InputError(f"{where}: {name!r} is given to labels {seen[name]} and {label}")
        seen[name] = label
        out[label] = name
    return out
