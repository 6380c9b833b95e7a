"""``torchphong render``: the default scene, meshes from files, --compare, --views, and bad input (exit 2)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from torchphong.cli import build_parser, main

SIZE = ["--size", "24", "32"]


def png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchphong render: error: ") and "Traceback" not in err[0]
    return err[0]


class TestRender:
    def test_listed_first(self):
        sub = next(a for a in build_parser()._actions if a.dest == "command")
        assert list(sub.choices)[0] == "render"

    def test_default_scene(self, tmp_path, capsys):
        out = tmp_path / "scene.png"
        assert main(["render", "--out", str(out), *SIZE]) == 0
        image = png(out)
        assert image.shape == (24, 32, 3)
        assert image.std() > 10 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # a real picture
        text = capsys.readouterr().out
        for stage in ("load meshes", "G-buffer", "shading", "write PNG"):
            assert stage in text and " ms" in text

    def test_options_change_the_picture(self, tmp_path):
        base = tmp_path / "a.png"
        main(["render", "--out", str(base), *SIZE, "--quiet"])
        variants = {
            "light": ["--light", "point:-3,3,2:1,0.2,0.2"],
            "ring": ["--lights", "2", "--light-kind", "directional", "--light-color", "0.5,0.5,1"],
            "material": ["--diffuse", "0.2,0.9,0.2", "--specular", "0", "--shininess", "2"],
            "model": ["--model", "blinn-phong"],
            "camera": ["--eye", "3", "3", "5", "--fov", "50"],
            "flat": ["--flat"],
            "exposure": ["--exposure", "2"],
        }
        for name, extra in variants.items():
            out = tmp_path / f"{name}.png"
            assert main(["render", "--out", str(out), *SIZE, "--quiet", *extra]) == 0
            assert np.abs(png(out).astype(int) - png(base)).max() > 0, name

    def test_compare_and_views(self, tmp_path, capsys):
        out = tmp_path / "compare.png"
        assert main(["render", "--out", str(out), *SIZE, "--compare", "--views", "2"]) == 0
        image = png(out)
        assert image.shape == (2 * 24 + 2, 4 * 32 + 3 * 2, 3)
        phong, fast, diff = image[:24, :32], image[:24, 68:100], image[:24, 102:134]
        # the difference panel is grey and shows gain * |phong - phong-fast| (up to rounding of both panels)
        assert (diff[..., 0] == diff[..., 1]).all()
        ref = np.clip(4 * np.abs(phong.astype(int) - fast.astype(int)).max(-1), 0, 255)
        assert np.abs(diff[..., 0].astype(int) - ref).max() <= 4 * 1 + 2
        assert "phong | blinn-phong | phong-fast" in capsys.readouterr().out

    def test_mesh_files(self, tmp_path, capsys):
        a, b = tmp_path / "ball.ply", tmp_path / "cube.stl"
        trimesh.creation.icosphere(2).export(a)
        trimesh.creation.box().apply_translation((2, 0, 0)).export(b)
        out = tmp_path / "meshes.png"
        assert main(["render", str(a), str(b), "--out", str(out), *SIZE, "--backend", "numpy"]) == 0
        text = capsys.readouterr().out
        assert "2 meshes" in text and "numpy" in text
        image = png(out)
        assert (image.reshape(-1, 3) != image[0, 0]).any(axis=1).mean() > 0.1  # both meshes are framed

    def test_flipped_winding_is_lit_the_same(self, tmp_path):
        quad = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]
        outs = []
        for name, faces in (("front", [[0, 1, 2], [0, 2, 3]]), ("back", [[0, 2, 1], [0, 3, 2]])):
            path = tmp_path / f"{name}.ply"
            trimesh.Trimesh(quad, faces, process=False).export(path)
            outs.append(tmp_path / f"{name}.png")
            assert main(["render", str(path), "--out", str(outs[-1]), *SIZE, "--quiet", "--eye", "0", "0", "4",
                         "--target", "0", "0", "0", "--flat"]) == 0
        assert np.array_equal(png(outs[0]), png(outs[1]))

    def test_camera_looking_away_is_not_an_error(self, tmp_path, capsys):
        out = tmp_path / "away.png"
        assert main(["render", "--out", str(out), *SIZE, "--eye", "0", "1", "5", "--target", "0", "1", "10"]) == 0
        assert "empty mask" in capsys.readouterr().err
        image = png(out)
        assert (image == image[0, 0]).all()

    @pytest.mark.parametrize("argv,match", [
        (["missing.obj"], "does not exist"),
        (["--size", "0", "32"], "--size"),
        (["--focal", "-5"], "--focal"),
        (["--fov", "0"], "--fov"),
        (["--views", "0"], "--views"),
        (["--light", "laser:1,2,3"], "--light"),
        (["--light", "point:1,2"], "--light"),
        (["--diffuse", "red"], "--diffuse"),
        (["--shininess", "-1"], "--shininess"),
        (["--exposure", "0"], "--exposure"),
        (["--lights", "0"], "--lights"),
    ])
    def test_exception(self, tmp_path, capsys, argv, match):
        argv = [str(tmp_path / a) if a.endswith(".obj") else a for a in argv]
        assert main(["render", "--out", str(tmp_path / "x.png"), *argv]) == 2
        assert match in one_error_line(capsys)
        assert not (tmp_path / "x.png").exists()

    def test_exception_empty_and_unreadable_mesh(self, tmp_path, capsys):
        empty = tmp_path / "empty.ply"
        empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nelement face 0\nend_header\n")
        junk = tmp_path / "junk.glb"
        junk.write_bytes(b"\x00garbage")
        for path, match in ((empty, "empty"), (junk, "cannot read")):
            assert main(["render", str(path), "--out", str(tmp_path / "x.png")]) == 2
            assert match in one_error_line(capsys)

    def test_command_line_process(self, tmp_path):
        """The real entry point: one error line, exit status 2, no traceback."""
        proc = subprocess.run([sys.executable, "-m", "torchphong", "render", str(tmp_path / "nope.obj")],
                              capture_output=True, text=True, cwd=Path(__file__).parents[1])
        assert proc.returncode == 2
        assert proc.stderr.strip().count("\n") == 0 and "does not exist" in proc.stderr
