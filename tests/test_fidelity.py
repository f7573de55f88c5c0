"""Primitive WidowX 200 vs the published Interbotix URDF (skipped where the reference is absent)."""

from pathlib import Path

import pytest

REF = Path("/work/shared/reference/wx200/wx200_gripper.urdf")


def test_primitive_arm_matches_reference_urdf():
    if not REF.is_file():
        pytest.skip(f"reference description not available at {REF}")
    from experiments.fidelity import evaluate

    res = evaluate(REF, poses=3, samples=20_000, seed=0)
    assert res["fk_max_frame_error_m"] < 1e-6
    assert res["chamfer_l1_m"]["max"] <= 0.01
    assert set(res["chamfer_l1_per_link_m"]) == {
        "base_link",
        "shoulder_link",
        "upper_arm_link",
        "forearm_link",
        "wrist_link",
        "gripper_link",
    }


def test_missing_urdf_is_a_clear_error(tmp_path):
    from experiments.fidelity import load_urdf

    with pytest.raises(FileNotFoundError, match="URDF not found"):
        load_urdf(tmp_path / "nope.urdf")
