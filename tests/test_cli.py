"""The command line: a tiny end-to-end run, one-line errors, no silent overwrites, resume."""

from __future__ import annotations

import json

import pytest

from invrender.cli import main


def _run(args, capsys):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.mitsuba
@pytest.mark.gl
@pytest.mark.slow
@pytest.mark.parametrize("model", ["phong", "oren_nayar"])
def test_run_end_to_end_for_a_model_without_roughness(tmp_path, capsys, tiny_overrides, model,
                                                      mitsuba_or_skip, gl_or_skip):
    """Models whose parameters are not albedo + roughness go through every stage,
    report included (the maps figure shows the model's own parameter maps); the package
    records the fit's tangent frame (the default, and the other one)."""
    frame = "vertex" if model == "phong" else "face"
    args = ["run", f"configs/model_{model}.yaml", f"output_dir={tmp_path}", "name=m",
            *tiny_overrides, f"fit.render.tangent_frame={frame}"]
    code, out, err = _run(args, capsys)
    assert code == 0, err
    run = tmp_path / "m"
    for rel in ["report.md", "report/maps.png", "export/manifest.json", "viewer/normal.png"]:
        assert (run / rel).is_file(), rel
    metrics = json.loads((run / "fit/metrics.json").read_text())
    assert metrics["model"] == model and metrics["tangent_frame"] == frame
    manifest = json.loads((run / "export/manifest.json").read_text())
    assert manifest["normal_map"]["tangent_frame"] == frame


@pytest.mark.mitsuba
@pytest.mark.gl
@pytest.mark.slow
def test_run_with_camera_refinement_views_from_the_refined_pose(tmp_path, capsys,
                                                                tiny_overrides,
                                                                mitsuba_or_skip, gl_or_skip):
    args = ["run", "configs/demo.yaml", f"output_dir={tmp_path}", "name=r", *tiny_overrides,
            "fit.geometry.refine_cameras=true", "fit.geometry.test_pose_steps=2"]
    code, _, err = _run(args, capsys)
    assert code == 0, err
    run = tmp_path / "r"
    metrics = json.loads((run / "fit/metrics.json").read_text())
    assert metrics["refined"] == ["cameras"] and metrics["rasterizations"] > 3
    assert (run / "fit/cameras.json").is_file()
    assert json.loads((run / "viewer/.done").read_text())["refined_pose"] is True


@pytest.mark.mitsuba
@pytest.mark.gl
@pytest.mark.slow
def test_two_step_run_end_to_end(tmp_path, capsys, tiny_overrides, mitsuba_or_skip, gl_or_skip):
    args = ["run", "configs/demo.yaml", f"output_dir={tmp_path}", "name=tiny", *tiny_overrides]
    code, out, err = _run(args, capsys)
    assert code == 0, err
    run = tmp_path / "tiny"
    for rel in ["config.yaml", "report.md", "dataset/transforms.json", "dataset/mesh.obj",
                "dataset/gt/normal.exr", "fit/metrics.json", "fit/curve.csv",
                "fit/maps/albedo.exr", "fit/checkpoints/last.pt", "export/material.glb",
                "export/height.png", "export/manifest.json", "viewer/normal.png",
                "viewer/parallax.png", "report/maps.png"]:
        assert (run / rel).is_file(), rel
    metrics = json.loads((run / "fit/metrics.json").read_text())
    assert metrics["steps"] == 2 and "psnr_test" in metrics and "albedo_rmse" in metrics
    assert f"results in {run}" in out
    rows = (run / "fit/curve.csv").read_text().strip().splitlines()
    assert len(rows) == 3 and rows[0].startswith("step,seconds,loss")
    # A second run into the same directory is refused and keeps the first.
    before = (run / "fit/metrics.json").read_bytes()
    code, _, err = _run(args, capsys)
    assert code == 2 and "already exists" in _error_line(err)
    assert (run / "fit/metrics.json").read_bytes() == before
    # --resume keeps finished stages.
    code, out, err = _run(args + ["--resume"], capsys)
    assert code == 0, err
    assert "dataset: done earlier, kept" in out and "fit: done earlier, kept" in out
    # the viewer again, with the relief techniques' screenshots and a turntable video
    code, out, err = _run(["view", "configs/demo.yaml", f"output_dir={tmp_path}", "name=tiny",
                           *tiny_overrides, "view.turntable_frames=3", "--turntable",
                           "--overwrite"], capsys)
    assert code == 0, err
    for name in ("pom.png", "relief_shadow.png", "displacement.png", "turntable.mp4"):
        assert (run / "viewer" / name).is_file(), name
    view = json.loads((run / "viewer/view.json").read_text())
    assert view["turntable"]["frames"] == 3 and view["turntable"]["path"] == "turntable.mp4"


def test_config_error_is_one_line(capsys):
    code, _, err = _run(["fit", "configs/demo.yaml", "fit.stop.max_steps=many"], capsys)
    assert code == 2
    assert _error_line(err) == ("error: config key 'fit.stop.max_steps' must be an integer, "
                                "got 'many'")
    assert "Traceback" not in err


def test_missing_config_file(capsys, tmp_path):
    code, _, err = _run(["fit", tmp_path / "none.yaml"], capsys)
    assert code == 2 and "config file not found" in _error_line(err)


@pytest.fixture
def dataset(synthetic_dataset):
    return synthetic_dataset


def _fit_args(tmp_path, dataset, *extra):
    return ["fit", "configs/demo.yaml", f"output_dir={tmp_path}", "name=f",
            "fit.stop.max_steps=2", "fit.stop.time_budget_s=0", "fit.compile=false",
            "fit.eval_every=1", "fit.checkpoint_every=1",
            "--dataset", dataset, *extra]


def test_fit_any_dataset_then_errors_keep_earlier_outputs(tmp_path, dataset, capsys):
    code, out, err = _run(_fit_args(tmp_path, dataset), capsys)
    assert code == 0, err
    fit_dir = tmp_path / "f" / "fit"
    good = (fit_dir / "metrics.json").read_bytes()
    # Same command again: refused, nothing touched.
    code, _, err = _run(_fit_args(tmp_path, dataset), capsys)
    assert code == 2 and "--overwrite" in _error_line(err)
    # A dataset with a missing image.
    (dataset / "images" / "c0_l1.exr").unlink()
    code, _, err = _run(_fit_args(tmp_path, dataset, "--overwrite"), capsys)
    line = _error_line(err)
    assert code == 2 and "image not found" in line and "c0_l1.exr" in line
    assert (fit_dir / "metrics.json").read_bytes() == good


def test_nan_image_is_one_line_error_and_keeps_outputs(tmp_path, dataset, capsys):
    from invrender.io import read_exr, write_exr

    code, _, err = _run(_fit_args(tmp_path, dataset), capsys)
    assert code == 0, err
    good = (tmp_path / "f" / "fit" / "metrics.json").read_bytes()
    img = read_exr(dataset / "images" / "c1_l2.exr")
    img[5, 5] = float("nan")
    write_exr(dataset / "images" / "c1_l2.exr", img)
    code, _, err = _run(_fit_args(tmp_path, dataset, "--overwrite"), capsys)
    assert code == 2 and "NaN or Inf" in _error_line(err)
    assert (tmp_path / "f" / "fit" / "metrics.json").read_bytes() == good


def test_mesh_without_uvs_is_one_line_error(tmp_path, capsys):
    mesh = tmp_path / "nouv.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 0 1\nf 1 2 3\n")
    code, _, err = _run(["render", "configs/demo.yaml", f"output_dir={tmp_path}", "name=m",
                         f"scene.mesh={mesh}"], capsys)
    line = _error_line(err)
    assert code == 2 and "no texture coordinates" in line and "nouv.obj" in line


def test_resume_continues_from_checkpoint(tmp_path, dataset, capsys):
    code, _, err = _run(_fit_args(tmp_path, dataset), capsys)
    assert code == 0, err
    args = _fit_args(tmp_path, dataset, "--resume")
    args[args.index("fit.stop.max_steps=2")] = "fit.stop.max_steps=4"
    code, out, err = _run(args, capsys)
    assert code == 0, err
    assert "resumed at step 2/4" in out
    rows = (tmp_path / "f" / "fit" / "curve.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3", "4"]


def test_overrides_may_follow_the_options(tmp_path, dataset, capsys):
    """``fit CONFIG --dataset D --out O key=value``: the overrides after the options
    apply; an unknown option is still a usage error."""
    out = tmp_path / "fit_here"
    code, _, err = _run(["fit", "configs/demo.yaml", "--dataset", dataset, "--out", out,
                         "fit.stop.max_steps=2", "fit.compile=false"], capsys)
    assert code == 0, err
    assert json.loads((out / "metrics.json").read_text())["steps"] == 2
    with pytest.raises(SystemExit) as exc:
        main(["fit", "configs/demo.yaml", "--bogus"])
    assert exc.value.code == 2
