"""Retargeting: NAO kinematics vs pybullet, IK accuracy, joint limits, gaps, body-scale estimation,
and the measured hand error on the real MSR Action3D arm gestures."""

from __future__ import annotations

import json

import numpy as np
import pybullet
import pytest

from robot_bridge import kinematics as kin
from robot_bridge import retarget as rt
from tests.shared_data import MSR_PATH

ARMS = ((1, kin.LEFT), (-1, kin.RIGHT))


def _arm_q(q: np.ndarray, arm: kin.ArmGeometry) -> np.ndarray:
    return q[..., arm.joint_slice.start : arm.joint_slice.start + 4]


def test_shipped_urdf_is_the_generated_one() -> None:
    assert kin.urdf_path().read_text() == kin.nao_urdf()


def test_forward_kinematics_matches_pybullet_on_the_urdf() -> None:
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(kin.urdf_path()), useFixedBase=True, physicsClientId=client)
        info = [
            pybullet.getJointInfo(body, i, physicsClientId=client)
            for i in range(pybullet.getNumJoints(body, physicsClientId=client))
        ]
        joint = {i[1].decode(): i[0] for i in info}
        link = {i[12].decode(): i[0] for i in info}
        assert set(kin.JOINT_NAMES) <= set(joint)
        for name in kin.JOINT_NAMES:  # limits in the URDF are the documented ones
            i = pybullet.getJointInfo(body, joint[name], physicsClientId=client)
            assert i[8] == pytest.approx(kin.JOINT_LIMITS[name][0], abs=1e-5)
            assert i[9] == pytest.approx(kin.JOINT_LIMITS[name][1], abs=1e-5)
        rng = np.random.default_rng(1)
        for arm in (kin.LEFT, kin.RIGHT):
            for _ in range(5):
                q = rng.uniform(arm.lower_rad, arm.upper_rad)
                for suffix, v in zip(
                    ("ShoulderPitch", "ShoulderRoll", "ElbowYaw", "ElbowRoll"), q, strict=True
                ):
                    pybullet.resetJointState(
                        body, joint[arm.prefix + suffix], float(v), physicsClientId=client
                    )
                elbow, hand = kin.arm_forward_kinematics(arm, q)
                pe = pybullet.getLinkState(
                    body,
                    link[f"{arm.prefix}Elbow"],
                    computeForwardKinematics=True,
                    physicsClientId=client,
                )[4]
                ph = pybullet.getLinkState(
                    body,
                    link[f"{arm.prefix.lower()}_gripper"],
                    computeForwardKinematics=True,
                    physicsClientId=client,
                )[4]
                np.testing.assert_allclose(pe, elbow, atol=1e-6)
                np.testing.assert_allclose(ph, hand, atol=1e-6)
    finally:
        pybullet.disconnect(physicsClientId=client)


def test_ik_recovers_reachable_hand_targets() -> None:
    rng = np.random.default_rng(2)
    for _side, arm in ARMS:
        # Stay a little inside the limits so the target is reachable by construction.
        margin = 0.1
        q_true = rng.uniform(arm.lower_rad + margin, arm.upper_rad - margin, size=(300, 4))
        elbow, hand = kin.arm_forward_kinematics(arm, q_true)
        targets = rt.ArmTargets(hand, elbow, hand, np.zeros(len(hand), bool))
        q = rt.solve_arm_ik(arm, targets)
        assert (q >= arm.lower_rad - 1e-9).all() and (q <= arm.upper_rad + 1e-9).all()
        err = rt.hand_errors_m(arm, q, targets)
        assert np.median(err) < 1e-4
        assert np.percentile(err, 95) < 2e-3


def _synthetic_person(
    n: int, *, half_shoulder_m: float, upper_m: float, forearm_m: float, seed: int
) -> np.ndarray:
    """Random arm motion of a person with known proportions, in the body frame."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, 12))
    t = np.linspace(0, 6 * np.pi, n)
    for side, (h, e) in ((1, (0, 3)), (-1, (6, 9))):
        shoulder = np.array([side * half_shoulder_m, 0.0, 0.0])
        # Upper arm swings between hanging down and forward/sideways; the forearm bends.
        az = 0.6 * np.sin(t + rng.uniform(0, 3)) + side * 0.3
        el = -1.2 + 0.9 * np.sin(0.7 * t + rng.uniform(0, 3))
        d_upper = np.stack([np.sin(az) * np.cos(el) * side, np.cos(az) * np.cos(el), np.sin(el)], 1)
        d_upper = d_upper / np.linalg.norm(d_upper, axis=1, keepdims=True)
        elbow = shoulder + upper_m * d_upper
        d_fore = d_upper + np.stack([0 * t, 0.8 + 0.5 * np.sin(1.3 * t), 0.3 + 0 * t], 1)
        d_fore /= np.linalg.norm(d_fore, axis=1, keepdims=True)
        frames[:, e : e + 3] = elbow
        frames[:, h : h + 3] = elbow + forearm_m * d_fore
    return frames + rng.normal(0, 0.004, frames.shape)  # tracker jitter


def test_body_scale_is_estimated_from_the_stream() -> None:
    for half, upper, fore, seed in ((0.19, 0.29, 0.34, 3), (0.13, 0.20, 0.24, 4)):  # adult, child
        frames = _synthetic_person(
            400, half_shoulder_m=half, upper_m=upper, forearm_m=fore, seed=seed
        )
        s = rt.estimate_body_scale(frames)
        assert s.half_shoulder_width_m == pytest.approx(half, abs=0.02)
        assert s.upper_arm_m == pytest.approx(upper, abs=0.02)
        assert s.forearm_m == pytest.approx(fore, abs=0.01)
        assert s.arm_length_m == pytest.approx(upper + fore, rel=0.05)


def test_out_of_reach_targets_are_clamped_and_reported() -> None:
    frames = _synthetic_person(60, half_shoulder_m=0.19, upper_m=0.29, forearm_m=0.34, seed=5)
    scale = rt.estimate_body_scale(frames)
    frames[20:30, 6:9] = frames[20:30, 9:12] + np.array([-1.5, 0.5, 0.0])  # right hand 1.5 m out
    q, report = rt.retarget_trajectory(frames, rate_hz=20.0, scale=scale, smoothing_cutoff_hz=100)
    assert report.n_reach_clamped >= 10
    assert (q >= kin.LOWER_RAD - 1e-9).all() and (q <= kin.UPPER_RAD + 1e-9).all()
    # The clamped hand sits on NAO's reach shell, pointing the way the target points.
    _, hand = kin.arm_forward_kinematics(kin.RIGHT, _arm_q(q[25], kin.RIGHT))
    d = hand - kin.RIGHT.shoulder_torso_m
    assert np.linalg.norm(d) > 0.9 * kin.NAO_ARM_LENGTH_M
    assert d[1] < -0.1  # out to the robot's right side (human -x = robot -y)


def test_lost_frames_hold_the_last_pose() -> None:
    frames = _synthetic_person(80, half_shoulder_m=0.19, upper_m=0.29, forearm_m=0.34, seed=6)
    frames[30:45, 0:6] = np.nan  # left arm lost
    frames[50] = np.nan  # whole frame lost
    q, report = rt.retarget_trajectory(frames, rate_hz=20.0)
    assert report.n_lost_frames == 16
    assert np.isfinite(q).all()
    left = _arm_q(q, kin.LEFT)
    np.testing.assert_allclose(left[30:45], np.repeat(left[29:30], 15, axis=0), atol=0.05)
    assert not np.allclose(_arm_q(q, kin.RIGHT)[30], _arm_q(q, kin.RIGHT)[44])  # right arm moved


def test_stream_retargeter_holds_through_gaps_and_smooths_jitter() -> None:
    rng = np.random.default_rng(7)
    s = rt.StreamRetargeter()
    pose = _synthetic_person(1, half_shoulder_m=0.19, upper_m=0.29, forearm_m=0.34, seed=8)[0]
    outs = []
    for i in range(120):
        noisy = pose + rng.normal(0, 0.01, 12)
        outs.append(s.update(noisy, t_s=i / 20).positions_rad)
    held = s.update(np.full(12, np.nan), t_s=6.0)
    assert held.arms_tracked == (False, False)
    np.testing.assert_array_equal(held.positions_rad, outs[-1])
    # Jitter: smoothed joint noise is below the raw per-frame IK noise.
    raw = [
        rt.retarget_trajectory((pose + rng.normal(0, 0.01, 12))[None], rate_hz=20.0, scale=s.scale)[
            0
        ][0]
        for _ in range(60)
    ]
    assert np.std(np.array(outs[60:]), axis=0).max() < 0.6 * np.std(np.array(raw), axis=0).max()


def test_one_euro_filter_follows_fast_motion_with_little_lag() -> None:
    f = rt.OneEuroFilter(min_cutoff_hz=4.0, beta=30.0)  # StreamRetargeter's defaults
    t = np.arange(0, 3, 0.05)
    x = 0.3 * np.sin(2 * np.pi * 1.0 * t)  # a 1 Hz wave, 0.3 m amplitude
    y = np.array([f(np.array([v]), t_s=ti)[0] for v, ti in zip(x, t, strict=True)])
    lags = range(0, 6)
    best = min(lags, key=lambda k: np.mean((y[20 + k :] - x[20 : len(x) - k]) ** 2))
    assert best <= 1  # at most one 50 ms frame behind


@pytest.mark.skipif(not MSR_PATH.exists(), reason="shared MSR gestures not available")
def test_retargeting_error_on_msr_gestures_is_bounded() -> None:
    doc = json.loads(MSR_PATH.read_text())
    gestures = doc["gestures"][::8]  # every 8th: all 13 classes, 46 takes
    errors = []
    for g in gestures:
        frames = np.array(g["frames"], dtype=np.float64)
        q, report = rt.retarget_trajectory(frames, rate_hz=g["rate_hz"])
        assert (q >= kin.LOWER_RAD - 1e-9).all() and (q <= kin.UPPER_RAD + 1e-9).all()
        for side, arm in ARMS:
            targets = rt.arm_targets(frames, report.scale, side)
            errors.append(rt.hand_errors_m(arm, _arm_q(q, arm), targets))
    err = np.concatenate(errors)
    # Measured over all 364 takes (benchmarks/bench_bridge.py): median ~0.2 mm... ~3 mm with
    # smoothing, p95 ~5 cm (side boxing across the body and throws behind the head exceed NAO's
    # shoulder limits). Bounds leave a margin, not a free pass.
    assert np.median(err) < 0.01
    assert np.percentile(err, 95) < 0.08


def test_jacobian_cross_products_equal_numpys() -> None:
    rng = np.random.default_rng(7)
    for sa, sb in [((50, 3), (50, 3)), ((50, 3), (3,)), ((3,), (50, 3))]:
        a, b = rng.normal(size=sa), rng.normal(size=sb)
        np.testing.assert_array_equal(kin._cross(a, b), np.cross(a, b))
