"""Write the KUKA LBR iiwa 14 R820 + Micro-IGES URDF and its low-poly meshes.

Run from the repository root::

    python scripts/build_robot_assets.py            # -> assets/robot/
    python scripts/build_robot_assets.py --out-dir /tmp/robot \
        --k-T-b "1 0 0 0  0 1 0 0  0 0 1 0.01  0 0 0 1"

Outputs (deterministic: two runs give byte-identical files)

* ``assets/robot/kuka_iiwa14_iges.urdf``
* ``assets/robot/meshes/<name>.stl`` (binary STL, vertices in each link's own frame)

Kinematics
----------
The arm follows the classic (standard) DH table of the iiwa 14 R820,
``T_i = Rz(θ_i)·Tz(d_i)·Tx(a_i)·Rx(α_i)`` with all ``a_i = 0``::

    i   d_i [m]  α_i
    1   0.36     -π/2
    2   0        +π/2
    3   0.42     +π/2
    4   0        -π/2
    5   0.40     -π/2
    6   0        +π/2
    7   0.126    0

The URDF frame of ``iiwa_link_i`` is the DH frame i−1 rotated by θ_i about its z
axis (the DH frame i−1 carries joint i's axis as z). Hence joint 1's origin is the
identity, joint i+1's origin relative to link i is ``xyz=(0,0,d_i) rpy=(α_i,0,0)``
and the fixed joint ``iiwa_joint_ee`` puts ``iiwa_flange`` at ``(0,0,d_7)`` in link 7,
i.e. at DH frame 7. At q = 0 the arm is upright along +z and the flange is at
(0, 0, 1.306).

The Micro-IGES is mounted by the fixed joint ``iges_mount`` (flange → ``iges_base``,
the 4×4 transform ``k_T_b``, identity by default). Its rigid shaft runs along +z of
``iges_base`` (0.25 m), followed by the articulated part: roll (z) at 0.250,
elbow 1 (x) at 0.255, elbow 2 (x) at 0.275, wrist (y) at 0.290, jaws (y) at 0.295;
the tool-tip frame ``iges_tip`` sits at 0.300 and is a child of the wrist link, so
the jaws do not move it. Configuration order (nq = nv = 12): iiwa_joint_1..7,
iges_roll, iges_elbow1, iges_elbow2, iges_wrist, iges_jaws.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT_DIR = REPO_ROOT / "assets" / "robot"
URDF_NAME = "kuka_iiwa14_iges.urdf"
ROBOT_NAME = "kuka_iiwa14_iges"

SECTIONS = 24  # circumferential resolution of every cylinder / capsule

# ----------------------------------------------------------------------------- kinematics
# Standard DH table of the KUKA LBR iiwa 14 R820 (a_i = 0 for all i).
DH_D = (0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126)
DH_ALPHA = (-math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, math.pi / 2, 0.0)

IIWA_LIMITS_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
IIWA_VEL_DEG_S = (85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0)
IIWA_EFFORT = (300.0, 300.0, 200.0, 200.0, 100.0, 40.0, 40.0)

SHAFT_LENGTH = 0.25
SHAFT_RADIUS = 0.004
SEGMENT_RADIUS = 0.0035
IGES_VEL_DEG_S = 180.0
IGES_EFFORT = 1.0

# (joint name, child link, position along the straight tool axis [m], axis, limits [deg])
IGES_JOINTS = (
    ("iges_roll", "iges_roll_link", 0.250, (0, 0, 1), (-180.0, 180.0)),
    ("iges_elbow1", "iges_elbow1_link", 0.255, (1, 0, 0), (-80.0, 80.0)),
    ("iges_elbow2", "iges_elbow2_link", 0.275, (1, 0, 0), (-80.0, 80.0)),
    ("iges_wrist", "iges_wrist_link", 0.290, (0, 1, 0), (-80.0, 80.0)),
    ("iges_jaws", "iges_jaw_link", 0.295, (0, 1, 0), (-10.0, 60.0)),
)
IGES_TIP_Z = 0.300  # along the tool axis from iges_base; child of iges_wrist_link

# ----------------------------------------------------------------------------- appearance
COLOURS = {
    "kuka_orange": (0.96, 0.47, 0.0, 1.0),
    "kuka_white_grey": (0.86, 0.86, 0.84, 1.0),
    "kuka_dark_grey": (0.30, 0.30, 0.32, 1.0),
    "steel": (0.66, 0.68, 0.71, 1.0),
    "tool_dark_grey": (0.18, 0.18, 0.20, 1.0),
}


# ----------------------------------------------------------------------------- helpers
def _fmt(x: float) -> str:
    """Shortest text that round-trips to the same double (no '-0', no trailing '.0')."""
    x = float(x)
    if abs(x) < 1e-15:
        x = 0.0
    s = repr(x)
    return s[:-2] if s.endswith(".0") else s


def _vec(v) -> str:
    return " ".join(_fmt(c) for c in v)


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw)·Ry(pitch)·Rx(roll)) of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    pitch = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    if abs(math.cos(pitch)) > 1e-12:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return roll, pitch, yaw


def check_transform(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError("k_T_b must be a finite 4x4 homogeneous transform")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        raise ValueError("k_T_b: the rotation block is not a proper rotation matrix")
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0)):
        raise ValueError("k_T_b: last row must be (0, 0, 0, 1)")
    return T


def _cyl(p0, p1, r, sections=SECTIONS) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=r, segment=[p0, p1], sections=sections)


def _box(extents, centre) -> trimesh.Trimesh:
    T = np.eye(4)
    T[:3, 3] = centre
    return trimesh.creation.box(extents=extents, transform=T)


def _join(*parts: trimesh.Trimesh) -> trimesh.Trimesh:
    """Concatenate closed parts (each part is watertight; overlaps are fine for display)."""
    return trimesh.util.concatenate(list(parts))


# ----------------------------------------------------------------------------- meshes
def build_meshes() -> dict[str, trimesh.Trimesh]:
    """Low-poly meshes, each in its link's own URDF frame.

    Link frames at q = 0 (world): link i's origin is at joint i, z along joint i.
    Joints 2, 4, 6 are horizontal (along ±y world); the others vertical.
    """
    r1 = 0.070  # shoulder/elbow radius
    r2 = 0.065  # forearm radius
    r3 = 0.060  # wrist radius
    h = 0.075  # half length of a horizontal joint housing
    m: dict[str, trimesh.Trimesh] = {}

    # base: a 0.1 m radius cylinder with a thin mounting plate
    m["iiwa_link_0"] = _join(
        _cyl([0, 0, 0], [0, 0, 0.015], 0.115),
        _cyl([0, 0, 0], [0, 0, 0.115], 0.100),
    )
    # link 1: vertical column from the base up to joint 2 (axis = link-1 y at z = 0.36)
    m["iiwa_link_1"] = _join(
        _cyl([0, 0, 0.118], [0, 0, 0.15], 0.095),
        _cyl([0, 0, 0.15], [0, 0, 0.36], r1),
    )
    # link 2: housing of joint 2 (its own z, horizontal) + neck up to joint 3
    # (joint 3's axis is link-2 -y, i.e. world up at q = 0)
    m["iiwa_link_2"] = _join(
        _cyl([0, 0, -h], [0, 0, h], r1),
        _cyl([0, 0, 0], [0, -0.15, 0], r1),
    )
    # link 3: vertical column from the neck of link 2 up to joint 4 (at z = 0.42)
    m["iiwa_link_3"] = _join(
        _cyl([0, 0, 0.15], [0, 0, 0.42], r1),
    )
    # link 4: housing of joint 4 + neck up to joint 5 (axis = link-4 +y, world up at q = 0)
    m["iiwa_link_4"] = _join(
        _cyl([0, 0, -h], [0, 0, h], r1),
        _cyl([0, 0, 0], [0, 0.15, 0], r2),
    )
    # link 5: forearm column up to joint 6 (at z = 0.40)
    m["iiwa_link_5"] = _join(
        _cyl([0, 0, 0.15], [0, 0, 0.33], r2),
        _cyl([0, 0, 0.33], [0, 0, 0.40], r3),
    )
    # link 6: wrist housing of joint 6 + short neck to joint 7 (axis = link-6 -y)
    m["iiwa_link_6"] = _join(
        _cyl([0, 0, -0.065], [0, 0, 0.065], r3),
        _cyl([0, 0, 0], [0, -0.075, 0], r3),
    )
    # link 7: last wrist body up to the flange (z = 0.126)
    m["iiwa_link_7"] = _join(
        _cyl([0, 0, 0.075], [0, 0, 0.11], 0.052),
    )
    # flange: the media flange disc, just below the flange frame
    m["iiwa_flange"] = _join(
        _cyl([0, 0, -0.016], [0, 0, 0.0], 0.040),
    )

    # --- Micro-IGES ---------------------------------------------------------------------
    # iges_base: shaft along +z (0 .. 0.25) with a small clamp hub at the flange
    m["iges_base"] = _join(
        _cyl([0, 0, 0], [0, 0, 0.022], 0.012),
        _cyl([0, 0, 0], [0, 0, SHAFT_LENGTH], SHAFT_RADIUS),
    )
    # motor pack (visual only): beside the flange, off the shaft axis, with a bracket
    m["iges_motor_pack"] = _join(
        _box([0.080, 0.030, 0.008], [0.050, 0.0, 0.004]),
        _box([0.045, 0.060, 0.110], [0.0875, 0.0, 0.055]),
    )
    # articulated part: segments of radius 3.5 mm between consecutive joints
    z = [j[2] for j in IGES_JOINTS]
    rs = SEGMENT_RADIUS
    m["iges_roll_link"] = _join(_cyl([0, 0, 0], [0, 0, z[1] - z[0]], rs))
    m["iges_elbow1_link"] = _join(
        _cyl([-rs, 0, 0], [rs, 0, 0], 0.0025),  # hinge pin along x
        _cyl([0, 0, 0], [0, 0, z[2] - z[1]], rs),
    )
    m["iges_elbow2_link"] = _join(
        _cyl([-rs, 0, 0], [rs, 0, 0], 0.0025),
        _cyl([0, 0, 0], [0, 0, z[3] - z[2]], rs),
    )
    jaw = IGES_TIP_Z - z[4]  # the jaws end at the tip frame
    # wrist link: hinge + short body up to the jaw hinge, with the fixed (lower) jaw
    m["iges_wrist_link"] = _join(
        _cyl([0, -rs, 0], [0, rs, 0], 0.0025),  # hinge pin along y
        _cyl([0, 0, 0], [0, 0, z[4] - z[3]], rs),
        _box([0.0015, 0.004, jaw], [-0.0012, 0.0, z[4] - z[3] + 0.5 * jaw]),
    )
    # moving jaw, hinged about y at the jaw joint; opens towards +x
    m["iges_jaw_link"] = _join(
        _cyl([0, -0.002, 0], [0, 0.002, 0], 0.0015),
        _box([0.0015, 0.004, jaw], [0.0012, 0.0, 0.5 * jaw]),
    )
    return m


# ----------------------------------------------------------------------------- URDF
@dataclass
class Link:
    name: str
    mass: float | None  # None: no <inertial>
    visuals: list[tuple[str, str]] = field(default_factory=list)  # (mesh name, colour)


@dataclass
class Joint:
    name: str
    kind: str  # "revolute" | "fixed"
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0
    effort: float = 0.0


LINK_MASSES = {  # kg, roughly the iiwa 14 R820 datasheet distribution (~30 kg arm)
    "iiwa_link_0": 5.0,
    "iiwa_link_1": 4.0,
    "iiwa_link_2": 4.0,
    "iiwa_link_3": 3.0,
    "iiwa_link_4": 2.7,
    "iiwa_link_5": 1.7,
    "iiwa_link_6": 1.8,
    "iiwa_link_7": 0.3,
    "iiwa_flange": 0.05,
    "iges_base": 0.6,  # shaft + motor pack
    "iges_roll_link": 0.002,
    "iges_elbow1_link": 0.004,
    "iges_elbow2_link": 0.003,
    "iges_wrist_link": 0.002,
    "iges_jaw_link": 0.001,
}

LINK_COLOURS = {
    "iiwa_link_0": "kuka_dark_grey",
    "iiwa_link_1": "kuka_orange",
    "iiwa_link_2": "kuka_white_grey",
    "iiwa_link_3": "kuka_orange",
    "iiwa_link_4": "kuka_white_grey",
    "iiwa_link_5": "kuka_orange",
    "iiwa_link_6": "kuka_white_grey",
    "iiwa_link_7": "kuka_orange",
    "iiwa_flange": "kuka_dark_grey",
    "iges_base": "steel",
    "iges_roll_link": "steel",
    "iges_elbow1_link": "tool_dark_grey",
    "iges_elbow2_link": "steel",
    "iges_wrist_link": "tool_dark_grey",
    "iges_jaw_link": "steel",
}


def build_structure(k_T_b: np.ndarray | None = None) -> tuple[list[Link], list[Joint]]:
    T = check_transform(np.eye(4) if k_T_b is None else k_T_b)
    links = [Link(name, LINK_MASSES[name], [(name, LINK_COLOURS[name])]) for name in LINK_MASSES]
    by_name = {lk.name: lk for lk in links}
    by_name["iges_base"].visuals.append(("iges_motor_pack", "tool_dark_grey"))
    links.append(Link("iges_tip", None, []))

    joints: list[Joint] = []
    for i in range(7):  # joint i+1 from link i
        if i == 0:
            xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            xyz, rpy = (0.0, 0.0, DH_D[i - 1]), (DH_ALPHA[i - 1], 0.0, 0.0)
        lim = math.radians(IIWA_LIMITS_DEG[i])
        joints.append(
            Joint(
                f"iiwa_joint_{i + 1}",
                "revolute",
                f"iiwa_link_{i}",
                f"iiwa_link_{i + 1}",
                xyz,
                rpy,
                (0.0, 0.0, 1.0),
                -lim,
                lim,
                math.radians(IIWA_VEL_DEG_S[i]),
                IIWA_EFFORT[i],
            )
        )
    # DH_ALPHA[6] == 0, so the flange frame is DH frame 7
    joints.append(
        Joint("iiwa_joint_ee", "fixed", "iiwa_link_7", "iiwa_flange", (0.0, 0.0, DH_D[6]))
    )
    joints.append(
        Joint(
            "iges_mount",
            "fixed",
            "iiwa_flange",
            "iges_base",
            tuple(T[:3, 3]),
            rpy_from_matrix(T[:3, :3]),
        )
    )
    parent, z_prev = "iges_base", 0.0
    for name, child, z, axis, (lo, hi) in IGES_JOINTS:
        joints.append(
            Joint(
                name,
                "revolute",
                parent,
                child,
                (0.0, 0.0, round(z - z_prev, 12)),
                (0.0, 0.0, 0.0),
                tuple(float(a) for a in axis),
                math.radians(lo),
                math.radians(hi),
                math.radians(IGES_VEL_DEG_S),
                IGES_EFFORT,
            )
        )
        parent, z_prev = child, z
    z_wrist = IGES_JOINTS[3][2]
    joints.append(
        Joint(
            "iges_tip_joint",
            "fixed",
            "iges_wrist_link",
            "iges_tip",
            (0, 0, round(IGES_TIP_Z - z_wrist, 12)),
        )
    )
    return links, joints


def _inertial_xml(mesh: trimesh.Trimesh, mass: float) -> list[str]:
    """Inertia of the (uniform-density) mesh scaled to `mass`, about its centre of mass."""
    vol = float(mesh.volume)
    com = mesh.center_mass
    I = mesh.moment_inertia * (mass / vol)  # about the COM, link axes
    I = np.where(np.abs(I) < 1e-9 * np.max(np.abs(np.diag(I))), 0.0, I)  # drop round-off
    return [
        "    <inertial>",
        f'      <origin xyz="{_vec(np.round(com, 6))}" rpy="0 0 0"/>',
        f'      <mass value="{_fmt(mass)}"/>',
        f'      <inertia ixx="{I[0, 0]:.6g}" ixy="{I[0, 1] + 0.0:.6g}" ixz="{I[0, 2] + 0.0:.6g}" '
        f'iyy="{I[1, 1]:.6g}" iyz="{I[1, 2] + 0.0:.6g}" izz="{I[2, 2]:.6g}"/>',
        "    </inertial>",
    ]


def build_urdf(meshes: dict[str, trimesh.Trimesh], k_T_b: np.ndarray | None = None) -> str:
    links, joints = build_structure(k_T_b)
    out = [
        '<?xml version="1.0" encoding="utf-8"?>',
        "<!-- Generated by scripts/build_robot_assets.py: do not edit by hand. -->",
        "<!-- KUKA LBR iiwa 14 R820 (classic DH, see the script) + Micro-IGES tool. -->",
        f'<robot name="{ROBOT_NAME}">',
    ]
    for cname, rgba in COLOURS.items():
        out.append(f'  <material name="{cname}"><color rgba="{_vec(rgba)}"/></material>')
    for lk in links:
        out.append(f'  <link name="{lk.name}">')
        for mesh_name, colour in lk.visuals:
            out += [
                "    <visual>",
                '      <origin xyz="0 0 0" rpy="0 0 0"/>',
                f'      <geometry><mesh filename="meshes/{mesh_name}.stl"/></geometry>',
                f'      <material name="{colour}"><color rgba="{_vec(COLOURS[colour])}"/>'
                "</material>",
                "    </visual>",
            ]
        if lk.mass is not None:
            body = meshes[lk.name]
            if lk.name == "iges_base":
                body = _join(body, meshes["iges_motor_pack"])
            out += _inertial_xml(body, lk.mass)
        out.append("  </link>")
    for jt in joints:
        out += [
            f'  <joint name="{jt.name}" type="{jt.kind}">',
            f'    <parent link="{jt.parent}"/>',
            f'    <child link="{jt.child}"/>',
            f'    <origin xyz="{_vec(jt.xyz)}" rpy="{_vec(jt.rpy)}"/>',
        ]
        if jt.kind == "revolute":
            out += [
                f'    <axis xyz="{_vec(jt.axis)}"/>',
                f'    <limit lower="{_fmt(jt.lower)}" upper="{_fmt(jt.upper)}" '
                f'effort="{_fmt(jt.effort)}" velocity="{_fmt(jt.velocity)}"/>',
            ]
        out.append("  </joint>")
    out.append("</robot>")
    return "\n".join(out) + "\n"


def write_assets(out_dir: Path = DEFAULT_OUT_DIR, k_T_b: np.ndarray | None = None) -> list[Path]:
    """Write the URDF and meshes into `out_dir`; return the written paths."""
    out_dir = Path(out_dir)
    mesh_dir = out_dir / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    meshes = build_meshes()
    written = []
    for name in sorted(meshes):
        path = mesh_dir / f"{name}.stl"
        path.write_bytes(trimesh.exchange.stl.export_stl(meshes[name]))
        written.append(path)
    urdf = out_dir / URDF_NAME
    urdf.write_text(build_urdf(meshes, k_T_b), encoding="utf-8")
    written.append(urdf)
    return written


def _parse_transform(text: str) -> np.ndarray:
    vals = [float(v) for v in text.replace(",", " ").split()]
    if len(vals) != 16:
        raise argparse.ArgumentTypeError("--k-T-b needs 16 numbers (row-major 4x4)")
    return np.array(vals).reshape(4, 4)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT_DIR, help="default: assets/robot")
    ap.add_argument(
        "--k-T-b",
        type=_parse_transform,
        default=None,
        help="flange -> iges_base transform, 16 numbers row-major (default: identity)",
    )
    args = ap.parse_args(argv)
    paths = write_assets(args.out_dir, args.k_T_b)
    total = sum(p.stat().st_size for p in paths if p.suffix == ".stl")
    for p in paths:
        print(p)
    print(f"meshes: {total / 1024:.1f} KiB total")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
