"""Radar .bin and image reading: shapes, values against the notes, errors naming file and field."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from m3det.data.sensors import points_in_file, read_image, read_image_size, read_image_with_size, read_points
from m3det.data.vod import VOD_POINT_FEATURES
from m3det.errors import DataError


def test_vod_points_match_the_notes(vod_root):
    path = vod_root / "radar" / "training" / "velodyne" / "00549.bin"
    pts = read_points(path, VOD_POINT_FEATURES)
    assert pts.shape == (322, 7) and pts.dtype == np.float32
    # first row and per-column min/max measured in datasets notes §3
    np.testing.assert_allclose(pts[0], [1.5596, -1.3768, -0.3978, -42.0772, -1.4005, -0.0025, 0], atol=1e-4)
    np.testing.assert_allclose(pts.min(0)[:6], [-0.0001, -31.6906, -11.5700, -49.0191, -3.8325, -1.9146], atol=1e-4)
    np.testing.assert_allclose(pts.max(0)[:6], [98.3989, 38.4338, 11.0578, 30.8958, 18.6962, 20.5830], atol=1e-4)
    assert points_in_file(path, 7) == 9016 // 28


def test_points_round_trip(tmp_path):
    data = np.arange(24, dtype="<f4").reshape(3, 8)
    path = tmp_path / "p.bin"
    data.tofile(path)
    np.testing.assert_array_equal(read_points(path, list("abcdefgh")), data)


def test_empty_file_is_zero_points(tmp_path):
    path = tmp_path / "p.bin"
    path.write_bytes(b"")
    assert read_points(path, list("abc")).shape == (0, 3)


def test_odd_sized_bin_is_an_error(tmp_path):
    path = tmp_path / "odd.bin"
    path.write_bytes(b"\0" * (28 * 3 + 4))
    with pytest.raises(DataError) as info:
        read_points(path, VOD_POINT_FEATURES)
    assert str(path) in str(info.value) and "88 bytes is not a multiple of 28" in str(info.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points_are_an_error(tmp_path, bad):
    data = np.zeros((3, 7), dtype="<f4")
    data[1, 3] = bad
    path = tmp_path / "nan.bin"
    data.tofile(path)
    with pytest.raises(DataError, match=r"nan.bin: point 1 has a non-finite rcs"):
        read_points(path, VOD_POINT_FEATURES)


def test_image_is_rgb_uint8(tmp_path):
    rgb = np.zeros((4, 6, 3), dtype=np.uint8)
    rgb[1, 2] = (255, 10, 0)
    Image.fromarray(rgb).save(tmp_path / "a.png")
    Image.fromarray(rgb).convert("L").save(tmp_path / "g.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgb)
    grey = read_image(tmp_path / "g.png")
    assert grey.shape == (4, 6, 3) and grey.dtype == np.uint8
    assert read_image_size(tmp_path / "a.png") == (6, 4)


def test_fixture_image_equals_the_devkit_image(vod_root):
    from vod.configuration import KittiLocations
    from vod.frame import FrameDataLoader

    loc = KittiLocations(root_dir=str(vod_root))
    loc.camera_dir = str(vod_root / "radar" / "training" / "image_2")
    ref = FrameDataLoader(loc, "01201").image
    img = read_image(vod_root / "radar" / "training" / "image_2" / "01201.jpg")
    assert img.shape == (1216, 1936, 3)
    np.testing.assert_array_equal(img, ref)


@pytest.mark.parametrize("content", [b"not an image at all", b"\xff\xd8\xff\xe0" + b"\0" * 20])
def test_corrupt_image_is_an_error(tmp_path, content):
    path = tmp_path / "bad.jpg"
    path.write_bytes(content)
    with pytest.raises(DataError, match="bad.jpg: not a readable image"):
        read_image(path)


def test_truncated_jpeg_fails_on_decode(tmp_path, vod_root):
    data = (vod_root / "radar" / "training" / "image_2" / "00549.jpg").read_bytes()
    path = tmp_path / "cut.jpg"
    path.write_bytes(data[: len(data) // 3])
    assert read_image_size(path) == (1936, 1216)  # the header is intact
    with pytest.raises(DataError, match="cut.jpg: not a readable image"):
        read_image(path)


def _smooth_rgb(w: int, h: int) -> np.ndarray:
    """A smooth colour ramp: JPEG's reduced (DCT-scaled) decode of it stays close to an area-averaged one."""
    u, v = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    return (np.stack([u, v, 0.5 * (u + v)], axis=-1) * 255).astype(np.uint8)


@pytest.mark.parametrize("min_size, expected", [((320, 200), (304, 484)), ((500, 200), (608, 968)),
                                                ((1936, 1216), (1216, 1936)), (None, (1216, 1936))])
def test_jpeg_decodes_reduced_but_never_below_min_size(tmp_path, min_size, expected):
    path = tmp_path / "big.jpg"
    Image.fromarray(_smooth_rgb(1936, 1216)).save(path, quality=95)
    img = read_image(path, min_size)
    assert img.shape[:2] == expected
    assert read_image_size(path) == (1936, 1216)
    same, size = read_image_with_size(path, min_size)       # one open: the decode and the file's own size
    assert size == (1936, 1216) and np.array_equal(same, img)
    # The reduced decode looks like the full decode averaged over the reduction's blocks.
    full = read_image(path).astype(np.float64)
    k = 1216 // expected[0]
    pooled = full.reshape(expected[0], k, expected[1], k, 3).mean(axis=(1, 3))
    assert np.abs(img - pooled).mean() < 2.0


def test_png_ignores_min_size(tmp_path):
    Image.fromarray(_smooth_rgb(640, 400)).save(tmp_path / "a.png")
    assert read_image(tmp_path / "a.png", (80, 50)).shape == (400, 640, 3)
