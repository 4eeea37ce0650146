"""Radar ego motion: Doppler velocity (synthetic truth and the real VoD frames), yaw registration, integration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from m3det.config import EgoMotionConfig, TrackingConfig
from m3det.errors import DataError
from m3det.geometry.transforms import invert_se3, make_se3, rot_z, transform_points, yaw_of
from m3det.tracking.ego_motion import RadarOdometry, WorldFrame, estimate_ego_velocity, register_yaw, se2_increment

CFG = EgoMotionConfig()


def static_scene(rng, n=600, r=(5.0, 80.0)):
    """World points of a static scene around a road (x forward)."""
    rr = rng.uniform(*r, n)
    az = rng.uniform(-1.2, 1.2, n)
    return np.stack([rr * np.cos(az), rr * np.sin(az), rng.uniform(-1.0, 3.0, n)], 1)


def observe(rng, world_pts, T_world_sensor, v_sensor, keep=0.7, pos_noise=0.05, vr_noise=0.05):
    """Sensor-frame points (a random subset, noisy) and their Doppler ``v_r = -u · v``."""
    pts = transform_points(invert_se3(T_world_sensor), world_pts)
    pts = pts[(pts[:, 0] > 1.0) & (rng.uniform(size=len(pts)) < keep)]
    pts = pts + rng.normal(0, pos_noise, pts.shape)
    u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    return pts, -(u @ v_sensor) + rng.normal(0, vr_noise, len(pts))


def test_doppler_velocity_with_moving_outliers():
    rng = np.random.default_rng(0)
    pts, vr = observe(rng, static_scene(rng), np.eye(4), np.array([6.0, 0.4, 0.0]))
    movers = rng.uniform(size=len(pts)) < 0.3  # 30 % of the points on moving objects
    vr[movers] += rng.uniform(-10, 10, movers.sum())
    est = estimate_ego_velocity(pts, vr, CFG)
    assert est.valid
    np.testing.assert_allclose(est.velocity, [6.0, 0.4, 0.0], atol=0.03)
    # the static points are found: nearly all non-movers in, movers displaced by more than the threshold out
    far_movers = movers & (np.abs(vr - (-(pts / np.linalg.norm(pts, axis=1, keepdims=True)) @ [6.0, 0.4, 0.0]))
                           > 2 * CFG.ransac_threshold)
    assert not (est.inliers & far_movers).any()
    assert est.inliers[~movers].mean() > 0.95


def test_doppler_velocity_too_few_points_is_invalid():
    est = estimate_ego_velocity(np.array([[10.0, 0.0, 0.0], [10.0, 1.0, 0.0]]), np.array([-5.0, -5.0]), CFG)
    assert not est.valid and est.velocity.tolist() == [0.0, 0.0, 0.0]


def test_doppler_velocity_on_real_vod_frames(vod_root):
    """VoD gives the truth: v_r - v_r_compensated is the ego motion's radial component of each point."""
    from m3det.data.vod import VoDDataset

    ds = VoDDataset(vod_root)
    for fid in ds.frame_ids():
        f = ds.read(fid)
        xyz = f.points[:, :3].astype(np.float64)
        vr = f.feature("v_r").astype(np.float64)
        u = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
        truth = np.linalg.lstsq(-u[:, :2], vr - f.feature("v_r_compensated"), rcond=None)[0]
        est = estimate_ego_velocity(xyz, vr, CFG)  # from the raw Doppler only
        assert est.valid
        np.testing.assert_allclose(est.velocity[:2], truth, atol=0.05, err_msg=fid)
        assert 1.5 < truth[0] < 3.5  # ego speeds of 1.9-3.0 m/s (datasets notes §1.3)


def test_register_yaw_recovers_a_turn():
    rng = np.random.default_rng(1)
    world = static_scene(rng)
    v = np.array([8.0, 0.0, 0.0])
    dt, theta = 0.1, 0.03
    T_prev = np.eye(4)
    T_cur = T_prev @ se2_increment(theta, v, v, dt)
    prev, _ = observe(rng, world, T_prev, v)
    cur, _ = observe(rng, world, T_cur, v)
    est, _ = register_yaw(prev[:, :2], cur[:, :2], v, v, dt, CFG)
    assert abs(est - theta) < 2e-3
    est, _ = register_yaw(prev[:, :2], cur[:, :2], v, v, dt, CFG.model_copy(update={"max_yaw_rate": 0.5}))
    assert abs(est - theta) < 2e-3  # also with a narrower search window that still holds the turn


def test_se2_increment_is_the_arc_for_a_constant_turn():
    # trapezoid chord vs the exact arc chord 2 (v/ω) sin(θ/2) at heading θ/2: equal to O(θ²)
    v, w, dt = 10.0, 0.5, 0.1
    T = se2_increment(w * dt, [v, 0], [v, 0], dt)
    chord = 2 * v / w * math.sin(w * dt / 2)
    np.testing.assert_allclose(T[:2, 3], chord * np.array([math.cos(w * dt / 2), math.sin(w * dt / 2)]), rtol=1e-3)
    np.testing.assert_allclose(yaw_of(T), w * dt)


def test_odometry_integrates_a_constant_turn():
    rng = np.random.default_rng(2)
    world = static_scene(rng, n=1500, r=(5.0, 120.0))
    speed, yaw_rate, dt = 8.0, 0.2, 0.1
    odo = RadarOdometry(CFG)
    v = np.array([speed, 0.0, 0.0])
    for k in range(21):
        th = yaw_rate * dt * k
        R = speed / yaw_rate
        true = make_se3(rot_z(th), [R * math.sin(th), R * (1 - math.cos(th)), 0.0])
        pts, vr = observe(rng, world, true, v)
        step = odo.step(pts, vr, dt * k)
    # after 2 s (16 m along a 40 m radius): position within 0.3 m, heading within 0.01 rad
    np.testing.assert_allclose(step.pose[:2, 3], true[:2, 3], atol=0.3)
    assert abs(yaw_of(step.pose) - yaw_of(true)) < 0.01
    assert abs(step.yaw_rate - yaw_rate) < 0.05


class _Frame:
    def __init__(self, pose=None, features=("x", "y", "z", "v_r"), time=0.0):
        self.frame_id, self.pose, self.point_features, self.time = "000001", pose, features, time
        self.points = np.zeros((0, len(features)), np.float32)

    def feature(self, name):
        return self.points[:, self.point_features.index(name)]


def test_world_frame_modes():
    cfg = TrackingConfig()
    pose = make_se3(rot_z(0.3), [1.0, 2.0, 0.0])
    assert np.array_equal(WorldFrame("sensor", cfg).pose(_Frame(pose)), np.eye(4))
    assert np.array_equal(WorldFrame("pose", cfg).pose(_Frame(pose)), pose)
    with pytest.raises(DataError, match="no pose"):
        WorldFrame("pose", cfg).pose(_Frame(None))
    with pytest.raises(DataError, match="v_r"):
        WorldFrame("radar_ego_motion", cfg).pose(_Frame(None, features=("x", "y", "z", "rcs")))
    # no points at all: velocity unknown, held at zero; the first frame is the world origin
    assert np.array_equal(WorldFrame("radar_ego_motion", cfg).pose(_Frame(None)), np.eye(4))
    with pytest.raises(ValueError, match=r"unknown world frame 'odometry'"):
        WorldFrame("odometry", cfg)
