"""The dataset format: reading, validation errors, intrinsics forms, per-frame lights."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from invrender.data.dataset import read_dataset
from invrender.errors import InvrenderError
from invrender.io import read_exr, write_exr


@pytest.fixture
def dataset_dir(synthetic_dataset):
    return synthetic_dataset


def _edit(root, fn):
    path = root / "transforms.json"
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def test_reads_frames_cameras_lights_and_maps(dataset_dir):
    ds = read_dataset(dataset_dir)
    assert len(ds.frames) == 9 and ds.split["test"] == [6, 7, 8]
    cam = ds.frames[0].camera
    assert (cam.width, cam.height) == (32, 32)
    assert cam.fl_x == pytest.approx(16 / math.tan(math.radians(20)))
    assert ds.frames[4].lights[0].position == [-1.5, 1.9, 0.6]
    img = ds.load_image(0)
    assert img.shape == (32, 32, 3) and img.dtype == np.float32 and img.max() > 0
    true = ds.load_true_maps()
    assert true is not None and true.normal.shape == (16, 16, 3)
    assert np.allclose(true.normal.norm(dim=-1).numpy(), 1, atol=1e-5)


def test_intrinsics_as_focal_lengths_and_top_level_lights(dataset_dir):
    def fn(d):
        del d["camera_angle_x"]
        d.update(fl_x=50.0, fl_y=50.0, cx=15.0, cy=17.0)
        d["lights"] = [{"type": "point", "position": [0, 3, 0], "intensity": 2.0}]
        for fr in d["frames"]:
            del fr["lights"]
    _edit(dataset_dir, fn)
    ds = read_dataset(dataset_dir)
    cam = ds.frames[0].camera
    assert (cam.fl_x, cam.fl_y, cam.cx, cam.cy) == (50.0, 50.0, 15.0, 17.0)
    assert ds.frames[3].lights[0].intensity == [2.0, 2.0, 2.0]


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.pop("frames"), "missing key 'frames'"),
    (lambda d: d.update(mesh="missing.obj"), "mesh not found"),
    (lambda d: d["frames"][0].update(file_path="images/none.exr"), "image not found"),
    (lambda d: d["frames"][0].update(transform_matrix=[[1, 0], [0, 1]]), "4x4"),
    (lambda d: d.pop("camera_angle_x"), "no focal length"),
    (lambda d: d["frames"][1].update(lights=[{"type": "spot"}]), "'spot' is not supported"),
    (lambda d: d["split"].update(train=[99]), "split 'train'"),
])
def test_bad_datasets_are_one_line_errors(dataset_dir, edit, words):
    _edit(dataset_dir, edit)
    with pytest.raises(InvrenderError) as e:
        read_dataset(dataset_dir)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_missing_folder(tmp_path):
    with pytest.raises(InvrenderError, match="no transforms.json"):
        read_dataset(tmp_path)


def test_nan_and_negative_pixels_are_errors(dataset_dir):
    ds = read_dataset(dataset_dir)
    img = ds.load_image(2)
    img[3, 4, 1] = np.nan
    write_exr(ds.frames[2].image_path, img)
    with pytest.raises(InvrenderError, match="1 pixels are NaN or Inf"):
        ds.load_image(2)
    img[3, 4, 1] = -1.0
    write_exr(ds.frames[2].image_path, img)
    with pytest.raises(InvrenderError, match="negative"):
        ds.load_image(2)


def test_wrong_image_size_is_an_error(dataset_dir):
    ds = read_dataset(dataset_dir)
    write_exr(ds.frames[0].image_path, np.zeros((8, 8, 3), np.float32))
    with pytest.raises(InvrenderError, match="image is 8x8 but the camera says 32x32"):
        ds.load_image(0)


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_exr_files_round_trip_every_channel_count(tmp_path, channels):
    """``write_exr`` then ``read_exr`` gives the float32 values back bit for bit for
    Y, RG, RGB and RGBA images (RG is written one channel array at a time)."""
    image = np.random.default_rng(channels).random((5, 7, channels), dtype=np.float32)
    write_exr(tmp_path / "x.exr", image[..., 0] if channels == 1 else image)
    got = read_exr(tmp_path / "x.exr")
    assert got.dtype == np.float32 and np.array_equal(got, image)
