"""``invrender view --turntable``: one turn about the mesh written as an MP4 whose frames
are the viewer's images (sRGB, H.264), atomically; and its bad inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from invrender.errors import InvrenderError
from invrender.export import load_package
from invrender.io import linear_to_srgb
from invrender.scene.lights import PointLight
from invrender.viewer import Viewer
from invrender.viewer.turntable import orbit_cameras_about, write_turntable
from tests.test_viewer_relief import camera, export, relief_maps

LIGHTS = [PointLight([0.8, 1.5, 0.6], [4.0, 4.0, 4.0])]


def test_orbit_keeps_distance_and_height():
    cam = camera(60.0, 32)
    centre = np.array([0.1, 0.0, -0.2])
    cams = orbit_cameras_about(cam, centre, 8)
    d0 = np.linalg.norm(cam.position - centre)
    for k, c in enumerate(cams):
        assert math.isclose(np.linalg.norm(c.position - centre), d0, rel_tol=1e-9)
        assert math.isclose(c.position[1], cam.position[1], abs_tol=1e-9)
        forward = -c.camera_to_world[:3, 2]  # the camera looks down -z
        to_centre = (centre - c.position) / np.linalg.norm(centre - c.position)
        assert np.allclose(forward, to_centre, atol=1e-9), k
    np.testing.assert_allclose(cams[0].position, cam.position, atol=1e-9)


@pytest.mark.gl
def test_turntable_frames_are_the_viewers_images(gl_ctx, tmp_path):
    imageio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    pkg_dir = export(tmp_path, relief_maps())
    cam = camera(60.0, 48)
    out = tmp_path / "v" / "turntable.mp4"
    info = write_turntable(pkg_dir, cam, LIGHTS, out, "pom", frames=6, fps=12)
    assert out.is_file() and info["frames"] == 6 and info["drawn"] == "pom"
    assert not [p for p in out.parent.iterdir() if p.name != "turntable.mp4"]  # no temp left
    frames = [f for f in imageio.get_reader(out)]
    assert len(frames) == 6 and frames[0].shape == (48, 48, 3)
    with Viewer(load_package(pkg_dir), 48, 48) as viewer:  # frame 0: re-aimed at the centre
        first = viewer.render(orbit_cameras_about(cam, viewer.center, 6)[0], LIGHTS, "pom")
    want = np.round(255 * linear_to_srgb(first))
    assert np.abs(frames[0].astype(float) - want).mean() < 6.0  # H.264 is lossy
    assert np.abs(frames[3].astype(float) - frames[0]).mean() > 1.0  # it turned


@pytest.mark.gl
def test_turntable_bad_inputs(gl_ctx, tmp_path):
    pkg_dir = export(tmp_path, relief_maps())
    with pytest.raises(InvrenderError, match="frames >= 2"):
        write_turntable(pkg_dir, camera(60.0, 16), LIGHTS, tmp_path / "t.mp4", frames=1)
    with pytest.raises(InvrenderError, match="technique"):
        write_turntable(pkg_dir, camera(60.0, 16), LIGHTS, tmp_path / "t.mp4", "bogus")
