"""``torchphong render``: the default scene, meshes from files, --compare, --views, and bad input (exit 2)."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from reference import reference_shade

import torchphong as tp
from torchphong.camera import camera_position, look_at
from torchphong.cli import build_parser, main
from torchphong.gbuffer import from_mesh, load_meshes

SIZE = ["--size", "24", "32"]
ROOT = Path(__file__).resolve().parents[1]


def png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def srgb8(x: np.ndarray) -> np.ndarray:
    """Linear values to 8-bit sRGB (IEC 61966-2-1), written plainly."""
    x = np.clip(x, 0.0, 1.0)
    return np.round(255 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055))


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
        args = ["--compare", "--views", "2", "--plain", "--diff-gain", "4"]
        assert main(["render", "--out", str(out), *SIZE, *args]) == 0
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

    @pytest.mark.parametrize("model", ["phong", "blinn-phong"])
    def test_values_match_reference(self, tmp_path, model):
        """The PNG is the mesh's G-buffer shaded by the float64 reference with the options given, in sRGB."""
        path = tmp_path / "ball.ply"
        trimesh.creation.icosphere(2).export(path)
        out = tmp_path / "ball.png"
        h, w = 12, 16
        assert main(["render", str(path), "--out", str(out), "--size", str(h), str(w), "--quiet", "--smooth",
                     "--eye", "0.5", "0.8", "3", "--target", "0", "0", "0", "--fov", "50", "--model", model,
                     "--light", "point:2,3,4:1,0.9,0.8", "--ambient-light", "0.05,0.05,0.1",
                     "--ambient", "0.2", "--diffuse", "0.6,0.5,0.4", "--specular", "0.7", "--shininess", "20",
                     "--background", "0.1,0.2,0.3"]) == 0
        cam = look_at(torch.tensor([[0.5, 0.8, 3.0]], dtype=torch.float64), height=h, width=w, fov_degrees=50,
                      dtype=torch.float64)
        g = from_mesh(load_meshes([path]), cam, normals="smooth",
                      materials=tp.Material(0.2, torch.tensor([0.6, 0.5, 0.4]), 0.7, 20.0))
        lights = tp.Lights.point(torch.tensor([[[2.0, 3.0, 4.0]]]), torch.tensor([[[1.0, 0.9, 0.8]]]),
                                 torch.tensor([[[1.0, 0.9, 0.8]]]))
        ref = reference_shade(g.normal, g.position, camera_position(cam), lights, g.material, model=model,
                              ambient_light=torch.tensor([0.05, 0.05, 0.1]), mask=g.mask, two_sided=True,
                              background=torch.tensor([0.1, 0.2, 0.3]))
        expected = srgb8(ref[0].transpose(1, 2, 0))
        assert 0.2 < float(g.mask.float().mean()) < 0.9 and ref.max() > 0.8  # a lit ball with a highlight
        # float32 shading may round the other way at an 8-bit level boundary: one level
        assert np.abs(png(out).astype(int) - expected).max() <= 1  # measured: 0 (every pixel exact)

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
        assert image[0, 0].tolist() == srgb8(np.array([0.02, 0.022, 0.03])).tolist()  # the default background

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


class TestRenderBadInput:
    """Every bad input: exit 2, one line naming the option, nothing written, no work done first."""

    @pytest.mark.parametrize("argv,match", [
        (["--device", "banana"], "--device: expected a torch device"),
        (["--device", "meta"], "--device: expected a device that holds values"),
        (["--device", "cuda:99"], "--device: device 'cuda:99' is not available"),
        (["--eye", "nan", "0", "4"], "--eye: expected finite X Y Z, got nan 0 4"),
        (["--eye", "inf", "0", "4"], "--eye: expected finite X Y Z, got inf 0 4"),
        (["--target", "inf", "0", "0"], "--target: expected finite"),
        (["--target", "0", "nan", "0"], "--target: expected finite"),
        (["--up", "0", "0", "0"], "--up: expected a non-zero direction"),
        (["--up", "nan", "1", "0"], "--up: expected finite"),
        (["--eye", "0", "5", "0", "--target", "0", "0", "0"], "--up: expected a direction not parallel"),
        (["--eye", "0", "5", "0", "--target", "0", "0", "0", "--up", "0", "-2", "0"], "not parallel"),
        (["--eye", "1", "1", "1", "--target", "1", "1", "1"], "--eye, --target: expected different points"),
        (["--eye", "1e308", "1e308", "0"], "--eye, --target: expected coordinates whose distance is finite"),
        (["--shininess", "inf"], "--shininess"),
        (["--shininess", "nan"], "--shininess"),
        (["--focal", "inf"], "--focal"),
        (["--fov", "nan"], "--fov"),
        (["--diffuse", "1e39"], "--diffuse: expected colour values within the float32 range"),
        (["--diff-gain", "nan"], "--diff-gain"),
        (["--diff-gain", "0"], "--diff-gain"),
    ])
    def test_options(self, tmp_path, capsys, argv, match):
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, *argv]) == 2
        assert match in one_error_line(capsys)
        assert not (tmp_path / "x.png").exists()

    @pytest.mark.skipif(torch.backends.mps.is_available(), reason="this machine renders on mps")
    def test_mps_where_there_is_none(self, tmp_path, capsys):
        # torch's own message is several sentences and a list of dispatch keys: one short line instead.
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, "--device", "mps"]) == 2
        line = one_error_line(capsys)
        assert line.startswith("torchphong render: error: --device: device 'mps' is not available here (")
        assert "aten::" not in line and "backends:" not in line and len(line) < 200

    @pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA build with a GPU renders on cuda")
    def test_cuda_on_a_cpu_build(self, tmp_path, capsys):
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, "--device", "cuda"]) == 2
        assert "--device: device 'cuda' is not available here" in one_error_line(capsys)

    def test_out(self, tmp_path, capsys):
        for out, match in ((tmp_path / "missing" / "x.png", "--out: folder "), (tmp_path, "--out: expected a file"),
                           ("/nonexistent-folder/x.png", "does not exist")):
            assert main(["render", "--out", str(out), *SIZE]) == 2
            assert match in one_error_line(capsys)
        (tmp_path / "file").write_text("")
        assert main(["render", "--out", str(tmp_path / "file" / "x.png"), *SIZE]) == 2
        assert "to be a folder, got a file" in one_error_line(capsys)
        assert not (tmp_path / "missing").exists()

    def test_out_is_checked_before_the_work(self, tmp_path, capsys, monkeypatch):
        import torchphong.cli.render as render

        monkeypatch.setattr(render, "default_meshes", lambda: pytest.fail("meshes loaded before --out was checked"))
        assert main(["render", "--out", str(tmp_path / "missing" / "x.png"), *SIZE]) == 2
        assert "--out" in one_error_line(capsys)

    def test_write_failure_names_out(self, tmp_path, capsys, monkeypatch):
        import torchphong.cli.render as render

        def refuse(*args, **kwargs):
            raise OSError(28, "No space left on device")

        monkeypatch.setattr(render, "save_png", refuse)
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE]) == 2
        line = one_error_line(capsys)
        assert "--out: cannot write" in line and "No space left on device" in line

    @pytest.mark.parametrize("size,views,option", [
        ((30000, 30000), 1, "--size"),
        ((3000, 3000), 1000, "--views"),  # one view fits (3.6 GB): the count is at fault
        ((30000, 30000), 4, "--size"),  # one view alone does not fit
        ((256, 384), 100000, "--views"),
        ((10 ** 6, 10 ** 6), 1, "--size"),
    ])
    def test_size_beyond_memory(self, tmp_path, capsys, monkeypatch, size, views, option):
        import torchphong.cli._output as output

        monkeypatch.setattr(output, "available_memory", lambda: 16 * 2 ** 30)
        monkeypatch.setattr(output, "cast_bytes_per_pixel", lambda backend: 0)  # Embree or not: the same blame
        argv = ["render", "--out", str(tmp_path / "x.png"), "--size", *map(str, size), "--views", str(views)]
        assert main(argv) == 2  # refused from the estimate: nothing the size of the picture is allocated
        line = one_error_line(capsys)
        assert line.startswith(f"torchphong render: error: {option}: ") and "GiB of memory" in line
        assert "16.0 GiB is available" in line and f"{views} view" in line

    def test_memory_estimate_against_what_is_available(self, tmp_path, capsys, monkeypatch):
        import torchphong.cli._output as output

        monkeypatch.setattr(output, "available_memory", lambda: 1000)
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE]) == 2
        assert "--size: 24 x 32 (H x W) pixels, 1 view needs about" in one_error_line(capsys)
        monkeypatch.setattr(output, "available_memory", lambda: None)  # unknown: no refusal
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, "--quiet"]) == 0

    def test_out_of_memory_fallback(self, tmp_path, capsys, monkeypatch):
        import torchphong.cli.render as render

        def oom(*args, **kwargs):
            raise MemoryError("Unable to allocate 12.0 GiB for an array")

        monkeypatch.setattr(render, "from_mesh", oom)
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE]) == 2
        assert "out of memory (Unable to allocate 12.0 GiB" in one_error_line(capsys)

    @pytest.mark.parametrize("scale", [1e300, 1e19])
    def test_huge_mesh(self, tmp_path, capsys, scale):
        path = tmp_path / "huge.obj"
        sphere = trimesh.creation.icosphere(1)
        trimesh.Trimesh(sphere.vertices * scale, sphere.faces, process=False).export(path)
        assert main(["render", str(path), "--out", str(tmp_path / "x.png"), *SIZE]) == 2
        assert "(huge.obj): expected finite vertex coordinates" in one_error_line(capsys)
        assert not (tmp_path / "x.png").exists()

    def test_mesh_with_a_few_huge_vertices(self, tmp_path, capsys):
        path = tmp_path / "spiky.obj"
        sphere = trimesh.creation.icosphere(2)
        v = sphere.vertices.copy()
        v[7] *= 1e30
        trimesh.Trimesh(v, sphere.faces, process=False).export(path)
        out = tmp_path / "x.png"
        assert main(["render", str(path), "--out", str(out), *SIZE, "--quiet"]) == 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("torchphong render: warning: meshes[0]: dropped")
        image = png(out)
        assert (image.reshape(-1, 3) != image[0, 0]).any(axis=1).mean() > 0.1  # framed by the faces kept

    def test_folder_as_mesh(self, tmp_path, capsys):
        assert main(["render", str(tmp_path), "--out", str(tmp_path / "x.png"), *SIZE]) == 2
        assert "expected a mesh file, got the folder" in one_error_line(capsys)


@pytest.mark.parametrize("argv", [[], ["ball.ply"]])
def test_without_the_mesh_extra(tmp_path, argv):
    # trimesh hidden: `render` names the extra in one line, with or without mesh files, before any work.
    trimesh.creation.icosphere(1).export(tmp_path / "ball.ply")
    script = textwrap.dedent(f"""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("trimesh", "embreex"):
                    raise ImportError(f"No module named {{name!r}}", name=name)
        sys.meta_path.insert(0, Block())
        import torchphong as tp
        from torchphong.cli import main
        sys.exit(main(["render", "--out", "x.png", "--size", "8", "8", *{argv!r}]))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == ("torchphong render: error: render needs trimesh, the [mesh] extra: "
                           "pip install 'torchphong[mesh]'\n")
    assert not (tmp_path / "x.png").exists()


def test_default_meshes_without_the_mesh_extra(monkeypatch):
    import builtins

    from torchphong.scene import default_meshes

    real = builtins.__import__

    def block(name, *args, **kwargs):
        if name.split(".")[0] == "trimesh":
            raise ImportError(f"No module named {name!r}")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", block)
    with pytest.raises(ImportError, match=r"pip install 'torchphong\[mesh\]'"):
        default_meshes()


def test_size_is_printed_in_the_order_of_the_option(tmp_path, capsys):
    out = tmp_path / "x.png"
    assert main(["render", "--out", str(out), "--size", "12", "20"]) == 0
    text = capsys.readouterr().out
    assert "12 x 20 (H x W)" in text and "20x12" not in text
    assert png(out).shape == (12, 20, 3)  # --size is H W


class TestProgress:
    """Every stage runs under a progress bar that covers all of it, and the time printed is the bar's."""

    @pytest.mark.parametrize("argv,stages", [
        ([], {"load meshes": "1/1", "G-buffer": "1/1", "shading": "1/1", "write PNG": "1/1"}),
        (["--views", "2", "--shadows", "--save-gbuffer", "g.npz", "--light", "point:2,3,4"],
         {"G-buffer": "2/2", "shadows": "1/1", "shading": "2/2", "G-buffer npz": "1/1", "write PNG": "1/1"}),
    ])
    def test_every_stage_shows_progress(self, tmp_path, capsys, monkeypatch, argv, stages):
        import torchphong.cli._output as output

        monkeypatch.setattr(output, "PROGRESS_DELAY", 0.0)  # every bar at once, as a stage over a second shows it
        argv = [str(tmp_path / a) if a.endswith(".npz") else a for a in argv]
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, *argv]) == 0
        err = capsys.readouterr().err
        for name, count in stages.items():
            assert f"{name}: 100%" in err and f"| {count} [" in err.split(f"{name}: 100%", 1)[1][:40], name

    def test_quiet_and_short_stages_draw_nothing(self, tmp_path, capsys, monkeypatch):
        import torchphong.cli._output as output

        monkeypatch.setattr(output, "PROGRESS_DELAY", 0.0)
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, "--quiet"]) == 0
        assert capsys.readouterr().err == ""
        monkeypatch.setattr(output, "PROGRESS_DELAY", 3600.0)  # no stage runs this long
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE]) == 0
        assert capsys.readouterr().err == ""

    def test_claimed_time_is_the_bars_span(self, tmp_path, capsys, monkeypatch):
        """On a stubbed clock, where only the ray casting takes time: the G-buffer line claims exactly the time
        its bar shows, and every view's ray casting lies inside that bar."""
        import tqdm.std

        import torchphong.cli._output as output
        import torchphong.cli.render as render

        now = [1000.0]
        monkeypatch.setattr(tqdm.std, "time", lambda: now[0])  # the clock every bar reads
        monkeypatch.setattr(output, "PROGRESS_DELAY", 0.0)
        cast = render.from_mesh

        def slow_cast(*args, **kwargs):
            now[0] += 2.5  # each call takes 2.5 s on the bars' clock
            return cast(*args, **kwargs)

        monkeypatch.setattr(render, "from_mesh", slow_cast)
        assert main(["render", "--out", str(tmp_path / "x.png"), *SIZE, "--views", "3"]) == 0
        out, err = capsys.readouterr()
        times = dict(re.findall(r"^  (\S.*?)\s+(\d+\.\d) ms ", out, re.M))
        assert times == {"load meshes": "0.0", "G-buffer": "7500.0", "shading": "0.0", "write PNG": "0.0"}
        assert "G-buffer: 100%" in err and "| 3/3 [00:07<00:00" in err


class TestShadows:
    """``--shadows``: a square card floating above a ground quad, lit by one point light off to the side. Where the
    segment from a ground point to the light crosses the card (closed form), the pixel keeps only its ambient
    term; everywhere else the picture is the one without shadows, pixel for pixel."""

    CARD_Z, CARD_HALF, LIGHT = 0.5, 0.5, (1.5, 0.0, 2.0)
    K_A, I_A, K_D = 0.2, 0.1, 0.6

    def _render(self, tmp_path, shadows: bool) -> np.ndarray:
        ground = tmp_path / "ground.ply"
        card = tmp_path / "card.ply"
        quad = [[0, 1, 2], [0, 2, 3]]
        trimesh.Trimesh([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0]], quad, process=False).export(ground)
        c, z = self.CARD_HALF, self.CARD_Z
        trimesh.Trimesh([[-c, -c, z], [c, -c, z], [c, c, z], [-c, c, z]], quad, process=False).export(card)
        out = tmp_path / f"shadows-{shadows}.png"
        argv = ["render", str(ground), str(card), "--out", str(out), "--size", "48", "64", "--quiet", "--flat",
                "--eye", "0", "0", "4", "--target", "0", "0", "0", "--fov", "50",
                "--light", "point:" + ",".join(map(str, self.LIGHT)), "--ambient-light", str(self.I_A),
                "--ambient", str(self.K_A), "--diffuse", str(self.K_D), "--specular", "0"]
        assert main(argv + (["--shadows"] if shadows else [])) == 0
        return png(out).astype(int)

    def test_shadowed_pixels(self, tmp_path):
        lit, shadowed = self._render(tmp_path, False), self._render(tmp_path, True)
        # Where each pixel's ray meets the ground z = 0 (camera at (0, 0, 4) looking down, kornia's pixel centres).
        cam = look_at(torch.tensor([[0.0, 0.0, 4.0]], dtype=torch.float64), height=48, width=64, fov_degrees=50,
                      dtype=torch.float64)
        g = from_mesh([trimesh.creation.box((6.0, 6.0, 1e-3)).apply_translation((0, 0, -5e-4))], cam,
                      dtype=torch.float64)
        p = g.position[0].permute(1, 2, 0).numpy()  # (H, W, 3) on the ground (the box's top face)
        assert g.mask.all()
        # The card hides the ground where the camera's ray crosses it (z = 0.5, seen from z = 4).
        seen = np.abs(p[..., :2] * (4 - self.CARD_Z) / 4).max(-1)
        # The segment to the light crosses the card's plane at q = p + (L - p) z / L_z.
        light = np.array(self.LIGHT)
        q = p[..., :2] + (light[:2] - p[..., :2]) * self.CARD_Z / light[2]
        inside = np.abs(q).max(-1)
        margin = 0.1  # keep a pixel and a half away from every edge
        must_shadow = (inside < self.CARD_HALF - margin) & (seen > self.CARD_HALF + margin)
        must_light = (inside > self.CARD_HALF + margin) & (seen > self.CARD_HALF + margin)
        assert must_shadow.sum() >= 40 and must_light.sum() >= 1000
        # In shadow: the ambient term alone, k_a i_a; lit by the light it is far brighter.
        ambient = srgb8(np.array(self.K_A * self.I_A))
        assert np.abs(shadowed[must_shadow] - ambient).max() <= 1
        n_dot_l = (light[2] - 0) / np.linalg.norm(light - p[must_shadow], axis=-1)
        expected_lit = srgb8(self.K_A * self.I_A + self.K_D * n_dot_l)
        assert np.abs(lit[must_shadow] - expected_lit[:, None]).max() <= 1
        assert (lit[must_shadow] - shadowed[must_shadow]).min() >= 100
        # Nothing else changes.
        assert np.array_equal(shadowed[must_light], lit[must_light])
        assert np.array_equal(shadowed[~must_shadow & (seen < self.CARD_HALF - margin)],
                              lit[~must_shadow & (seen < self.CARD_HALF - margin)])  # the card itself
