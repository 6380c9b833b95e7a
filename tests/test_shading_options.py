"""``tp.ShadingOptions``: the one list of a call's non-tensor options, taken by every entry point; the old
keywords (``model=``, ``squarings=``, ``lambda_form=``, ``two_sided=``) give the same results."""

from __future__ import annotations

import pytest
import torch
from conftest import model_cases, random_gbuffer, random_lights, random_material

import torchphong as tp

CASES = model_cases()


def _scene():
    normal, position = random_gbuffer(2, 3, 4, seed=21)
    return normal, position, torch.tensor([0.2, 0.1, 3.0], dtype=torch.float64), random_lights(2, 3, seed=22), \
        random_material(2, 3, 4, seed=23)


class TestOptions:
    @pytest.mark.parametrize("model,form,squarings", CASES, ids=[f"{m}-{f}-{n}" for m, f, n in CASES])
    def test_keywords_equal_options(self, model, form, squarings):
        scene = _scene()
        keywords = dict(model=model, lambda_form=form, squarings=squarings, two_sided=True)
        options = tp.ShadingOptions(**keywords)
        image = tp.shade(*scene, options=options)
        assert torch.equal(image, tp.shade(*scene, **keywords))
        other = "phong" if model == "blinn-phong" else "blinn-phong"
        assert not torch.equal(image, tp.shade(*scene, model=other, two_sided=True))  # the options took effect
        for a, b in zip(tp.shade_terms(*scene, options=options), tp.shade_terms(*scene, **keywords)):
            assert torch.equal(a, b)
        assert torch.equal(tp.PhongShading(options)(*scene), image)
        assert torch.equal(tp.PhongShading(**keywords)(*scene), image)

    def test_options_and_keywords_together_refused(self):
        # One place for each setting, as the fits have it: a keyword beside options= is a TypeError naming it.
        base = tp.ShadingOptions(model="phong-fast", squarings=2, lambda_form="cross")
        for fn in (tp.shade, tp.shade_terms):
            with pytest.raises(TypeError, match=r"got options= and the keyword\(s\) squarings, which are fields of "
                                                r"ShadingOptions; give them in one place"):
                fn(*_scene(), options=base, squarings=4)
        with pytest.raises(TypeError, match="keyword\\(s\\) model, two_sided"):
            tp.PhongShading(base, model="phong", two_sided=True)
        assert torch.equal(tp.shade(*_scene(), options=base.replace(squarings=4)),
                           tp.shade(*_scene(), model="phong-fast", squarings=4, lambda_form="cross"))
        assert base.replace(two_sided=True) == tp.ShadingOptions("phong-fast", 2, "cross", True)
        with pytest.raises(TypeError, match="ShadingOptions.replace\\(\\) got an unexpected keyword argument 'x'"):
            base.replace(x=1)

    def test_module_positional_options(self):
        layer = tp.PhongShading("phong-fast", 4, "difference", True)
        assert layer.options == tp.ShadingOptions("phong-fast", 4, "difference", True)
        assert (layer.model, layer.squarings, layer.lambda_form, layer.two_sided) == ("phong-fast", 4, "difference",
                                                                                       True)
        with pytest.raises(TypeError, match="multiple values for argument 'squarings'"):
            tp.PhongShading("phong-fast", 4, squarings=2)

    @pytest.mark.parametrize("fn", ["shade", "shade_terms", "shade_compiled"])
    def test_unknown_keyword(self, fn):
        with pytest.raises(TypeError, match=f"{fn}\\(\\) got an unexpected keyword argument 'shininess'"):
            getattr(tp.compiled if fn == "shade_compiled" else tp, fn)(*_scene(), shininess=3.0)
        with pytest.raises(TypeError, match="unexpected keyword argument 'modle'"):
            tp.PhongShading(modle="phong")

    def test_options_type(self):
        with pytest.raises(TypeError, match="options: expected torchphong.ShadingOptions, got dict"):
            tp.shade(*_scene(), options={"model": "phong"})
        with pytest.raises(TypeError, match="options: expected torchphong.ShadingOptions, got str"):
            tp.compiled.shade_terms_compiled(*_scene(), options="phong")

    @pytest.mark.parametrize("field,value,error,match", [
        ("model", "phong2", ValueError, "model: expected one of"),
        ("lambda_form", "dots", ValueError, "lambda_form: expected one of"),
        ("squarings", 17, ValueError, "squarings: expected an int in 0..16, got 17"),
        ("squarings", 2.0, TypeError, "squarings: expected an int, got float"),
        ("two_sided", "no", TypeError, "two_sided: expected a bool, got str"),
    ])
    def test_bad_fields(self, field, value, error, match):
        with pytest.raises(error, match=match):
            tp.ShadingOptions(**{field: value})
        with pytest.raises(error, match=match):
            tp.ShadingOptions().replace(**{field: value})
        with pytest.raises(error, match=match):
            tp.shade(*_scene(), **{field: value})

    def test_frozen_and_hashable(self):
        options = tp.ShadingOptions()
        with pytest.raises(AttributeError):
            options.model = "blinn-phong"
        assert {options: 1}[tp.ShadingOptions("phong")] == 1
