"""Input pipeline: feature selection and normalisation, FoV / range crop, targets, augmentation recorded as 4x4
matrices (points, boxes and the camera chain stay consistent), image resize / crop / flip, collate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from m3det import config
from m3det.data.pipeline import Pipeline, collate
from m3det.errors import ConfigError, DataError
from m3det.models.lss import project_points
from m3det.structures import Boxes3D, Calibration, Frame

W, H = 320, 200
FOCAL = 250.0
FEATURES = ("x", "y", "z", "rcs", "v_r", "v_r_compensated", "time")


def calib() -> Calibration:
    P2 = np.array([[FOCAL, 0.0, W / 2, 0.0], [0.0, FOCAL, H / 2, 0.0], [0.0, 0.0, 1.0, 0.0]])
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
    T[:3, 3] = [0.05, 0.3, -0.1]
    return Calibration(P2=P2, T_camera_radar=T, image_size=(W, H))


def frame(points: np.ndarray, boxes=None, names=None, image=None) -> Frame:
    labels = None if boxes is None else Boxes3D(np.asarray(boxes, float), np.asarray(names, dtype=object))
    return Frame(frame_id="00001", clip="c", index=1, time=0.1, points=np.asarray(points, np.float32),
                 point_features=FEATURES, calib=calib(), image=image, labels=labels)


def cfg_with(*overrides: str):
    return config.load("synthetic", list(overrides))


def pixel(cal: Calibration, xyz) -> np.ndarray:
    """Hand projection: camera point = R p + t, then (fx X / Z + cx, fy Y / Z + cy)."""
    c = cal.T_camera_radar[:3, :3] @ np.asarray(xyz, float) + cal.T_camera_radar[:3, 3]
    return np.array([FOCAL * c[0] / c[2] + W / 2, FOCAL * c[1] / c[2] + H / 2, c[2]])


def test_features_are_selected_normalised_and_cropped():
    cfg = cfg_with("data.image_size=[320, 200]")
    pts = np.array([
        [10.0, 1.0, 0.0, 1.0, 5.0, 2.0, 0.0],    # kept
        [60.0, 0.0, 0.0, 1.0, 5.0, 2.0, 0.0],    # beyond x1 = 51.2
        [10.0, 0.0, 2.5, 1.0, 5.0, 2.0, 0.0],    # above z1 = 2
        [5.0, 20.0, 0.0, 1.0, 5.0, 2.0, 0.0],    # in range, but projects left of the image
        [20.0, -2.0, -1.0, -27.0, 1.0, -6.1, -1.0],  # kept
    ])
    s = Pipeline(cfg, train=False)(frame(pts, image=np.zeros((H, W, 3), np.uint8)))
    assert s.point_features == ("x", "y", "z", "rcs", "v_r_compensated", "time")
    # vod.yaml: rcs -13 +- 14, v_r_compensated -0.1 +- 6; x, y, z, time untouched; v_r dropped.
    expected = np.array([[10.0, 1.0, 0.0, (1 + 13) / 14, (2 + 0.1) / 6, 0.0],
                         [20.0, -2.0, -1.0, (-27 + 13) / 14, (-6.1 + 0.1) / 6, -1.0]])
    np.testing.assert_allclose(s.points.numpy(), expected, rtol=1e-6, atol=1e-6)
    assert torch.equal(s.radar_aug, torch.eye(4))


def test_fov_crop_can_be_switched_off():
    cfg = cfg_with("data.fov_points_only=false")
    pts = np.array([[5.0, 20.0, 0.0, 1.0, 5.0, 2.0, 0.0]])
    s = Pipeline(cfg, train=False)(frame(pts, image=np.zeros((H, W, 3), np.uint8)))
    assert len(s.points) == 1


def test_targets_map_classes_and_drop_others():
    cfg = cfg_with("data.class_map={bike: Cyclist}")
    boxes = [[10, 0, -0.2, 3.9, 1.6, 1.56, 0.3], [12, 2, -0.2, 0.8, 0.6, 1.7, 0.0],
             [14, -2, -0.2, 1.8, 0.6, 1.7, 1.0], [70, 0, 0, 4, 2, 1.5, 0.0]]
    names = ["Car", "rider", "bike", "Car"]  # rider: not trained on; the last Car is outside the range
    s = Pipeline(cfg, train=False)(frame(np.zeros((0, 7)), boxes, names, image=np.zeros((H, W, 3), np.uint8)))
    assert s.gt_labels.tolist() == [0, 2]
    np.testing.assert_allclose(s.gt_boxes.numpy(), np.array(boxes)[[0, 2]], rtol=1e-6)


def _forced_aug(*extra: str):
    return cfg_with("training.augment.flip_y_prob=1.0", "training.augment.rotation_range=[0.3, 0.3]",
                    "training.augment.scale_range=[1.1, 1.1]", "training.augment.translation_std=[0, 0, 0]",
                    "data.fov_points_only=false", *extra)


def test_radar_augmentation_moves_points_and_boxes_together():
    cfg = _forced_aug()
    box = np.array([20.0, 3.0, -0.5, 3.9, 1.6, 1.56, 0.4])
    pts = np.array([[20.0, 3.0, -0.5, 0, 0, 0, 0], [21.5, 3.2, -0.2, 0, 0, 0, 0]], float)
    s = Pipeline(cfg, train=True, seed=0)(frame(pts, [box], ["Car"], image=np.zeros((H, W, 3), np.uint8)))
    # By hand: flip y, rotate by 0.3 about z, scale by 1.1.
    c, sn = np.cos(0.3), np.sin(0.3)

    def move(p):
        x, y, z = p[0], -p[1], p[2]
        return 1.1 * np.array([c * x - sn * y, sn * x + c * y, z])

    np.testing.assert_allclose(s.points[:, :3].numpy(), np.stack([move(p) for p in pts[:, :3]]), rtol=1e-5)
    b = s.gt_boxes[0].numpy()
    np.testing.assert_allclose(b[:3], move(box[:3]), rtol=1e-5)
    np.testing.assert_allclose(b[3:6], 1.1 * box[3:6], rtol=1e-5)
    assert b[6] == pytest.approx(0.3 - 0.4, abs=1e-6)  # flip negates yaw, then the rotation adds 0.3
    # The recorded matrix undoes it.
    A = s.radar_aug.double().numpy()
    back = (np.linalg.inv(A) @ np.c_[s.points[:, :3].double().numpy(), np.ones(2)].T).T[:, :3]
    np.testing.assert_allclose(back, pts[:, :3], atol=1e-5)


def test_the_camera_chain_follows_radar_and_image_augmentation():
    """A bright blob at a radar point's projection must be where the augmented point projects through the
    recorded matrices in the augmented image (resize x1.3 from a 2x smaller network input, random crop, flip)."""
    cfg = _forced_aug("data.image_size=[160, 100]", "training.augment.image_resize_range=[1.3, 1.3]",
                      "training.augment.image_flip_prob=1.0")
    cal = calib()
    p = np.array([15.0, 2.0, 0.3])
    u, v, _ = pixel(cal, p)
    img = np.zeros((H, W, 3), np.uint8)
    ui, vi = int(round(u)), int(round(v))
    img[vi - 3:vi + 4, ui - 3:ui + 4] = 255
    pts = np.array([[*p, 0, 0, 0, 0]])
    for seed in range(3):
        s = Pipeline(cfg, train=True, seed=seed)(frame(pts, image=img))
        assert s.image.shape == (1, 3, 100, 160)
        uvd = project_points(s.points[:, :3], torch.zeros(1, dtype=torch.int64), s.T_image_radar[None],
                             s.img_aug[None], s.radar_aug[None])[0, 0]
        bright = s.image[0].sum(0)
        vv, uu = np.unravel_index(int(bright.argmax()), bright.shape)
        # The blob is 7 px wide at the original scale, 0.5 * 1.3 * 7 = 4.5 px here: its centre is within ~1 px.
        ys, xs = np.nonzero((bright > bright.max() * 0.5).numpy())
        assert abs(xs.mean() - float(uvd[0])) < 1.0 and abs(ys.mean() - float(uvd[1])) < 1.0, (seed, uu, vv, uvd)
        assert float(uvd[2]) == pytest.approx(pixel(cal, p)[2], rel=1e-5)  # depth untouched by image aug


def test_eval_resize_matrix_is_the_half_pixel_affine():
    cfg = cfg_with("data.image_size=[160, 100]")
    s = Pipeline(cfg, train=False)(frame(np.zeros((0, 7)), image=np.zeros((H, W, 3), np.uint8)))
    # Scale 0.5 with pixel centres at integers: u' = 0.5 (u + 0.5) - 0.5.
    expected = np.array([[0.5, 0, 0, -0.25], [0, 0.5, 0, -0.25], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(s.img_aug[0].numpy(), expected, atol=1e-7)
    K4 = np.eye(4)
    K4[:3] = calib().P2
    np.testing.assert_allclose(s.T_image_radar[0].numpy(), K4 @ calib().T_camera_radar, rtol=1e-6)
    mean = torch.tensor(cfg.model.camera.image_mean).view(3, 1, 1)
    std = torch.tensor(cfg.model.camera.image_std).view(3, 1, 1)
    torch.testing.assert_close(s.image[0], ((0 - mean) / std).expand(3, 100, 160).contiguous())


def test_collate_pads_targets_and_indexes_points():
    cfg = cfg_with("data.fov_points_only=false")
    pipe = Pipeline(cfg, train=False)
    img = np.zeros((H, W, 3), np.uint8)
    a = frame(np.array([[10, 0, 0, 0, 0, 0, 0], [11, 0, 0, 0, 0, 0, 0]], float),
              [[10, 0, -0.2, 3.9, 1.6, 1.56, 0.0]], ["Car"], image=img)
    b = frame(np.array([[12, 0, 0, 0, 0, 0, 0]], float),
              [[10, 0, -0.2, 0.8, 0.6, 1.7, 0.0], [20, 1, -0.2, 1.8, 0.6, 1.7, 0.5]], ["Pedestrian", "Cyclist"],
              image=img)
    batch = collate([pipe(a), pipe(b)])
    assert batch.batch_size == 2 and batch.points.shape == (3, 6)
    assert batch.point_batch.tolist() == [0, 0, 1]
    assert batch.gt_boxes.shape == (2, 2, 7)
    assert batch.gt_valid.tolist() == [[True, False], [True, True]]
    assert batch.gt_labels.tolist() == [[0, -1], [1, 2]]
    assert batch.images.shape == (2, 1, 3, 200, 320)
    assert batch.T_image_radar.shape == (2, 1, 4, 4) and batch.radar_aug.shape == (2, 4, 4)


def test_collate_refuses_mixed_image_sizes():
    cfg = cfg_with("data.image_size=null", "data.fov_points_only=false")
    pipe = Pipeline(cfg, train=False)
    a = pipe(frame(np.zeros((0, 7)), image=np.zeros((H, W, 3), np.uint8)))
    fb = frame(np.zeros((0, 7)), image=np.zeros((H // 2, W, 3), np.uint8))
    fb.calib.image_size = (W, H // 2)          # a file of another size (not a reduced decode of the same one)
    b = pipe(fb)
    with pytest.raises(DataError, match="data.image_size"):
        collate([a, b])


def test_camera_model_needs_an_image():
    with pytest.raises(DataError, match="no image"):
        Pipeline(cfg_with("data.fov_points_only=false"), train=False)(frame(np.zeros((0, 7))))


def test_radar_only_needs_no_image_but_fov_crop_needs_a_size():
    cfg = cfg_with("model.detector=radar_only")
    f = frame(np.array([[10, 0, 0, 0, 0, 0, 0]], float))
    assert Pipeline(cfg, train=False)(f).image is None
    f.calib.image_size = None
    with pytest.raises(DataError, match="fov_points_only"):
        Pipeline(cfg, train=False)(f)


@pytest.mark.parametrize("override, key", [
    ("data.used_features=[y, z, rcs]", "data.used_features"),
    ("data.feature_mean={x: 1.0, rcs: -13.0, v_r: -3.0, v_r_compensated: -0.1}", "data.feature_std"),
    ("data.feature_std={rcs: 0.0, v_r: 8.0, v_r_compensated: 6.0}", "data.feature_std"),
])
def test_bad_feature_config_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        Pipeline(cfg_with(override), train=False)


def test_normalising_a_coordinate_is_refused():
    cfg = cfg_with("data.feature_mean={x: 1.0}", "data.feature_std={x: 2.0}")
    with pytest.raises(ConfigError, match=r"data\.feature_mean: \['x'\]"):
        Pipeline(cfg, train=False)


def test_coordinates_are_found_by_name_not_position():
    cfg = _forced_aug("data.used_features=[rcs, z, x, y]")
    pts = np.array([[20.0, 3.0, -0.5, -13.0, 0, 0, 0]])
    s = Pipeline(cfg, train=True, seed=0)(frame(pts, image=np.zeros((H, W, 3), np.uint8)))
    c, sn = np.cos(0.3), np.sin(0.3)
    x, y = 20.0, -3.0
    np.testing.assert_allclose(s.points[0].numpy(), [0.0, 1.1 * -0.5, 1.1 * (c * x - sn * y), 1.1 * (sn * x + c * y)],
                               rtol=1e-5, atol=1e-6)


def test_a_reduced_decode_gives_the_full_decodes_matrices_and_image():
    """A reader may hand the image decoded at 1/2 scale (JPEG draft) while P2 refers to the file's pixels
    (calib.image_size): the recorded matrices must not change and the network image must stay close."""
    cfg = cfg_with("data.image_size=[80, 50]")
    u, v = np.meshgrid(np.linspace(0, 1, W), np.linspace(0, 1, H))
    full = (np.stack([u, v, u * v], axis=-1) * 255).astype(np.uint8)
    half = full.reshape(H // 2, 2, W // 2, 2, 3).mean(axis=(1, 3)).round().astype(np.uint8)
    a = Pipeline(cfg, train=False)(frame(np.zeros((0, 7)), image=full))
    b = Pipeline(cfg, train=False)(frame(np.zeros((0, 7)), image=half))
    # Scale 80 / 320 = 1/4 of the file's pixels either way: u' = (u + 0.5) / 4 - 0.5.
    expected = np.array([[0.25, 0, 0, -0.375], [0, 0.25, 0, -0.375], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(a.img_aug[0].numpy(), expected, atol=1e-7)
    np.testing.assert_allclose(b.img_aug[0].numpy(), expected, atol=1e-7)
    std = float(np.mean(cfg.model.camera.image_std))
    assert (a.image - b.image).abs().max().item() < 2.0 / 255 / std   # rounding of the half image only


def test_fov_crop_uses_the_files_size_not_the_decoded_one():
    cfg = cfg_with("data.fov_points_only=true")
    cal = calib()
    right = np.array([10.0, -2.5, 0.0])                  # projects right of the image centre, inside the file
    u = pixel(cal, right)[0]
    assert W / 2 < u < W - 1
    small = np.zeros((H // 4, W // 4, 3), np.uint8)      # a reduced decode: 80 px wide
    s = Pipeline(cfg, train=False)(frame(np.array([[*right, 0, 0, 0, 0]]), image=small))
    assert len(s.points) == 1
