"""The KUKA iiwa 14 + Micro-IGES URDF: kinematics against an independent DH model.

The DH table below is written from the iiwa 14 R820's public geometry (classic DH,
T_i = Rz(θ_i)·Tz(d_i)·Tx(a_i)·Rx(α_i), a_i = 0), independently of the URDF generator.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

REPO = Path(__file__).resolve().parents[1]
ROBOT_DIR = REPO / "assets" / "robot"
URDF = ROBOT_DIR / "kuka_iiwa14_iges.urdf"
SEED = int(os.environ.get("PORTOPT_TEST_SEED", "20240613"))

# classic DH table of the KUKA LBR iiwa 14 R820: (d_i [m], α_i [rad]), a_i = 0
DH_TABLE = [
    (0.36, -np.pi / 2),
    (0.0, np.pi / 2),
    (0.42, np.pi / 2),
    (0.0, -np.pi / 2),
    (0.40, -np.pi / 2),
    (0.0, np.pi / 2),
    (0.126, 0.0),
]

JOINT_NAMES = [f"iiwa_joint_{i}" for i in range(1, 8)] + [
    "iges_roll",
    "iges_elbow1",
    "iges_elbow2",
    "iges_wrist",
    "iges_jaws",
]
LIMITS_DEG = [
    (-170, 170),
    (-120, 120),
    (-170, 170),
    (-120, 120),
    (-170, 170),
    (-120, 120),
    (-175, 175),
    (-180, 180),
    (-80, 80),
    (-80, 80),
    (-80, 80),
    (-10, 60),
]
VEL_DEG_S = [85, 85, 100, 75, 130, 135, 135, 180, 180, 180, 180, 180]


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Rz(θ)·Tz(d)·Tx(a)·Rx(α) as a 4×4 matrix."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_flange(q_arm: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    for theta, (d, alpha) in zip(q_arm, DH_TABLE, strict=True):
        T = T @ dh_transform(theta, d, 0.0, alpha)
    return T


@pytest.fixture(scope="module")
def model() -> pin.Model:
    return pin.buildModelFromUrdf(str(URDF))


def frame_placement(model: pin.Model, q: np.ndarray, frame: str) -> pin.SE3:
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[model.getFrameId(frame)].copy()


def random_configs(model: pin.Model, n: int, seed: int) -> list[np.ndarray]:
    print(f"random configurations: seed = {seed}")
    rng = np.random.default_rng(seed)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    return [rng.uniform(lo, hi) for _ in range(n)]


def test_dh_table_sanity() -> None:
    """The test's own DH model: upright arm, flange at (0, 0, 1.306) at q = 0."""
    T = dh_flange(np.zeros(7))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 1.306], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_flange_matches_independent_dh(model: pin.Model) -> None:
    configs = [np.zeros(model.nq)] + random_configs(model, 50, SEED)
    for k, q in enumerate(configs):
        T_ref = dh_flange(q[:7])
        M = frame_placement(model, q, "iiwa_flange")
        pos_err = np.max(np.abs(M.translation - T_ref[:3, 3]))
        rot_err = np.max(np.abs(M.rotation - T_ref[:3, :3]))
        assert pos_err < 1e-9, f"config {k} (seed {SEED}): flange position off by {pos_err:.3g} m"
        assert rot_err < 1e-9, f"config {k} (seed {SEED}): flange rotation off by {rot_err:.3g}"


def test_zero_configuration(model: pin.Model) -> None:
    q0 = np.zeros(model.nq)
    flange = frame_placement(model, q0, "iiwa_flange")
    tip = frame_placement(model, q0, "iges_tip")
    np.testing.assert_allclose(flange.translation, [0.0, 0.0, 1.306], atol=1e-12)
    np.testing.assert_allclose(tip.translation, [0.0, 0.0, 1.606], atol=1e-12)
    np.testing.assert_allclose(tip.rotation[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(tip.rotation, np.eye(3), atol=1e-12)
    # the IGES joints sit at 0.250, 0.255, 0.275, 0.290, 0.295 along the tool axis
    data = model.createData()
    pin.forwardKinematics(model, data, q0)
    z_joints = [data.oMi[model.getJointId(n)].translation[2] - 1.306 for n in JOINT_NAMES[7:]]
    np.testing.assert_allclose(z_joints, [0.250, 0.255, 0.275, 0.290, 0.295], atol=1e-12)


def test_tip_is_unaffected_by_jaws(model: pin.Model) -> None:
    jaw_lo, jaw_hi = model.lowerPositionLimit[11], model.upperPositionLimit[11]
    for q in random_configs(model, 10, SEED + 1):
        q_a, q_b = q.copy(), q.copy()
        q_a[11], q_b[11] = jaw_lo, jaw_hi
        tip_a = frame_placement(model, q_a, "iges_tip")
        tip_b = frame_placement(model, q_b, "iges_tip")
        np.testing.assert_allclose(tip_a.homogeneous, tip_b.homogeneous, atol=1e-12)
        # ... while the jaw itself does move (so the check above means something)
        jaw_a = frame_placement(model, q_a, "iges_jaw_link")
        jaw_b = frame_placement(model, q_b, "iges_jaw_link")
        assert np.max(np.abs(jaw_a.rotation - jaw_b.rotation)) > 0.1


def test_model_layout_and_limits(model: pin.Model) -> None:
    assert model.nq == 12
    assert model.nv == 12
    assert list(model.names)[1:] == JOINT_NAMES
    lo = np.radians([lim[0] for lim in LIMITS_DEG])
    hi = np.radians([lim[1] for lim in LIMITS_DEG])
    np.testing.assert_allclose(model.lowerPositionLimit, lo, atol=1e-12)
    np.testing.assert_allclose(model.upperPositionLimit, hi, atol=1e-12)
    np.testing.assert_allclose(model.velocityLimit, np.radians(VEL_DEG_S), atol=1e-12)
    kinds = [model.joints[i].shortname() for i in range(1, model.njoints)]
    assert kinds == ["JointModelRZ"] * 8 + ["JointModelRX"] * 2 + ["JointModelRY"] * 2
    for name in ["iiwa_flange", "iges_base", "iges_tip"]:
        assert model.existFrame(name), name


def test_frame_jacobian_matches_finite_differences(model: pin.Model) -> None:
    data = model.createData()
    fid = model.getFrameId("iges_tip")
    h = 1e-6
    for k, q in enumerate(random_configs(model, 10, SEED + 2)):
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        J2 = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(J, J2, atol=1e-12)
        J_fd = np.zeros((6, model.nv))
        for i in range(model.nv):
            dq = np.zeros(model.nv)
            dq[i] = h
            Mp = frame_placement(model, q + dq, "iges_tip")
            Mm = frame_placement(model, q - dq, "iges_tip")
            J_fd[:3, i] = (Mp.translation - Mm.translation) / (2 * h)
            J_fd[3:, i] = pin.log3(Mp.rotation @ Mm.rotation.T) / (2 * h)
        err = np.max(np.abs(J2 - J_fd))
        assert err < 1e-6, f"config {k} (seed {SEED + 2}): Jacobian off by {err:.3g}"


def test_visual_meshes_load(model: pin.Model) -> None:
    geom = pin.buildGeomFromUrdf(
        model, str(URDF), pin.GeometryType.VISUAL, package_dirs=[str(ROBOT_DIR)]
    )
    names = {obj.name.rsplit("_", 1)[0] for obj in geom.geometryObjects}
    expected = {f"iiwa_link_{i}" for i in range(8)} | {
        "iiwa_flange",
        "iges_base",
        "iges_roll_link",
        "iges_elbow1_link",
        "iges_elbow2_link",
        "iges_wrist_link",
        "iges_jaw_link",
    }
    assert expected <= names
    for obj in geom.geometryObjects:
        path = Path(obj.meshPath)
        assert path.is_file(), obj.meshPath
        assert path.resolve().parent == (ROBOT_DIR / "meshes").resolve()
    stls = list((ROBOT_DIR / "meshes").glob("*.stl"))
    assert sum(p.stat().st_size for p in stls) < 1.5e6


def test_meshes_are_closed_and_posed_in_link_frames() -> None:
    trimesh = pytest.importorskip("trimesh")
    for name in ["iiwa_link_0", "iiwa_link_3", "iges_base", "iges_wrist_link"]:
        mesh = trimesh.load(ROBOT_DIR / "meshes" / f"{name}.stl")
        assert mesh.is_watertight, name
    # link 3's column runs along its own z axis up to joint 4 at z = 0.42
    b = trimesh.load(ROBOT_DIR / "meshes" / "iiwa_link_3.stl").bounds
    assert abs(b[1, 2] - 0.42) < 1e-6 and abs(b[0, 0] + b[1, 0]) < 1e-6
    # the shaft reaches the roll joint at z = 0.25 of iges_base, radius 4 mm
    b = trimesh.load(ROBOT_DIR / "meshes" / "iges_base.stl").bounds
    assert abs(b[1, 2] - 0.25) < 1e-6


def _load_builder():
    spec = importlib.util.spec_from_file_location(
        "build_robot_assets", REPO / "scripts" / "build_robot_assets.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


def test_committed_assets_are_up_to_date(tmp_path: Path) -> None:
    builder = _load_builder()
    written = builder.write_assets(tmp_path)
    assert written
    for path in written:
        committed = ROBOT_DIR / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} missing: run scripts/build_robot_assets.py"
        assert committed.read_bytes() == path.read_bytes(), (
            f"{committed} is stale: run python scripts/build_robot_assets.py"
        )


def test_tool_mount_transform_is_honoured(tmp_path: Path) -> None:
    builder = _load_builder()
    k_T_b = pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 1.1), np.array([0.01, -0.02, 0.03]))
    builder.write_assets(tmp_path, k_T_b.homogeneous)
    m = pin.buildModelFromUrdf(str(tmp_path / builder.URDF_NAME))
    q = random_configs(m, 1, SEED + 3)[0]
    flange = frame_placement(m, q, "iiwa_flange")
    base = frame_placement(m, q, "iges_base")
    np.testing.assert_allclose((flange.inverse() * base).homogeneous, k_T_b.homogeneous, atol=1e-9)
    with pytest.raises(ValueError):
        builder.write_assets(tmp_path, np.diag([2.0, 1.0, 1.0, 1.0]))
