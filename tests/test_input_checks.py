"""Input checks at the front door: every argument of tp.shade and every field of tp.Lights and tp.Material (shape,
dtype, batch size, value range), material constants and the compute dtype's range, light fields whose light count
is 1 where the scene has more, mirror-image cameras. Each bad input is a ValueError or TypeError naming the
argument, raised before any work."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from kornia.geometry.camera import PinholeCamera

import torchphong as tp
from torchphong.camera import check_camera, look_at
from torchphong.gbuffer import from_depth, from_mesh
from torchphong.onnx.interface import check_inputs
from torchphong.testing import example_inputs, random_gbuffer, random_lights, random_material

FIELDS = ("ambient", "diffuse", "specular", "shininess", "emission")
FLOAT32_MAX = float(torch.finfo(torch.float32).max)


def flat_scene(dtype):
    """One pixel with normal +z lit and seen along +z: the image is k_e + k_d + k_s exactly (i_d = i_s = 1)."""
    n = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).view(1, 3, 1, 1)
    lights = tp.Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]], dtype=dtype), torch.ones(1, 1, 3, dtype=dtype),
                                   torch.ones(1, 1, 3, dtype=dtype))
    return n, torch.zeros(1, 3, 1, 1, dtype=dtype), torch.tensor([0.0, 0.0, 5.0], dtype=dtype), lights


def material_with(field: str, value: float) -> tp.Material:
    values = dict(ambient=0.1, diffuse=0.5, specular=0.25, shininess=8.0, emission=0.0)
    values[field] = value
    return tp.Material(**values)


class TestMaterialConstantRange:
    @pytest.mark.parametrize("field", FIELDS)
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16], ids=str)
    def test_beyond_the_compute_dtype_is_an_error(self, field, dtype):
        # float16 and bfloat16 are computed in float32, so the float32 range is what counts for all three.
        n, p, cam, lights = flat_scene(dtype)
        too_large = float(np.nextafter(np.float64(FLOAT32_MAX), np.inf))
        for value in (1e39, too_large, *(() if field == "shininess" else (-1e39,))):
            material = material_with(field, value)
            for shade in (tp.shade, tp.shade_terms):
                with pytest.raises(ValueError, match=rf"^material\.{field}: expected a float of magnitude at most "
                                                     r"3\.40282e\+38 \(the float32 range\), got "):
                    shade(n, p, cam, lights, material)

    @pytest.mark.parametrize("field", ["diffuse", "specular", "emission"])
    def test_float64_takes_it(self, field):
        # Within float64's range: the closed form k_e + k_d + k_s, with the large constant in it.
        n, p, cam, lights = flat_scene(torch.float64)
        image = tp.shade(n, p, cam, lights, material_with(field, 1e39))
        rest = {"diffuse": 0.25, "specular": 0.5, "emission": 0.75}[field]
        torch.testing.assert_close(image, torch.full_like(image, 1e39 + rest), rtol=1e-15, atol=0.0)

    def test_the_largest_float32_passes(self):
        n, p, cam, lights = flat_scene(torch.float32)
        image = tp.shade(n, p, cam, lights, material_with("shininess", FLOAT32_MAX))
        # cos = 1 exactly on this pixel, so the specular factor stays 1 at any shininess.
        torch.testing.assert_close(image, torch.full_like(image, 0.75))

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 10**400], ids=["nan", "inf", "-inf", "int"])
    @pytest.mark.parametrize("field", FIELDS)
    def test_not_finite_is_refused_at_construction(self, field, value):
        with pytest.raises(ValueError, match=rf"^material\.{field}: expected a finite float, got "):
            material_with(field, value)

    def test_onnx_inputs_check_the_graph_dtype(self):
        n, p, cam, lights = flat_scene(torch.float32)
        with pytest.raises(ValueError, match=r"^material\.diffuse: .* \(the float32 range\), got 1e\+39"):
            tp.onnx.inputs(n, p, cam, lights, material_with("diffuse", 1e39))
        # 7e4 is a float32 but not a float16 (largest 65504): the float16 graph would hold inf.
        assert tp.onnx.inputs(n, p, cam, lights, material_with("specular", 7e4))["material_specular"].item() == 7e4
        with pytest.raises(ValueError, match=r"^material\.specular: .* 65504 \(the float16 range\), got 70000"):
            tp.onnx.inputs(n, p, cam, lights, material_with("specular", 7e4), dtype=torch.float16)

    def test_spot_exponent_beyond_the_dtype(self):
        p = torch.tensor([[[0.0, 0.0, 3.0]]])
        with pytest.raises(ValueError, match=r"^exponent: expected at most 3\.40282e\+38 \(the float32 range\)"):
            tp.Lights.spot(p, -p, 30.0, 1e39, torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        assert tp.Lights.spot(p.double(), -p.double(), 30.0, 1e39, torch.ones(1, 1, 3, dtype=torch.float64),
                              torch.ones(1, 1, 3, dtype=torch.float64)).spot_exponent.item() == 1e39


LIGHT_FIELDS = {"diffuse": (3,), "specular": (3,), "ambient": (3,), "attenuation": (3,), "spot_direction": (3,),
                "spot_cos_cutoff": (), "spot_exponent": ()}


def light_fields(b: int, m: int) -> dict[str, torch.Tensor]:
    """Valid values of every Lights field for ``b`` scenes of ``m`` point lights."""
    position = torch.tensor([0.0, 0.0, 3.0, 1.0]).expand(b, m, 4)
    fields = {name: torch.full((b, m, *tail), 0.5) for name, tail in LIGHT_FIELDS.items()}
    fields["attenuation"] = torch.tensor([1.0, 0.0, 0.0]).expand(b, m, 3)
    return {"position": position, **fields}


class TestLightsLightCount:
    # M must match exactly; only B broadcasts. A field of one light where there are three would otherwise pass
    # construction and fail inside the shading's matrix products.
    @pytest.mark.parametrize("field", list(LIGHT_FIELDS))
    def test_one_light_where_there_are_three(self, field):
        fields = light_fields(1, 3)
        fields[field] = fields[field][:, :1]
        with pytest.raises(ValueError, match=rf"^lights\.{field}: expected shape \(B, M.*\) with M=3, got \(1, 1"):
            tp.Lights(**fields)

    @pytest.mark.parametrize("field", list(LIGHT_FIELDS))
    def test_three_lights_where_the_position_has_one(self, field):
        fields = light_fields(1, 1)
        fields[field] = light_fields(1, 3)[field]
        with pytest.raises(ValueError, match=rf"^lights\.{field}: expected shape \(B, M.*\) with M=1, got \(1, 3"):
            tp.Lights(**fields)

    def test_batch_of_one_still_broadcasts(self):
        n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(2, 3, 1, 1)
        fields = light_fields(2, 3)
        fields["diffuse"] = torch.tensor([0.5, 0.25, 0.125]).expand(1, 3, 3)  # B = 1: shared by both scenes
        fields["spot_direction"] = torch.tensor([0.0, 0.0, -1.0]).expand(1, 3, 3)  # straight down at the pixel
        lights = tp.Lights(**fields)
        out = tp.shade(n, torch.zeros(2, 3, 1, 1), torch.tensor([0.0, 0.0, 3.0]), lights,
                       tp.Material(0.0, 1.0, 0.0, 1.0))
        # Three lights straight above the normal, inside their cones with spot factor 1: k_d sum(i_d) per channel.
        expected = torch.tensor([1.5, 0.75, 0.375]).view(1, 3, 1, 1).expand(2, 3, 1, 1)
        torch.testing.assert_close(out, expected)


class TestCheckInputsLightCount:
    LIGHT_PORTS = ("light_diffuse", "light_specular", "light_ambient", "light_attenuation", "light_spot_direction",
                   "light_spot_cos_cutoff", "light_spot_exponent")

    @pytest.mark.parametrize("name", LIGHT_PORTS)
    def test_one_light_where_there_are_three(self, name):
        x = example_inputs(2, 3, 4, 3)
        with pytest.raises(ValueError, match=rf"^x: {name}: expected shape \(B, M.*\) with M=3, got \(2, 1"):
            check_inputs({**x, name: x[name][:, :1]}, torch.float32, "x")

    def test_position_of_one_light_where_the_others_have_three(self):
        x = example_inputs(2, 3, 4, 3)
        with pytest.raises(ValueError, match=r"^x: light_diffuse: expected shape \(B, M, 3\) with M=1, got \(2, 3"):
            check_inputs({**x, "light_position": x["light_position"][:, :1]}, torch.float32, "x")


def mirrored(cam: PinholeCamera, flip: tuple[float, float, float], noise: float = 0.0) -> PinholeCamera:
    """``cam`` with its rotation's rows scaled by ``flip`` (and rounding-size noise added): ``det`` times
    ``prod(flip)``."""
    ext = cam.extrinsics.clone()
    ext[:, :3, :] = torch.tensor(flip).view(1, 3, 1) * ext[:, :3, :]
    ext[:, :3, :3] += noise * torch.randn(3, 3, generator=torch.Generator().manual_seed(0))
    return PinholeCamera(cam.intrinsics, ext, cam.height, cam.width)


class TestCameraReflection:
    @pytest.mark.parametrize("flip", [(-1.0, 1.0, 1.0), (1.0, -1.0, 1.0), (-1.0, -1.0, -1.0)],
                             ids=["mirror-x", "mirror-y", "point-reflection"])
    def test_reflection_is_an_error(self, flip):
        cam = look_at((1.0, 2.0, 4.0), height=8, width=8)
        for bad in (mirrored(cam, flip), mirrored(cam, flip, noise=1e-3)):
            for fn in (check_camera, lambda c: from_mesh(trimesh.creation.icosphere(1), c),
                       lambda c: from_depth(torch.ones(1, 1, 8, 8), c)):
                with pytest.raises(ValueError, match=r"^camera: expected .* R a rotation \(det R = \+1\), got a "
                                                     r"reflection: det R = \[-[01]\.\d+\]$"):
                    fn(bad)

    def test_rotations_beside_it_pass(self):
        cam = look_at((1.0, 2.0, 4.0), height=8, width=8)
        # Two rows flipped: a rotation by 180 degrees about the third axis, one sign away from mirror-x.
        for good in (cam, mirrored(cam, (-1.0, -1.0, 1.0)), mirrored(cam, (1.0, -1.0, -1.0), noise=1e-3)):
            assert check_camera(good) == (8, 8)
        for low in (torch.float16, torch.bfloat16):  # stored once in low precision, read back as float32
            rounded = [x.to(low).float() for x in (cam.intrinsics, cam.extrinsics)]
            assert check_camera(PinholeCamera(*rounded, cam.height, cam.width)) == (8, 8)
            with pytest.raises(ValueError, match="reflection"):
                check_camera(mirrored(PinholeCamera(*rounded, cam.height, cam.width), (1.0, 1.0, -1.0)))

    def test_batch_names_the_mirrored_camera(self):
        cams = look_at(torch.tensor([[1.0, 2.0, 4.0], [0.0, 1.0, 3.0]]), height=8, width=8)
        ext = cams.extrinsics.clone()
        ext[1, 0] = -ext[1, 0]
        with pytest.raises(ValueError, match=r"det R = \[1\.0, -1\.0\]"):
            check_camera(PinholeCamera(cams.intrinsics, ext, cams.height, cams.width))


# ------------------------------------------------------------------------------ one checks module, one trace test
def unreadable(monkeypatch) -> list[torch.Tensor]:
    """Make ``values_readable`` say no everywhere in the checks module; the tensors it was asked about."""
    import torchphong._checks as checks

    asked: list[torch.Tensor] = []

    def no(t: torch.Tensor) -> bool:
        asked.append(t)
        return False

    monkeypatch.setattr(checks, "values_readable", no)
    return asked


def reading_fails(monkeypatch) -> None:
    """Make every way a check reads a tensor's values fail the test."""
    for name in ("__bool__", "item", "tolist", "__float__", "__int__"):
        monkeypatch.setattr(torch.Tensor, name, lambda self, *a, **k: pytest.fail("a value was read"))


class TestValuesReadOnlyWhereFree:
    def test_check_camera_does_not_read_a_camera_that_is_not_free(self, monkeypatch):
        # A mirrored camera is refused where its values can be read; where they cannot, only its layout is
        # checked, and the image size the caller builds is the one value read.
        bad = mirrored(look_at((1.0, 2.0, 4.0), height=8, width=8), (1.0, 1.0, -1.0))
        with pytest.raises(ValueError, match="reflection"):
            check_camera(bad)
        asked = unreadable(monkeypatch)
        assert check_camera(bad) == (8, 8)
        assert len(asked) == 1  # the camera's first tensor, and nothing after it
        with pytest.raises(TypeError, match="camera: expected a kornia"):
            check_camera(None)

    def test_from_depth_does_not_read_a_camera_that_is_not_free(self, monkeypatch):
        bad = mirrored(look_at((1.0, 2.0, 4.0), height=8, width=8), (1.0, 1.0, -1.0))
        with pytest.raises(ValueError, match="reflection"):
            from_depth(torch.ones(1, 1, 8, 8), bad)
        unreadable(monkeypatch)
        import torchphong._checks as checks

        monkeypatch.setattr(checks, "check_camera_values", lambda *a, **k: pytest.fail("camera values read"))
        g = from_depth(torch.ones(1, 1, 8, 8), bad)
        assert g.shape == (1, 8, 8)
        # Its size is not read either: a size other than the depth's is not seen.
        assert from_depth(torch.ones(1, 1, 4, 4), bad).shape == (1, 4, 4)

    def test_look_at_does_not_read_coordinates_that_are_not_free(self, monkeypatch):
        with pytest.raises(ValueError, match="eye: expected finite coordinates"):
            look_at((math.nan, 0.0, 3.0))
        with pytest.raises(ValueError, match="eye, target: expected target != eye"):
            look_at((0.0, 0.0, 0.0))
        unreadable(monkeypatch)
        reading_fails(monkeypatch)
        assert look_at((math.nan, 0.0, 3.0), height=4, width=4).batch_size == 1
        assert look_at((0.0, 0.0, 0.0), height=4, width=4).batch_size == 1

    def test_fit_nan_policy_raise_reads_on_every_device(self, monkeypatch):
        # A fit syncs on its loss every step: "raise" keeps its promise where values_readable says no (as on an
        # accelerator), rather than leaving the pixel out silently.
        from torchphong._checks import finite_weight

        observed = torch.tensor([1.0, math.nan]).view(2, 1, 1, 1)
        valid = torch.ones(2, 1, 1, 1, dtype=torch.bool)
        for readable in (True, False):
            if not readable:
                unreadable(monkeypatch)
            with pytest.raises(ValueError, match=r"observed: 1 pixel\(s\) to fit hold NaN or Inf"):
                finite_weight(observed, valid, "raise")
        assert finite_weight(observed, valid, "mask").flatten().tolist() == [True, False]

    def test_meta_tensors_are_not_read(self):
        # Meta tensors have no values: the checks must take them without a read (which would raise).
        from torchphong._checks import check_vectors, finite_weight

        check_vectors(torch.zeros(1, 3, device="meta"), "eye", torch.float32)
        observed = torch.zeros(2, 3, 1, 1, device="meta")
        assert finite_weight(observed, torch.ones(2, 1, 1, 1, dtype=torch.bool, device="meta"), "raise").is_meta


class TestOneTraceQuestion:
    def test_the_planner_asks_the_checks_module(self, monkeypatch):
        import torchphong._checks as checks
        import torchphong._execution as execution

        assert not execution._traced()
        monkeypatch.setattr(checks, "tracing", lambda: True)
        assert execution._traced()

    def test_values_readable_asks_it(self, monkeypatch):
        import torchphong._checks as checks

        assert checks._tracing is checks.tracing
        assert checks.values_readable(torch.zeros(1))
        monkeypatch.setattr(checks, "_tracing", lambda: True)
        assert not checks.values_readable(torch.zeros(1))

    def test_no_other_spelling_in_the_package(self):
        # The planner asks torch.compiler.is_compiling() itself only to pick the fused kernel under compile.
        from pathlib import Path

        root = Path(tp.__file__).resolve().parent
        for path in sorted(root.rglob("*.py")):
            text = path.read_text()
            name = path.relative_to(root).as_posix()
            for spelling in ("is_tracing(", "is_in_onnx_export(", "is_exporting(", "is_compiling("):
                if spelling in text and name != "_checks.py":
                    assert (name, spelling) == ("_execution.py", "is_compiling("), f"{name} asks {spelling}"


class TestLightsCheckedOnce:
    def test_resolved_does_not_check_again(self, monkeypatch):
        import torchphong._checks as checks
        import torchphong.lights as lights_module

        calls = []

        def counting(lights):
            calls.append(lights)
            checks.check_lights(lights)

        monkeypatch.setattr(lights_module, "check_lights", counting)
        fields = light_fields(2, 3)
        lights = tp.Lights(fields["position"], fields["diffuse"], fields["specular"])
        assert len(calls) == 1
        full = lights.resolved()
        full.resolved()
        n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        tp.shade(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 3.0]), lights, tp.Material(0.1, 0.5, 0.5, 8.0))
        assert calls == [lights]

    def test_resolved_fields_are_the_defaults(self):
        fields = light_fields(2, 3)
        lights = tp.Lights(fields["position"].double(), fields["diffuse"].double(), fields["specular"].double())
        full = lights.resolved()
        assert isinstance(full, tp.Lights) and full.position is lights.position and full.diffuse is lights.diffuse
        expected = {"ambient": torch.zeros(2, 3, 3), "attenuation": torch.tensor([1.0, 0.0, 0.0]).expand(2, 3, 3),
                    "spot_direction": torch.zeros(2, 3, 3), "spot_cos_cutoff": torch.full((2, 3), -1.0),
                    "spot_exponent": torch.zeros(2, 3)}
        for name, value in expected.items():
            torch.testing.assert_close(getattr(full, name), value.double(), rtol=0, atol=0)
        # The copy is one a user could have made: checking it again finds nothing.
        from torchphong._checks import check_lights

        check_lights(full)
        given = tp.Lights(**{**fields, "spot_exponent": torch.full((2, 3), 2.0)})
        assert all(getattr(given.resolved(), n) is getattr(given, n) for n in fields)


class TestException:
    def _args(self):
        n, p = random_gbuffer(2, 3, 4)
        return n, p, torch.zeros(3, dtype=torch.float64), random_lights(2, 2), random_material(2, 3, 4)

    @pytest.mark.parametrize(
        "mutate,exc,match",
        [
            (lambda a: a.update(normal=a["normal"][0]), ValueError,
             r"normal: expected shape \(B, 3, H, W\), got \(3, 3, 4\)"),
            (lambda a: a.update(normal=a["normal"][:, :2]), ValueError, r"normal: .*got \(2, 2, 3, 4\)"),
            (lambda a: a.update(position=a["position"][..., :3]), ValueError,
             r"position: expected shape \(B, 3, 3, 4\)"),
            (lambda a: a.update(camera_position=torch.zeros(2, 4, dtype=torch.float64)), ValueError, "camera_position"),
            (lambda a: a.update(camera_position=torch.zeros(5, 3, dtype=torch.float64)), ValueError, "batch size 5"),
            (lambda a: a.update(position=a["position"].float()), TypeError, r"position: expected dtype torch.float64"),
            (lambda a: a.update(normal=a["normal"].long()), TypeError, "normal: expected a floating point"),
            (lambda a: a.update(normal=a["normal"].tolist()), TypeError, "normal: expected a torch.Tensor"),
            (lambda a: a.update(lights="sun"), TypeError, "lights: expected torchphong.Lights"),
            (lambda a: a.update(material=0.5), TypeError, "material: expected torchphong.Material"),
            (lambda a: a.update(model="gouraud"), ValueError, "model: expected one of"),
            (lambda a: a.update(lambda_form="taylor"), ValueError, "lambda_form"),
            (lambda a: a.update(squarings=17), ValueError, r"squarings: expected an int in 0..16, got 17"),
            (lambda a: a.update(squarings=-1), ValueError, "squarings"),
            (lambda a: a.update(camera_position=None), ValueError, "exactly one of them, got neither"),
            (lambda a: a.update(view_direction=torch.zeros(2, 3, dtype=torch.float64)), ValueError, "got both"),
            (lambda a: a.update(mask=torch.ones(2, 1, 4, 3)), ValueError, "mask: expected shape"),
            (lambda a: a.update(ambient_light=torch.zeros(2, 4, dtype=torch.float64)), ValueError, "ambient_light"),
            (lambda a: a.update(background=torch.zeros(4, dtype=torch.float64)), ValueError, "background"),
            (lambda a: a.update(material=tp.Material(0.1, torch.zeros(2, 3, 5, 4, dtype=torch.float64), 0.1, 1.0)),
             ValueError, r"material.diffuse: expected a 4-D tensor broadcastable to \(B, 3, H, W\) = \(2, 3, 3, 4\)"),
            (lambda a: a.update(material=tp.Material(0.1, 0.1, 0.1, torch.ones(1, 1, 3, 4))), TypeError,
             "material.shininess: expected dtype torch.float64"),
        ],
    )
    def test_exception(self, mutate, exc, match):
        n, p, cam, lights, mat = self._args()
        args = dict(normal=n, position=p, camera_position=cam, lights=lights, material=mat)
        mutate(args)
        with pytest.raises(exc, match=match):
            tp.shade(args.pop("normal"), args.pop("position"), args.pop("camera_position"), args.pop("lights"),
                     args.pop("material"), **args)

    def test_lights_exceptions(self):
        one = torch.ones(1, 2, 3)
        with pytest.raises(ValueError, match=r"lights.position: expected shape \(B, M, 4\), got \(1, 2, 3\)"):
            tp.Lights(one, one, one)
        with pytest.raises(ValueError, match=r"lights.diffuse: expected shape \(B, M, 3\) with M=2"):
            tp.Lights(torch.ones(1, 2, 4), torch.ones(1, 3, 3), one)
        with pytest.raises(ValueError, match=r"lights.specular: .*B=2 \(or 1\)"):
            tp.Lights(torch.ones(2, 2, 4), one, torch.ones(3, 2, 3))
        with pytest.raises(TypeError,
                           match=r"lights.ambient: expected dtype torch.float32 \(the dtype of lights.position\)"):
            tp.Lights(torch.ones(1, 2, 4), one, one, ambient=one.double())
        with pytest.raises(ValueError, match=r"lights.spot_cos_cutoff: expected shape \(B, M\)"):
            tp.Lights(torch.ones(1, 2, 4), one, one, spot_cos_cutoff=torch.ones(1, 3))
        with pytest.raises(ValueError, match="exponent: expected >= 0"):
            tp.Lights.spot(one, one, 30.0, -1.0, one, one)
        with pytest.raises(ValueError, match="at least one"):
            tp.Lights.cat([])

    def test_material_exceptions(self):
        with pytest.raises(ValueError, match="material.shininess: expected >= 0, got -1.0"):
            tp.Material(0.1, 0.5, 0.5, -1.0)
        with pytest.raises(ValueError, match=r"material.diffuse: .*got shape \(2, 3\)"):
            tp.Material(0.1, torch.ones(2, 3), 0.5, 1.0)
        with pytest.raises(ValueError, match=r"material.shininess: .*\(B, 1, H, W\)"):
            tp.Material(0.1, 0.5, 0.5, torch.ones(1, 3, 1, 1))
        with pytest.raises(TypeError, match="material.ambient: expected a float or a tensor, got str"):
            tp.Material("red", 0.5, 0.5, 1.0)

    NAN, INF = float("nan"), float("inf")

    @pytest.mark.parametrize("w", [0.5, 2.0, -1.0, NAN, INF])
    def test_light_w_other_than_0_and_1_is_rejected(self, w):
        position = torch.tensor([[[0.0, 0.0, 3.0, 1.0], [1.0, 1.0, 1.0, w]]])
        with pytest.raises(ValueError, match=rf"lights.position: expected w = position\[..., 3\] to be 0 .*or 1 "
                                             rf".*got {w} at index \(0, 1\)"):
            tp.Lights(position, torch.ones(1, 2, 3), torch.ones(1, 2, 3))

    @pytest.mark.parametrize("att", [(0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (1.0, -0.1, 0.0), (1.0, 0.0, -1e-9),
                                     (NAN, 0.0, 0.0), (1.0, 0.0, NAN)])
    def test_attenuation_negative_all_zero_or_nan_is_rejected(self, att):
        one = torch.ones(1, 2, 3)
        position = torch.tensor([[[0.0, 0.0, 3.0, 1.0], [0.0, 0.0, 2.0, 1.0]]])
        with pytest.raises(ValueError, match=r"lights.attenuation: expected coefficients \(c, l, q\) >= 0, not all "
                                             r"zero .*at index \(0, 1\)"):
            tp.Lights(position, one, one, attenuation=torch.tensor([[[1.0, 0.0, 0.0], att]]))
        with pytest.raises(ValueError, match="lights.attenuation"):
            tp.Lights.point(position[..., :3], one, one, attenuation=torch.tensor([[[1.0, 0.0, 0.0], att]]))

    def test_attenuation_accepted_neighbours(self):
        one = torch.ones(1, 3, 3)
        position = torch.tensor([[[0.0, 0.0, 3.0, 1.0], [0.0, 0.0, 2.0, 1.0], [0.0, 0.0, 1.0, 0.0]]])
        # Any one positive coefficient keeps the denominator positive (q alone: the inverse square law); a
        # directional light is never attenuated, so zero padding (w = 0, all fields zero) stays valid.
        att = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 1e-30, 0.0], [0.0, 0.0, 0.0]]])
        tp.Lights(position, one, one, attenuation=att)
        tp.Lights(torch.zeros(1, 3, 4), torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), torch.zeros(1, 3, 3),
                  torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), torch.zeros(1, 3), torch.zeros(1, 3))

    @pytest.mark.parametrize("cutoff", [1.0 + 1e-6, -1.5, 2.0, NAN, INF, -INF])
    def test_spot_cos_cutoff_outside_minus_one_one_is_rejected(self, cutoff):
        one = torch.ones(1, 2, 3)
        with pytest.raises(ValueError, match=r"lights.spot_cos_cutoff: expected a cosine in \[-1, 1\], got .* at "
                                             r"index \(0, 1\)"):
            tp.Lights(torch.tensor([[[0.0, 0.0, 3.0, 1.0]] * 2]), one, one, spot_direction=-one,
                      spot_cos_cutoff=torch.tensor([[0.5, cutoff]]))
        # The boundaries are valid cones: a full sphere and a single ray.
        tp.Lights(torch.tensor([[[0.0, 0.0, 3.0, 1.0]] * 2]), one, one, spot_direction=-one,
                  spot_cos_cutoff=torch.tensor([[-1.0, 1.0]]))

    @pytest.mark.parametrize("value", [NAN, INF])
    def test_spot_degrees_and_exponent_must_be_finite(self, value):
        one = torch.ones(1, 1, 3)
        with pytest.raises(ValueError, match=f"cutoff_degrees: expected a finite number, got {value}"):
            tp.Lights.spot(one, -one, value, 1.0, one, one)
        with pytest.raises(ValueError, match=f"exponent: expected a finite number, got {value}"):
            tp.Lights.spot(one, -one, 30.0, value, one, one)
        with pytest.raises(ValueError, match="lights.spot_cos_cutoff: .*got nan"):
            tp.Lights.spot(one, -one, torch.full((1, 1), math.nan), 1.0, one, one)

    def test_light_values_are_not_read_where_that_is_not_free(self, monkeypatch):
        # Under tracing (and on accelerators) the values are symbolic or far away: nothing is checked there.
        import torchphong._checks as checks

        monkeypatch.setattr(checks, "_tracing", lambda: True)
        one = torch.ones(1, 1, 3)
        tp.Lights(torch.tensor([[[0.0, 0.0, 1.0, 0.5]]]), one, one, attenuation=torch.zeros(1, 1, 3),
                  spot_cos_cutoff=torch.full((1, 1), 3.0))
        assert not checks.values_readable(torch.zeros(1, device="meta"))

    @pytest.mark.parametrize("sizes", [(1, 4, 2), (4, 1, 2), (1, 2, 4), (1, 1, 1, 3, 2)])
    def test_lights_batch_sizes_must_broadcast(self, sizes):
        names = ["position", "diffuse", "specular", "ambient", "attenuation"]
        fields = {name: torch.ones(b, 2, 4 if name == "position" else 3) for name, b in zip(names, sizes)}
        first = next(n for n, b in zip(names, sizes) if b != 1)
        culprit = [(n, b) for n, b in zip(names, sizes) if b not in (1, fields[first].shape[0])][0]
        size = fields[first].shape[0]
        with pytest.raises(ValueError, match=rf"lights.{culprit[0]}: (batch size {culprit[1]} does not broadcast "
                                             rf"with lights.{first} \(batch size {size}\)|expected shape)"):
            tp.Lights(**fields)

    @pytest.mark.parametrize("bad", ["no", 1, 0, None, torch.tensor(True)])
    def test_two_sided_must_be_a_bool(self, bad):
        n, p, cam, lights, mat = self._args()
        with pytest.raises(TypeError, match=f"two_sided: expected a bool, got {type(bad).__name__}"):
            tp.shade(n, p, cam, lights, mat, two_sided=bad)
        with pytest.raises(TypeError, match="two_sided: expected a bool"):
            tp.shade_terms(n, p, cam, lights, mat, two_sided=bad)
        with pytest.raises(TypeError, match="two_sided: expected a bool"):
            tp.PhongShading(two_sided=bad)
        with pytest.raises(TypeError, match="two_sided: expected a bool"):
            tp.shade_compiled(n, p, cam, lights, mat, two_sided=bad)  # rejected before anything compiles

    @pytest.mark.parametrize("value", [NAN, INF, -INF])
    def test_material_numbers_must_be_finite(self, value):
        with pytest.raises(ValueError, match=f"material.shininess: expected a finite float, got {value}"):
            tp.Material(0.1, 0.5, 0.5, value)
        for field in ("ambient", "diffuse", "specular", "emission"):
            kw = {"ambient": 0.1, "diffuse": 0.5, "specular": 0.5, "shininess": 8.0, field: value}
            with pytest.raises(ValueError, match=f"material.{field}: expected a finite float, got {value}"):
                tp.Material(**kw)
        tp.Material(0.1, 0.5, 0.5, 0.0)  # the neighbours that are valid: shininess 0 and large
        tp.Material(0.1, 0.5, 0.5, 1e30)

    @pytest.mark.parametrize("value", [0.5, 2.0, -1.0, NAN, INF])
    def test_mask_values_other_than_0_and_1_are_rejected(self, value):
        n, p, cam, lights, mat = self._args()
        for dtype in (torch.float32, torch.float64):
            mask = torch.ones(2, 1, 3, 4, dtype=dtype)
            mask[1, 0, 2, 1] = value
            with pytest.raises(ValueError, match=rf"mask: expected a bool mask or the values 0 and 1, got {value} at "
                                                 rf"index \(1, 0, 2, 1\)"):
                tp.shade(n, p, cam, lights, mat, mask=mask)
            with pytest.raises(ValueError, match="mask: expected a bool mask"):
                tp.shade_terms(n, p, cam, lights, mat, mask=mask)

    def test_mask_0_1_of_any_dtype_equals_bool(self):
        n, p, cam, lights, mat = self._args()
        mask = torch.rand(2, 1, 3, 4, generator=torch.Generator().manual_seed(0)) > 0.4
        ref = tp.shade(n, p, cam, lights, mat, mask=mask)
        for dtype in (torch.float32, torch.float64, torch.uint8, torch.int64):
            torch.testing.assert_close(tp.shade(n, p, cam, lights, mat, mask=mask.to(dtype)), ref, rtol=0, atol=0)

    def test_nothing_computed_before_errors(self, monkeypatch):
        import torchphong.shading as shading

        called = []
        monkeypatch.setattr(shading, "render_call", lambda *a, **k: called.append(1))
        n, p, cam, lights, mat = self._args()
        with pytest.raises(ValueError):
            tp.shade(n, p, cam, lights, mat, mask=torch.ones(1, 1, 9, 9))
        assert not called
