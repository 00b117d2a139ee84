"""The UR5's DH kinematics agree with the URDF built from them; assets never touch the source tree."""

import numpy as np
import pytest

from labkit import assets, kinematics
from labkit.env import PutInEnv


def test_forward_kinematics_matches_the_urdf_in_pybullet():
    import pybullet as p

    env = PutInEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(kinematics.JOINT_LIMITS_RAD[:, 0], kinematics.JOINT_LIMITS_RAD[:, 1])
        for j, angle in enumerate(q):
            p.resetJointState(env._robot, j, angle, physicsClientId=env._client)
        pos, quat = env.tip_pose()
        pose = kinematics.forward_kinematics(q)
        assert np.allclose(pos, pose[:3, 3], atol=1e-5)  # the URDF holds 6 significant digits
        assert np.allclose(kinematics.quat_to_matrix(quat), pose[:3, :3], atol=1e-5)
    env.close()


def test_home_pose_points_the_tip_down_behind_the_top_view():
    pose = kinematics.forward_kinematics(kinematics.HOME_JOINTS_RAD)
    assert np.allclose(pose[:3, 3], [0.2, 0.0, 0.45], atol=0.01)
    assert np.allclose(pose[:3, 2], [0, 0, -1], atol=1e-3)


def test_ik_reaches_the_placement_zone_and_reports_unreachable_poses():
    from labkit.env import DOWN_QUAT_XYZW, PLACEMENT_ZONE_M

    rng = np.random.default_rng(1)
    for _ in range(50):
        target = np.append(rng.uniform(PLACEMENT_ZONE_M[:, 0], PLACEMENT_ZONE_M[:, 1]), rng.uniform(0.0, 0.3))
        result = kinematics.inverse_kinematics(target, DOWN_QUAT_XYZW)
        assert result.pos_error_m < 1e-4 and result.rot_error_rad < 1e-3
        lo, hi = kinematics.JOINT_LIMITS_RAD[:, 0], kinematics.JOINT_LIMITS_RAD[:, 1]
        assert np.all(result.joints >= lo) and np.all(result.joints <= hi)
    far = kinematics.inverse_kinematics(np.array([1.5, 0.0, 0.2]), DOWN_QUAT_XYZW)
    assert far.pos_error_m > 0.3 and far.iterations <= 100


def test_assets_go_to_the_cache_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("LABKIT_CACHE", str(tmp_path))
    monkeypatch.setattr(assets, "_LIBRARY", None)
    lib = assets.asset_library()
    assert lib.folder.is_relative_to(tmp_path / "assets")
    assert lib.robot_urdf.exists() and lib.table_urdf.exists()
    for color, shape in [("cyan", "star"), ("pink", "pan"), ("red", "L-shaped block")]:
        assert lib.item_urdf(color, shape).exists()
    assert not any(f.name.startswith(".") for f in lib.folder.iterdir()), "no temp files left behind"
    monkeypatch.setattr(assets, "_LIBRARY", None)


@pytest.mark.parametrize("obj", ["block", "L-shaped block", "round", "star", "flower"])
def test_every_object_fits_every_container(obj):
    info = assets._build()[1]
    for container in ["bowl", "box", "pan", "frame", "pallet"]:
        hx, hy = info[container].inner_half_extent_m
        assert info[obj].radius_m < min(hx, hy), (obj, container)
