"""Box and transform helpers: yaw wrap, rigid inverse, moving boxes, projection, alpha, camera<->radar."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from shapely.geometry import Polygon

from m3det.data.labels import read_labels
from m3det.geometry.boxes import (alpha_from_camera, bev_corners, camera_to_radar_boxes, corners_3d,
                                  image_boxes_from_camera, radar_to_camera_boxes, wrap_angle)
from m3det.geometry.transforms import (invert_se3, is_rigid, make_se3, relative_transform, rot_z,
                                       transform_boxes, transform_points, yaw_of)


def test_wrap_pi_to_minus_pi():
    assert wrap_angle(np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(-np.pi)
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    assert wrap_angle(-4.703) == pytest.approx(-4.703 + 2 * np.pi)
    np.testing.assert_allclose(wrap_angle(np.array([0.0, 2 * np.pi, 7.0])), [0.0, 0.0, 7.0 - 2 * np.pi], atol=1e-12)
    t = wrap_angle(torch.tensor([np.pi, -np.pi, 0.5], dtype=torch.float64))
    np.testing.assert_allclose(t.numpy(), [-np.pi, -np.pi, 0.5], atol=1e-12)


def test_invert_se3_equals_numpy_inverse():
    rng = np.random.default_rng(0)
    Ts = np.stack([make_se3(Rotation.random(random_state=i).as_matrix(), rng.normal(size=3) * 10) for i in range(5)])
    np.testing.assert_allclose(invert_se3(Ts), np.linalg.inv(Ts), atol=1e-12)
    assert all(is_rigid(T) for T in Ts)
    assert not is_rigid(np.diag([2.0, 1, 1, 1]))


def test_transform_boxes_pure_z_rotation():
    T = make_se3(rot_z(np.pi / 2), [0, 0, 0])
    boxes = np.array([[1.0, 0, 0.5, 4, 2, 1.5, 0.0], [0, 2, 0, 1, 1, 1, 3 * np.pi / 4]])
    # by hand: (1, 0) -> (0, 1), yaw + pi/2; (0, 2) -> (-2, 0), 3pi/4 + pi/2 = 5pi/4 -> -3pi/4; sizes kept
    expected = np.array([[0.0, 1, 0.5, 4, 2, 1.5, np.pi / 2], [-2, 0, 0, 1, 1, 1, -3 * np.pi / 4]])
    np.testing.assert_allclose(transform_boxes(T, boxes), expected, atol=1e-12)


def test_transform_boxes_translation_and_relative_transform():
    pose_s = make_se3(rot_z(0.3), [10.0, 5.0, 0.0])   # T_world_s
    pose_t = make_se3(rot_z(0.1), [12.0, 4.0, 0.0])   # T_world_t
    T_ts = relative_transform(pose_s, pose_t)
    p_s = np.array([[1.0, 2.0, 0.5]])
    # the same world point seen from both frames
    np.testing.assert_allclose(transform_points(pose_t, transform_points(T_ts, p_s)), transform_points(pose_s, p_s))
    assert yaw_of(T_ts) == pytest.approx(0.2)
    box = np.array([[1.0, 2.0, 0.5, 4, 2, 1.5, 0.1]])
    moved = transform_boxes(T_ts, box)
    np.testing.assert_allclose(moved[0, :3], transform_points(T_ts, box[:, :3])[0])
    assert moved[0, 6] == pytest.approx(0.3)


def test_bev_corners_and_corners_3d_against_shapely():
    box = np.array([[3.0, -1.0, 0.2, 4.0, 1.8, 1.5, 0.7]])
    poly = Polygon(bev_corners(box)[0])
    assert poly.area == pytest.approx(4.0 * 1.8)
    assert poly.exterior.is_ccw
    assert poly.centroid.x == pytest.approx(3.0) and poly.centroid.y == pytest.approx(-1.0)
    c = corners_3d(box)[0]
    assert c[:4, 2] == pytest.approx([0.2 - 0.75] * 4) and c[4:, 2] == pytest.approx([0.2 + 0.75] * 4)


def test_image_box_by_hand():
    P2 = np.array([[100.0, 0, 50, 0], [0, 100, 50, 0], [0, 0, 1, 0]])
    # 2 m cube, bottom centre (0, 1, 10): x in [-1, 1], y in [-1, 1], z in [9, 11]; extreme u at z = 9
    box = image_boxes_from_camera([[0.0, 1.0, 10.0]], [[2.0, 2.0, 2.0]], [0.0], P2, None)
    d = 100 / 9
    np.testing.assert_allclose(box, [[50 - d, 50 - d, 50 + d, 50 + d]], atol=1e-9)
    clipped = image_boxes_from_camera([[0.0, 1.0, 10.0]], [[2.0, 2.0, 2.0]], [0.0], P2, (60, 100))
    np.testing.assert_allclose(clipped, [[50 - d, 50 - d, 59, 50 + d]], atol=1e-9)


def test_camera_radar_round_trip_for_random_boxes():
    rng = np.random.default_rng(1)
    T = make_se3(Rotation.from_euler("xyz", [-95, 2, -88], degrees=True).as_matrix(), [0.05, 0.98, 1.44])
    loc = rng.uniform(-20, 20, size=(50, 3))
    hwl = rng.uniform(0.5, 5, size=(50, 3))
    ry = rng.uniform(-3 * np.pi / 2, np.pi / 2, size=50)
    back = radar_to_camera_boxes(camera_to_radar_boxes(loc, hwl, ry, T), T)
    np.testing.assert_allclose(back[0], loc, atol=1e-9)
    np.testing.assert_allclose(back[1], hwl, atol=1e-12)
    np.testing.assert_allclose(wrap_angle(back[2] - ry), 0, atol=1e-9)


def test_alpha_identity_on_the_fixture_labels(vod_root):
    n = 0
    for fid in ("00549", "01047", "01201"):
        lab = read_labels(vod_root / "radar" / "training" / "label_2" / f"{fid}.txt")
        np.testing.assert_allclose(wrap_angle(alpha_from_camera(lab.loc, lab.rotation_y) - lab.alpha), 0, atol=1e-3)
        n += len(lab)
    assert n == 62  # notes §1.5: all 62 example objects


def test_points_in_boxes_mask_by_hand():
    """A 4 x 2 x 2 m box at (10, 5, 1) turned by 90 degrees: its length runs along y, so a point 1.9 m off in y is
    inside, 1.5 m off in x is not (half-width 1) unless the box grows by 0.6 m; faces count as inside."""
    from m3det.geometry.boxes import points_in_boxes_mask

    box = np.array([[10.0, 5.0, 1.0, 4.0, 2.0, 2.0, np.pi / 2]])
    pts = np.array([[10.0, 6.9, 1.0], [11.5, 5.0, 1.0], [10.0, 5.0, 2.0], [10.0, 5.0, 2.5], [10.0, 3.05, 0.1]])
    assert points_in_boxes_mask(pts, box).tolist() == [[True, False, True, False, True]]
    assert points_in_boxes_mask(pts, box, margin=0.6).tolist() == [[True, True, True, True, True]]
    assert points_in_boxes_mask(pts, np.zeros((0, 7))).shape == (0, 5)
