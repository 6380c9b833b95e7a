"""The user's own data: image files in (``torchphong.image_files``), ``torchphong fit --images`` on a G-buffer file
or meshes with a scene file, and ``torchphong normals``; each checked against the scene the test rendered, and
every bad input refused in one line (exit 2) before any work."""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np
import pytest
import torch
from kornia.color import rgb_to_linear_rgb
from PIL import Image

import torchphong as tp
from torchphong.cli import main
from torchphong.image_files import image_encoding, read_image, saturated, write_exr, write_png16
from torchphong.synthetic import sphere_gbuffer

# -------------------------------------------------------------------------------------------------- image files


class TestReadImage:
    def test_8bit_png_is_srgb(self, tmp_path):
        codes = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
        Image.fromarray(codes).save(tmp_path / "a.png")
        expected = rgb_to_linear_rgb(torch.from_numpy(codes).permute(2, 0, 1)[None].float() / 255)
        assert image_encoding(tmp_path / "a.png") == "8-bit sRGB"
        # Equal up to float32 rounding (kornia's vectorised pow differs in the last bit with the memory layout).
        torch.testing.assert_close(read_image(tmp_path / "a.png"), expected, rtol=0, atol=2e-7)

    def test_grey_and_alpha(self, tmp_path):
        grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
        Image.fromarray(grey).save(tmp_path / "grey.png")
        image = read_image(tmp_path / "grey.png")
        assert image.shape == (1, 3, 3, 4) and torch.equal(image[:, 0], image[:, 2])
        decoded = rgb_to_linear_rgb(torch.from_numpy(grey).float().expand(1, 3, 3, 4).contiguous() / 255)
        torch.testing.assert_close(image, decoded, rtol=0, atol=2e-7)
        rgba = np.dstack([np.full((2, 2, 3), 200, np.uint8), np.array([[0, 255], [10, 128]], np.uint8)])
        Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
        # Alpha dropped: the colour is read where the pixel is transparent too.
        torch.testing.assert_close(read_image(tmp_path / "rgba.png"),
                                   rgb_to_linear_rgb(torch.full((1, 3, 2, 2), 200 / 255)), rtol=0, atol=2e-7)

    def test_jpeg_is_srgb(self, tmp_path):
        Image.fromarray(np.full((8, 8, 3), 128, np.uint8)).save(tmp_path / "a.jpg", quality=100)
        with Image.open(tmp_path / "a.jpg") as im:
            decoded = torch.from_numpy(np.array(im.convert("RGB"))).permute(2, 0, 1)[None].float() / 255
        torch.testing.assert_close(read_image(tmp_path / "a.jpg"), rgb_to_linear_rgb(decoded), rtol=0, atol=2e-7)

    def test_16bit_png_round_trip(self, tmp_path):
        x = torch.rand(1, 3, 6, 9, generator=torch.Generator().manual_seed(1))
        write_png16(x, tmp_path / "x.png")
        assert image_encoding(tmp_path / "x.png") == "16-bit linear"
        back = read_image(tmp_path / "x.png", dtype=torch.float64)
        assert float((back - x.double()).abs().max()) <= 0.5 / 65535 + 1e-9  # the rounding to 16 bits, no more
        # The codes written are the codes read: exactly k / 65535.
        codes = torch.round(x.double() * 65535)
        assert torch.equal(back, codes / 65535)
        # Pillow alone would have truncated it to 8 bits: 16-bit steps exist below 1/255 here.
        assert len(torch.unique((back * 255) % 1)) > 10

    def test_16bit_grey_png(self, tmp_path):
        import png

        rows = [[0, 1, 65535], [30000, 12345, 7]]
        with open(tmp_path / "g.png", "wb") as f:
            png.Writer(3, 2, greyscale=True, bitdepth=16).write(f, rows)
        image = read_image(tmp_path / "g.png", dtype=torch.float64)
        assert torch.equal(image, (torch.tensor(rows, dtype=torch.float64) / 65535).expand(1, 3, 2, 3))
        assert saturated(tmp_path / "g.png", image)[0, 0].tolist() == [[False, False, True], [False, False, False]]

    def test_exr_round_trip(self, tmp_path):
        pytest.importorskip("OpenEXR", reason="the [exr] extra (OpenEXR) is not installed")
        x = torch.rand(1, 3, 5, 4) * 7.0  # linear radiance, above 1 too
        write_exr(x, tmp_path / "x.exr")
        assert image_encoding(tmp_path / "x.exr") == "float linear"
        assert torch.equal(read_image(tmp_path / "x.exr"), x)
        assert not bool(saturated(tmp_path / "x.exr", x).any())  # EXR has no ceiling to clip at

    @pytest.mark.parametrize("content", [b"not an image at all", b"\x89PNG\r\n\x1a\n broken"])
    def test_bad_files_are_named(self, tmp_path, content):
        (tmp_path / "bad.png").write_bytes(content)
        with pytest.raises(ValueError, match="bad.png"):
            read_image(tmp_path / "bad.png")
        with pytest.raises(FileNotFoundError, match="missing.png"):
            read_image(tmp_path / "missing.png")


# ---------------------------------------------------------------------------------------------------- helpers


def _lights():
    """Two directional lights and a point light, coloured: the round trip's rig."""
    def t(*v):
        return torch.tensor(v).view(1, 1, -1)

    return tp.Lights.cat([
        tp.Lights.directional(t(1.0, 1.0, 1.0), t(0.6, 0.55, 0.5), t(0.5, 0.5, 0.5)),
        tp.Lights.directional(t(-1.0, 0.4, 0.8), t(0.3, 0.35, 0.45), t(0.3, 0.3, 0.3)),
        tp.Lights.point(t(0.5, 2.0, 1.0), t(0.35, 0.3, 0.3), t(0.5, 0.5, 0.5)),
    ])


MATERIALS = [tp.Material(torch.tensor([0.5, 0.2, 0.1]), torch.tensor([0.6, 0.25, 0.12]), torch.tensor([0.5, 0.45, 0.4]),
                         30.0),
             tp.Material(torch.tensor([0.1, 0.3, 0.35]), torch.tensor([0.15, 0.4, 0.5]), torch.tensor([0.2, 0.2, 0.25]),
                         12.0)]
AMBIENT = torch.tensor([0.2, 0.2, 0.2])


def _maps(materials, ids):
    """Per-pixel material maps of ``materials`` chosen by the ``(B, 1, H, W)`` ids (id 0 on the background)."""
    rows = ids.clamp_min(0)[:, 0]

    def table(name, channels):
        return torch.stack([torch.as_tensor(getattr(m, name), dtype=torch.float32).reshape(-1).expand(channels)
                            for m in materials])[rows].permute(0, 3, 1, 2)

    return tp.Material(table("ambient", 3), table("diffuse", 3), table("specular", 3), table("shininess", 1))


def _save_gbuffer(path, g, eye, lights, ids=True):
    x = tp.onnx.inputs(g.normal, g.position, eye, lights, tp.Material(0.1, 0.5, 0.3, 10.0), mask=g.mask)
    arrays = {k: v.numpy() for k, v in x.items()}
    if ids:
        arrays["material_id"] = g.material_id.numpy().astype(np.int64)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _scene_file(path, lights, materials, ambient=AMBIENT, camera=None, meshes=()):
    return tp.scene.save(path, tp.scene.SceneDescription(lights, list(materials), ambient, camera, list(meshes)))


def _two_spheres(height=40, width=48):
    return sphere_gbuffer(height, width, centers=((-0.55, 0.15, -3.2), (0.6, -0.15, -3.4)), radii=(0.6, 0.7))


@pytest.fixture
def sphere_files(tmp_path):
    """A G-buffer file, a scene file and the 16-bit PNG of its render: two spheres, two materials, three lights."""
    g, lights, eye = _two_spheres(), _lights(), torch.zeros(1, 3)
    image = tp.shade(g.normal, g.position, eye, lights, _maps(MATERIALS, g.material_id), ambient_light=AMBIENT,
                     mask=g.mask)
    assert float(image.max()) < 1.0  # nothing clipped: every surface pixel is fitted
    return {"gbuffer": _save_gbuffer(tmp_path / "g.npz", g, eye, lights),
            "scene": _scene_file(tmp_path / "s.json", lights, MATERIALS),
            "image": write_png16(image, tmp_path / "photo.png"), "gbuffer_tensors": g, "tmp": tmp_path}


def _close(material, truth):
    """The largest absolute error of the constants and the relative error of alpha."""
    constants = max(float((torch.as_tensor(getattr(material, q)) - getattr(truth, q)).abs().max())
                    for q in ("ambient", "diffuse", "specular"))
    return constants, abs(float(material.shininess) - float(truth.shininess)) / float(truth.shininess)


def _table(path):
    with open(path) as f:
        header, *rows = [line.strip().split(",") for line in f]
    assert header == ["id", "quantity", "channel", "value", "sigma", "determined"]
    return rows


# --------------------------------------------------------------------------------------------------------- fit


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """``torchphong render --save-gbuffer --save-scene`` of the default scene: the issue's round trip."""
    pytest.importorskip("trimesh")
    folder = tmp_path_factory.mktemp("render")
    assert main(["render", "--size", "40", "56", "--save-gbuffer", str(folder / "g.npz"), "--save-scene",
                 str(folder / "s.json"), "--out", str(folder / "r.png"), "--quiet"]) == 0
    return folder


@pytest.fixture(scope="module")
def rendered_with_shadows(tmp_path_factory):
    """The same with ``--shadows``: the G-buffer file then holds the visibility the picture was shaded with."""
    pytest.importorskip("trimesh")
    folder = tmp_path_factory.mktemp("shadows")
    assert main(["render", "--size", "36", "48", "--shadows", "--save-gbuffer", str(folder / "g.npz"),
                 "--save-scene", str(folder / "s.json"), "--out", str(folder / "r.png"), "--quiet"]) == 0
    return folder


class TestFitUserData:
    def test_gbuffer_round_trip_16bit(self, sphere_files, capsys):
        f = sphere_files
        out = f["tmp"] / "out"
        assert main(["fit", "--gbuffer", str(f["gbuffer"]), "--images", str(f["image"]), "--scene", str(f["scene"]),
                     "--out", str(out), "--no-progress"]) == 0
        printed = capsys.readouterr().out
        assert "16-bit linear" in printed and "groups ids" in printed
        assert "note:" not in printed  # the G-buffer file's lights are the scene file's; the model fits
        fitted = tp.scene.load(out / "fitted-scene.json")
        assert len(fitted.materials) == 2 and fitted.lights.num_lights == 3
        for m, truth in zip(fitted.materials, MATERIALS):
            constants, alpha = _close(m, truth)
            # 16-bit rounding (1/65535) of a noise-free render: measured 7e-6 and 2.5e-5 relative.
            assert constants < 1e-3 and alpha < 2e-3, (constants, alpha)
        rows = _table(out / "materials.csv")
        assert len(rows) == 2 * 10 and all(r[5] == "yes" for r in rows)  # every value determined
        for i, q, c, value, _, _ in rows:
            truth = getattr(MATERIALS[int(i)], q)
            expected = float(truth) if q == "shininess" else float(truth["RGB".index(c)])
            assert float(value) == pytest.approx(expected, rel=2e-3, abs=1e-3)
        assert all((out / n).stat().st_size > 0 for n in ("images.png", "loss.png"))

    def test_global_and_eight_bit(self, tmp_path, capsys):
        # One material over the whole picture, from an 8-bit sRGB photo: the quantisation's error only.
        g, lights, eye = _two_spheres(32, 32), _lights(), torch.zeros(1, 3)
        truth = MATERIALS[0]
        image = tp.shade(g.normal, g.position, eye, lights, truth, ambient_light=AMBIENT, mask=g.mask)
        tp.color.save_png(image[0], tmp_path / "photo.png")
        _save_gbuffer(tmp_path / "g.npz", g, eye, lights, ids=False)
        _scene_file(tmp_path / "s.json", lights, [MATERIALS[1]])
        assert main(["fit", "--gbuffer", str(tmp_path / "g.npz"), "--images", str(tmp_path / "photo.png"),
                     "--scene", str(tmp_path / "s.json"), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
        assert "groups global" in capsys.readouterr().out  # the G-buffer file has no material_id
        (m,) = tp.scene.load(tmp_path / "o" / "fitted-scene.json").materials
        constants, alpha = _close(m, truth)
        assert constants < 1e-2 and alpha < 0.03, (constants, alpha)  # measured 1.9e-3 and 6e-4

    def test_pixel_groups(self, sphere_files):
        f = sphere_files
        out = f["tmp"] / "px"
        assert main(["fit", "--gbuffer", str(f["gbuffer"]), "--images", str(f["image"]), "--scene", str(f["scene"]),
                     "--groups", "pixel", "--out", str(out), "--no-progress"]) == 0
        maps = np.load(out / "material_maps.npz")
        g = f["gbuffer_tensors"]
        inside = maps["lit"][0, 0]  # k_d is seen where a light reaches the pixel
        assert inside.sum() >= 0.9 * g.mask.sum() and not (inside & ~g.mask[0, 0].numpy()).any()
        truth = _maps(MATERIALS, g.material_id).diffuse[0].numpy()
        # k_d per pixel, with k_a, k_s and alpha held at the scene file's (true) values: 16-bit rounding only,
        # larger where little light arrives (measured median 3e-6, max 9e-4 at grazing light).
        error = np.abs(maps["diffuse"][0][:, inside] - truth[:, inside])
        assert np.median(error) < 1e-4 and error.max() < 5e-3, (np.median(error), error.max())
        assert not (out / "fitted-scene.json").exists() and (out / "diffuse.png").stat().st_size > 0

    @pytest.mark.parametrize("geometry", ["gbuffer", "meshes"])
    def test_render_then_fit(self, rendered, geometry, tmp_path, capsys):
        out = tmp_path / "o"
        source = ["--gbuffer", str(rendered / "g.npz")] if geometry == "gbuffer" else []  # meshes: the scene's
        assert main(["fit", *source, "--images", str(rendered / "r.png"), "--scene", str(rendered / "s.json"),
                     "--out", str(out), "--no-progress"]) == 0
        assert "8-bit sRGB" in capsys.readouterr().out
        truth = tp.scene.default_materials()
        fitted = tp.scene.load(out / "fitted-scene.json").materials
        rows = _table(out / "materials.csv")
        assert {int(r[0]) for r in rows} == set(range(len(truth)))
        for i, q, c, value, _sigma, determined in rows:
            t = getattr(truth[int(i)], q)
            expected = float(t) if q == "shininess" else float(torch.as_tensor(t).expand(3)["RGB".index(c)])
            assert float(value) == pytest.approx(float(getattr(fitted[int(i)], q) if q == "shininess" else
                                                       getattr(fitted[int(i)], q)["RGB".index(c)]), rel=1e-6)
            if q == "diffuse":  # every k_d is seen: within the 8-bit quantisation's reach (measured <= 1.1e-3)
                assert abs(float(value) - expected) < 5e-3, (i, q, c, value, expected)
            if determined == "yes":  # what the table calls determined is within 10% of the truth
                assert abs(float(value) - expected) <= 0.1 * expected, (i, q, c, value, expected)
        # Most k_d are determined (the red sphere's dark G and B channels may not be at this size: 2.5% of 0.08).
        assert sum(r[5] == "yes" for r in rows if r[1] == "diffuse") >= 10
        # The red sphere's highlight is seen: its k_s and alpha are determined (measured 0.9% and 0.15% off).
        red = {(r[1], r[2]): r for r in rows if r[0] == "0"}
        assert red[("shininess", "-")][5] == "yes" and red[("specular", "R")][5] == "yes"


    def test_gbuffer_lights_differ(self, sphere_files, capsys):
        # The scene file's lights are used; the G-buffer file's own (here brighter) are named in a note.
        f = sphere_files
        lights = _lights()
        brighter = tp.Lights(lights.position, lights.diffuse * 1.2, lights.specular, lights.ambient,
                             lights.attenuation)
        other = _save_gbuffer(f["tmp"] / "other.npz", f["gbuffer_tensors"], torch.zeros(1, 3), brighter)
        out = f["tmp"] / "o"
        assert main(["fit", "--gbuffer", str(other), "--images", str(f["image"]), "--scene", str(f["scene"]),
                     "--out", str(out), "--no-progress"]) == 0
        notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")]
        assert notes == [f"note: the lights of --gbuffer {str(other)!r} are not those of --scene {str(f['scene'])!r} "
                         "(light_diffuse differs): fitted under the scene file's lights"]
        for m, truth in zip(tp.scene.load(out / "fitted-scene.json").materials, MATERIALS):
            assert _close(m, truth)[0] < 1e-3  # fitted under the scene file's (true) lights
        # Another number of lights: said so.
        fewer = _save_gbuffer(f["tmp"] / "fewer.npz", f["gbuffer_tensors"], torch.zeros(1, 3), tp.Lights(
            *(t[:, :2] for t in (lights.position, lights.diffuse, lights.specular))))
        assert main(["fit", "--gbuffer", str(fewer), "--images", str(f["image"]), "--scene", str(f["scene"]),
                     "--out", str(out), "--no-progress"]) == 0
        assert "(2 light(s), the scene file 3): fitted under the scene file's lights" in capsys.readouterr().out

    def test_reflectance_above_one(self, sphere_files, capsys):
        # The scene file's lights 0.4 times those of the photograph: k_a and k_d come out 2.5 times too large.
        f = sphere_files
        lights = _lights()
        dim = tp.Lights(lights.position, lights.diffuse * 0.4, lights.specular * 0.4, lights.ambient,
                        lights.attenuation)
        scene = _scene_file(f["tmp"] / "dim.json", dim, MATERIALS, ambient=AMBIENT * 0.4)
        gbuffer = _save_gbuffer(f["tmp"] / "dim.npz", f["gbuffer_tensors"], torch.zeros(1, 3), dim)
        assert main(["fit", "--gbuffer", str(gbuffer), "--images", str(f["image"]), "--scene", str(scene),
                     "--out", str(f["tmp"] / "o"), "--no-progress"]) == 0
        notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")]
        # k_a 0.5, k_d 0.6 and 0.5 of the truth above 0.4: the model still explains the image (no misfit note).
        assert notes == ["note: fitted reflectance above 1 (id 0 ambient R 1.25, id 0 diffuse R 1.5, id 1 diffuse B "
                         "1.25): usually a wrong image encoding (8-bit files are read as sRGB, 16-bit PNG and EXR as "
                         "linear) or light intensities too low in the scene file"]

    def test_model_mismatch(self, sphere_files, capsys):
        # The photograph shows other geometry than the G-buffer file (normals shifted 3 pixels): the fit
        # converges, but its residual is far above the 16-bit rounding.
        f = sphere_files
        g = f["gbuffer_tensors"]
        image = tp.shade(g.normal.roll(3, 3), g.position, torch.zeros(1, 3), _lights(), _maps(MATERIALS, g.material_id),
                         ambient_light=AMBIENT, mask=g.mask)
        shifted = write_png16(image, f["tmp"] / "shifted.png")
        assert main(["fit", "--gbuffer", str(f["gbuffer"]), "--images", str(shifted), "--scene", str(f["scene"]),
                     "--out", str(f["tmp"] / "o"), "--no-progress"]) == 0
        notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note:")]
        assert len(notes) == 1, notes
        assert re.fullmatch(r'note: the model does not explain the images: RMS residual \d+ quantisation steps of '
                            r'the image files on the fitted pixels \(rounding alone leaves 0\.3\): check the image '
                            r'encoding, lights and geometry; "determined" is a statistical verdict and cannot detect '
                            r'a model mismatch', notes[0]), notes[0]
        assert int(notes[0].split("RMS residual ")[1].split()[0]) > 100

    def test_views_labelled_from_0(self, monkeypatch):
        # images.png labels its rows "view 0", "view 1", as the ids and the command line count.
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from torchphong.cli.fit import _save_pictures

        figures, close = [], plt.close
        monkeypatch.setattr(plt, "close", figures.append)
        observed = torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(0))
        _save_pictures(os.devnull, observed, observed * 0.9, torch.ones(2, 1, 4, 5, dtype=torch.bool), plt)
        titles = [ax.get_title() for ax in figures[0].axes if ax.get_title()]
        assert titles[:6] == ["observed (view 0)", "fitted (view 0)", "|fitted - observed|, mean RGB",
                              "observed (view 1)", "fitted (view 1)", "|fitted - observed|, mean RGB"]
        close(figures[0])

    @pytest.mark.parametrize("geometry", ["gbuffer", "meshes"])
    def test_shadows(self, rendered_with_shadows, geometry, tmp_path, capsys):
        # --shadows: the G-buffer file's light_visibility, or shadow rays cast through the scene's meshes.
        folder = rendered_with_shadows
        source = ["--gbuffer", str(folder / "g.npz")] if geometry == "gbuffer" else []
        assert main(["fit", *source, "--images", str(folder / "r.png"), "--scene", str(folder / "s.json"),
                     "--shadows", "--out", str(tmp_path / "o"), "--no-progress"]) == 0
        capsys.readouterr()
        fitted = tp.scene.load(tmp_path / "o" / "fitted-scene.json").materials
        for m, t in zip(fitted, tp.scene.default_materials()):
            # Told the shadows, the fit is as good as without them (measured <= 1.6e-3); untold, the ground's
            # k_d comes out 0.18 to 0.24 instead of 0.3.
            assert float((m.diffuse - t.diffuse).abs().max()) < 5e-3, (m.diffuse, t.diffuse)


# ------------------------------------------------------------------------------------------------------ normals


def _six_lights():
    k = 6
    azimuth = torch.arange(k) * 2 * math.pi / k
    elevation = math.radians(45)
    dirs = torch.stack([torch.cos(azimuth) * math.cos(elevation), torch.sin(azimuth) * math.cos(elevation),
                        torch.full((k,), math.sin(elevation))], -1)[None]
    return tp.Lights.directional(dirs, torch.ones(1, k, 3), torch.ones(1, k, 3) * 0.8)


@pytest.fixture
def stereo_files(tmp_path):
    """K = 6 images of a sphere, each under one directional light, as 16-bit PNGs, and their scene file."""
    size = 24
    g = sphere_gbuffer(size, size, centers=((0.0, 0.0, -3.0),), radii=(1.0,))
    lights = _six_lights()
    material = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.3, 25.0)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    paths = []
    for k in range(lights.num_lights):
        one = tp.Lights.directional(lights.position[:, k:k + 1, :3], lights.diffuse[:, k:k + 1],
                                    lights.specular[:, k:k + 1])
        image = tp.shade(g.normal, g.position, None, one, material, view_direction=view, mask=g.mask)
        paths.append(str(write_png16(image, tmp_path / f"l{k}.png")))
    # The camera at the origin looking down -z (sphere_gbuffer's): the view direction toward it is +z.
    camera = tp.camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -3.0), height=size, width=size, fov_degrees=45.0)
    scene = _scene_file(tmp_path / "lights.json", lights, [material], torch.zeros(3), camera=camera)
    return {"images": paths, "scene": scene, "gbuffer": _save_gbuffer(tmp_path / "g.npz", g, torch.zeros(1, 3),
                                                                       lights), "g": g, "tmp": tmp_path}


class TestNormals:
    def test_sphere(self, stereo_files, capsys):
        # Without --gbuffer: the pixels solved are those above --threshold in some image, here the sphere's.
        f = stereo_files
        out = f["tmp"] / "n"
        assert main(["normals", "--images", *f["images"], "--scene", str(f["scene"]), "--out", str(out),
                     "--no-progress"]) == 0
        assert "16-bit linear" in capsys.readouterr().out
        result = np.load(out / "normals.npz")
        g = f["g"]
        assert np.array_equal(result["mask"], g.mask.numpy())
        truth = g.normal.numpy()
        solved = result["solved"][0, 0] & g.mask[0, 0].numpy()
        assert solved.sum() >= 0.9 * g.mask.sum()  # the sphere's pixels, lit by at least 3 lights
        cos = np.clip((result["normal"] * truth).sum(1)[0], -1, 1)
        error = np.degrees(np.arccos(cos))[solved]
        # 16-bit images of a sphere with a highlight (k_s 0.3, alpha 25): measured mean 0.002, max 0.02 degrees.
        assert error.mean() < 0.5 and np.median(error) < 0.2, (error.mean(), np.median(error))
        trusted = result["trusted"][0, 0] & solved
        assert trusted.sum() >= 0.5 * solved.sum() and error[trusted[solved]].max() < 2.0
        assert result["view_direction"].tolist() == pytest.approx([0.0, 0.0, 1.0], abs=1e-6)
        with Image.open(out / "normals.png") as im:
            picture = np.asarray(im.convert("RGB")).astype(float) / 255
        assert (picture[~g.mask[0, 0].numpy()] == 0).all()  # black background
        centre = picture[12, 12]  # the normal toward the camera, (0, 0, 1), is (0.5, 0.5, 1) as a colour
        assert np.abs(centre - [0.5, 0.5, 1.0]).max() < 0.06
        assert (out / "trust.png").stat().st_size > 0

    def test_progress_bar_ends_at_what_was_done(self, stereo_files, capsys):
        # The fit converges in a few of its 100 iterations: the bar's last state drawn says so (on a stream that
        # is no terminal the closing clear of the bar erases nothing), not the first draw's "0/100".
        f = stereo_files
        assert main(["normals", "--images", *f["images"], "--scene", str(f["scene"]), "--out",
                     str(f["tmp"] / "n")]) == 0
        captured = capsys.readouterr()
        done = int(re.search(r": lm (\d+) iterations", captured.out).group(1))
        assert 0 < done < 100
        drawn = [part.strip() for part in captured.err.split("\r") if part.strip()]
        assert re.match(rf"recover_normals: 100%\|.*\| {done}/{done} \[", drawn[-1]), drawn[-1]

    def test_trust_picture_layout(self):
        # The legend lies below the class panel (it covers no pixel), and the two titles do not meet.
        from torchphong.fit.trust_picture import trust_figure

        g = sphere_gbuffer(24, 24)
        dirs = torch.tensor([[[0.5, 0.0, 1.0], [-0.5, 0.3, 1.0], [0.0, -0.6, 1.0], [0.2, 0.5, 1.0]]])
        images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
            dirs[:, k:k + 1], torch.ones(1, 1, 3), torch.zeros(1, 1, 3)), tp.Material(0.0, 0.6, 0.0, 1.0),
            view_direction=torch.tensor([[0.0, 0.0, 1.0]]), mask=g.mask) for k in range(4)], 1)
        fit = tp.fit.recover_normals(images, tp.Lights.directional(dirs, torch.ones(1, 4, 3), torch.zeros(1, 4, 3)),
                                     torch.tensor([[0.0, 0.0, 1.0]]), mask=g.mask, steps=0, progress=False)
        fig = trust_figure(fit, g.mask)
        import matplotlib.pyplot as plt

        try:
            fig.canvas.draw()
            classes, sigma = fig.axes[:2]
            legend = classes.get_legend().get_window_extent()
            assert legend.y1 <= classes.get_window_extent().y0 + 1, (legend, classes.get_window_extent())
            assert classes.title.get_window_extent().x1 < sigma.title.get_window_extent().x0
            right = max(t.get_window_extent().x1 for t in (classes.title, sigma.title))
            assert right <= fig.bbox.x1
        finally:
            plt.close(fig)


# --------------------------------------------------------------------------------------------------- refusals


def _refused(args, capsys, option, monkeypatch, out):
    monkeypatch.setattr(tp.fit, "fit_material", lambda *a, **k: pytest.fail("fitted despite the bad input"))
    monkeypatch.setattr(tp.fit, "recover_normals", lambda *a, **k: pytest.fail("solved despite the bad input"))
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"torchphong {args[0]}: error: {option}"), lines[0]
    assert not out.exists()
    return lines[0]


@pytest.fixture
def small_files(tmp_path):
    g, lights, eye = sphere_gbuffer(16, 16), _lights(), torch.zeros(1, 3)
    image = tp.shade(g.normal, g.position, eye, lights, MATERIALS[0], ambient_light=AMBIENT, mask=g.mask)
    write_png16(image, tmp_path / "a.png")
    write_png16(image, tmp_path / "b.png")
    write_png16(torch.rand(1, 3, 16, 20), tmp_path / "wide.png")
    write_png16(torch.rand(1, 3, 20, 20), tmp_path / "big.png")
    _save_gbuffer(tmp_path / "g.npz", g, eye, lights)
    _scene_file(tmp_path / "s.json", lights, [MATERIALS[0]])
    (tmp_path / "dark.json").write_text(json.dumps({"format": "torchphong-scene", "version": 1, "lights": []}))
    (tmp_path / "notes.npz").write_text("not a G-buffer")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    return tmp_path


FIT_REFUSALS = [
    (["--images", "a.png", "--gbuffer", "g.npz"], "--images", "needs --scene"),
    (["--images", "missing.png", "--gbuffer", "g.npz", "--scene", "s.json"], "--images", "missing.png"),
    (["--images", "a.png", "wide.png", "--gbuffer", "g.npz", "--scene", "s.json"], "--images", "16 x 20"),
    (["--images", "big.png", "--gbuffer", "g.npz", "--scene", "s.json"], "--images", "20 x 20"),
    (["--images", "a.png", "b.png", "--gbuffer", "g.npz", "--scene", "s.json"], "--images", "2 image(s) for the 1"),
    (["--images", "a.png", "--gbuffer", "g.npz", "--scene", "dark.json"], "--scene", "no lights"),
    (["--images", "a.png", "--gbuffer", "notes.npz", "--scene", "s.json"], "--gbuffer", "not a zip archive"),
    (["--images", "a.png", "--gbuffer", "other.npz", "--scene", "s.json"], "--gbuffer", "missing normal"),
    (["--images", "a.png", "--gbuffer", "nothing.npz", "--scene", "s.json"], "--gbuffer", "nothing.npz"),
    (["--images", "a.png", "--gbuffer", "g.npz", "--scene", "missing.json"], "--scene", "missing.json"),
    (["--images", "a.png", "--scene", "s.json"], "--images", "has no meshes"),
    (["--gbuffer", "g.npz", "--scene", "s.json"], "--images", "expected the photographs"),
    (["--images", "a.png", "--gbuffer", "g.npz", "--scene", "s.json", "--size", "8", "8"], "--size", "default-scene"),
    (["--images", "a.png", "--gbuffer", "g.npz", "--scene", "s.json", "--shadows"], "--shadows", "light_visibility"),
    # --images takes every name after it: a mesh there is named as one, before any file is read.
    (["--images", "a.png", "b.png", "capsule.obj", "--scene", "s.json"], "--images",
     "--images: 'capsule.obj' looks like a mesh file: give MESH files before --images"),
    (["--images", "a.png", "Capsule.PLY", "--gbuffer", "g.npz", "--scene", "s.json"], "--images",
     "--images: 'Capsule.PLY' looks like a mesh file: give MESH files before --images"),
]


@pytest.mark.parametrize("args,option,detail", FIT_REFUSALS, ids=[f"{o} {d}" for _, o, d in FIT_REFUSALS])
def test_fit_refuses(small_files, monkeypatch, capsys, args, option, detail):
    monkeypatch.chdir(small_files)
    line = _refused(["fit", *args, "--out", "out"], capsys, option, monkeypatch, small_files / "out")
    assert detail in line


def test_fit_refuses_mesh_after_images(small_files, monkeypatch, capsys):
    monkeypatch.chdir(small_files)
    line = _refused(["fit", "--images", "a.png", "b.png", "capsule.obj", "--scene", "s.json", "--out", "out"], capsys,
                    "--images", monkeypatch, small_files / "out")
    assert line == "torchphong fit: error: --images: 'capsule.obj' looks like a mesh file: give MESH files before " \
                   "--images"


NORMALS_REFUSALS = [
    (["--images", "l0.png", "l1.png"], "--images", "K >= 3"),
    (["--images", "l0.png", "l1.png", "l2.png", "l3.png"], "--scene", "6 light(s) for 4 images"),
    (["--images", "l0.png", "l1.png", "l2.png", "l3.png", "l4.png", "missing.png"], "--images", "missing.png"),
    (["--images", "l0.png", "l1.png", "l2.png", "l3.png", "l4.png", "l5.png", "--gbuffer", "wrong.npz"],
     "--gbuffer", "16 x 16"),
    (["--images", "l0.png", "l1.png", "l2.png", "l3.png", "l4.png", "l5.png", "--view", "0", "0", "0"], "--view",
     "non-zero"),
    (["--images", "l0.png", "l1.png", "l2.png", "l3.png", "l4.png", "l5.png", "--threshold", "2"], "--images",
     "no pixel to solve"),
]


@pytest.mark.parametrize("args,option,detail", NORMALS_REFUSALS, ids=[f"{o} {d}" for _, o, d in NORMALS_REFUSALS])
def test_normals_refuses(stereo_files, monkeypatch, capsys, args, option, detail):
    f = stereo_files
    monkeypatch.chdir(f["tmp"])
    g = sphere_gbuffer(16, 16)
    _save_gbuffer(f["tmp"] / "wrong.npz", g, torch.zeros(1, 3), _lights())
    line = _refused(["normals", *args, "--scene", "lights.json", "--out", "out"], capsys, option, monkeypatch,
                    f["tmp"] / "out")
    assert detail in line


def test_normals_refuses_point_lights(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for k in range(3):
        write_png16(torch.rand(1, 3, 8, 8), tmp_path / f"l{k}.png")
    _scene_file(tmp_path / "s.json", _lights(), MATERIALS[:1])  # two directional lights and a point light
    line = _refused(["normals", "--images", "l0.png", "l1.png", "l2.png", "--scene", "s.json", "--view", "0", "0",
                     "1", "--out", "out"], capsys, "--scene", monkeypatch, tmp_path / "out")
    assert "light(s) 2 are not directional" in line
