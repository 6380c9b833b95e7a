"""The option keywords of ``fit_material`` and ``recover_normals``: the fields of ``FitOptions``, gathered in
``**overrides``, are the same fit as ``options=``; other keywords and other ``options`` are refused by name.

The scenes are small (12 x 12) and built here, so that these tests run in seconds on their own.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import typing

import pytest
import torch

import torchphong as tp
from torchphong.fit.options import UNSET, FitOptionKeywords
from torchphong.synthetic import sphere_gbuffer

FIELDS = [f.name for f in dataclasses.fields(tp.fit.FitOptions)]
FITS = ("fit_material", "recover_normals")


def material_scene(size=12):
    """A noisy sphere under two coloured directional lights with ambient light: every quantity is observed."""
    g = sphere_gbuffer(size, size)
    lights = tp.Lights.directional(torch.tensor([[[1.0, 1.0, 1.0], [-1.0, 0.5, 1.0]]]),
                                   torch.tensor([[[1.0, 0.9, 0.8], [0.5, 0.5, 0.6]]]), torch.ones(1, 2, 3))
    ambient = torch.full((3,), 0.3)
    image = tp.shade(g.normal, g.position, torch.zeros(3), lights,
                     tp.Material(0.1, torch.tensor([0.7, 0.4, 0.2]), 0.3, 20.0), ambient_light=ambient, mask=g.mask)
    image = image + 0.01 * torch.randn(image.shape, generator=torch.Generator().manual_seed(0))
    return g, lights, ambient, image


def material_fit(scene, **kw):
    g, lights, ambient, image = scene
    return tp.fit.fit_material(image, g.normal, g.position, torch.zeros(3), lights, ambient_light=ambient,
                               mask=g.mask, **kw)


def stereo_scene(size=12, k=4):
    """``k`` images of a shiny sphere, image ``i`` lit by directional light ``i`` alone."""
    g = sphere_gbuffer(size, size)
    az = torch.arange(k) * 2 * math.pi / k
    el = math.radians(50)
    dirs = torch.stack([torch.cos(az) * math.cos(el), torch.sin(az) * math.cos(el),
                        torch.full((k,), math.sin(el))], -1)[None]
    view = torch.tensor([[0.0, 0.0, 1.0]])
    material = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.5, 50.0)
    images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
        dirs[:, i:i + 1], torch.ones(1, 1, 3), torch.ones(1, 1, 3)), material, view_direction=view, mask=g.mask)
        for i in range(k)], 1)
    lights = tp.Lights.directional(dirs, torch.ones(1, k, 3), torch.ones(1, k, 3))
    return g, lights, view, images


def normals_fit(scene, **kw):
    g, lights, view, images = scene
    return tp.fit.recover_normals(images, lights, view, mask=g.mask, polish=2, **kw)


def call(name, **kw):
    """One fit of each kind, on its scene: ``name`` is ``"fit_material"`` or ``"recover_normals"``."""
    return material_fit(material_scene(), **kw) if name == "fit_material" else normals_fit(stereo_scene(), **kw)


class TestSameFit:
    """Every option as a keyword is the fit of the same values in ``options=``."""

    # A value other than the default for every field but the callback, the files and the process group.
    TAIL = {"optimizer": "adam", "steps": 5, "lr": 0.03, "tol": 1e-7, "progress": False, "checkpoint_every": 2,
            "nan_policy": "mask"}

    def test_material(self, tmp_path):
        scene = material_scene()
        seen: dict[str, list] = {"keywords": [], "options": []}

        def record(key):
            return lambda i, loss, m: seen[key].append((i, loss, m.diffuse.sum().item()))

        by_kw = material_fit(scene, **self.TAIL, callback=record("keywords"), checkpoint=tmp_path / "kw.pt")
        options = tp.fit.FitOptions(**self.TAIL, callback=record("options"), checkpoint=tmp_path / "opt.pt")
        by_opt = material_fit(scene, options=options)
        assert by_opt.optimizer == by_kw.optimizer == "adam" and by_opt.iterations == by_kw.iterations == 5
        assert by_opt.loss_history == by_kw.loss_history and by_opt.final_loss == by_kw.final_loss
        assert by_opt.tables.keys() == by_kw.tables.keys()
        assert all(torch.equal(by_opt.tables[q], by_kw.tables[q]) for q in by_kw.tables)
        assert all(torch.equal(by_opt.uncertainty[q], by_kw.uncertainty[q]) for q in by_kw.uncertainty)
        assert seen["options"] == seen["keywords"] and len(seen["keywords"]) == 5
        # resume= continues the same fit either way
        more = dataclasses.replace(options, steps=7, callback=None, checkpoint=None, resume=tmp_path / "opt.pt")
        resumed_kw = material_fit(scene, **(self.TAIL | {"steps": 7}), resume=tmp_path / "kw.pt")
        resumed_opt = material_fit(scene, options=more)
        assert resumed_opt.resumed_from == resumed_kw.resumed_from == 5
        assert resumed_opt.loss_history == resumed_kw.loss_history and len(resumed_opt.loss_history) == 7

    @pytest.mark.parametrize("optimizer", ["lm", "lbfgs"])
    def test_normals(self, optimizer):
        scene = stereo_scene()
        tail = self.TAIL | {"optimizer": optimizer, "steps": 3}
        normals: dict[str, list] = {"keywords": [], "options": []}
        by_kw = normals_fit(scene, **tail, callback=lambda i, loss, n: normals["keywords"].append(n))
        by_opt = normals_fit(scene, options=tp.fit.FitOptions(
            **tail, callback=lambda i, loss, n: normals["options"].append(n)))
        assert by_opt.optimizer == by_kw.optimizer == optimizer
        assert by_opt.loss_history == by_kw.loss_history and by_opt.final_loss == by_kw.final_loss
        assert torch.equal(by_opt.normal, by_kw.normal) and torch.equal(by_opt.start_normal, by_kw.start_normal)
        assert torch.equal(by_opt.material.diffuse, by_kw.material.diffuse)
        assert torch.equal(by_opt.material.specular, by_kw.material.specular)
        assert len(normals["options"]) == len(normals["keywords"]) == by_kw.iterations
        assert all(torch.equal(a, b) for a, b in zip(normals["options"], normals["keywords"]))

    @pytest.mark.parametrize("name", FITS)
    def test_defaults(self, name):
        """No keyword and ``options=None`` are ``FitOptions()``, the fit's own defaults."""
        plain = call(name, progress=False, steps=2)
        given = call(name, options=tp.fit.FitOptions(progress=False, steps=2))
        assert plain.optimizer == given.optimizer == ("lbfgs" if name == "fit_material" else "lm")
        assert plain.loss_history == given.loss_history

    @pytest.mark.parametrize("name", FITS)
    def test_unset_is_not_given(self, name):
        """The default the signatures show, passed explicitly, leaves the value to ``options``."""
        options = tp.fit.FitOptions(steps=0, progress=False)
        assert call(name, options=options, steps=UNSET, lr=UNSET).iterations == 0


class TestKeywordsAndOptions:
    """How the keywords meet ``options=``: ``dataclasses.replace`` varies an options value, keywords are its
    fields, and the two are not mixed in one call."""

    @pytest.mark.parametrize("name", FITS)
    def test_replace_is_the_keyword(self, name):
        base = tp.fit.FitOptions(optimizer="adam", steps=4, lr=0.05, progress=False)
        varied = call(name, options=dataclasses.replace(base, steps=2, lr=0.02))
        by_kw = call(name, optimizer="adam", steps=2, lr=0.02, progress=False)
        assert varied.iterations == by_kw.iterations == 2 and varied.loss_history == by_kw.loss_history

    @pytest.mark.parametrize("name", FITS)
    @pytest.mark.parametrize("field", FIELDS)
    def test_every_field_with_options_is_named(self, name, field):
        value = dataclasses.fields(tp.fit.FitOptions)[FIELDS.index(field)].default
        with pytest.raises(TypeError, match=rf"{name}: got options= and the keyword\(s\) {field}, which are "
                                            r"fields of FitOptions"):
            call(name, options=tp.fit.FitOptions(), **{field: value})


class TestRefused:
    @pytest.mark.parametrize("name", FITS)
    @pytest.mark.parametrize("with_options", [False, True])
    def test_unknown_keyword(self, name, with_options):
        """Python's own message for a keyword the function does not take (as in ``f() got an unexpected keyword
        argument 'x'``), also beside ``options=``."""
        kw = {"options": tp.fit.FitOptions(progress=False)} if with_options else {"progress": False}
        with pytest.raises(TypeError) as info:
            call(name, stepz=3, **kw)
        assert str(info.value) == f"{name}() got an unexpected keyword argument 'stepz'"

    @pytest.mark.parametrize("name", FITS)
    @pytest.mark.parametrize("options, kind", [({"steps": 3}, "dict"), (tp.fit.FitOptions, "type"),
                                               ("lbfgs", "str")])
    def test_options_of_another_type(self, name, options, kind):
        with pytest.raises(TypeError) as info:
            call(name, options=options)
        assert str(info.value) == f"options: expected torchphong.fit.FitOptions, got {kind}"

    @pytest.mark.parametrize("name", FITS)
    @pytest.mark.parametrize("field, value, error, message", [
        ("steps", 2.5, TypeError, "steps: expected an int, got float"),
        ("steps", -1, ValueError, "steps: expected >= 0, got -1"),
        ("checkpoint", 3, TypeError, "checkpoint: expected a file path (str or os.PathLike), got int"),
        ("resume", True, TypeError, "resume: expected a file path (str or os.PathLike), got bool"),
        ("nan_policy", "drop", ValueError, "nan_policy: expected one of 'raise', 'mask', got 'drop'"),
    ])
    def test_bad_values(self, name, field, value, error, message):
        """A badly typed or out-of-range value: one error, the same by keyword and in ``options``."""
        with pytest.raises(error) as by_kw:
            call(name, progress=False, **{field: value})
        with pytest.raises(error) as by_opt:
            call(name, options=tp.fit.FitOptions(progress=False, **{field: value}))
        assert str(by_kw.value) == str(by_opt.value) == message


class TestSignature:
    @pytest.mark.parametrize("name", FITS)
    def test_signature_lists_the_fields(self, name):
        """``help()`` and editors see every field as a keyword-only parameter, typed as the field, not given by
        default; the function itself gathers them in ``**overrides``."""
        fn = getattr(tp.fit, name)
        params = inspect.signature(fn).parameters
        assert list(params)[-len(FIELDS):] == FIELDS and list(params)[-len(FIELDS) - 1] == "options"
        types = {f.name: f.type for f in dataclasses.fields(tp.fit.FitOptions)}
        for field in FIELDS:
            p = params[field]
            assert p.kind is inspect.Parameter.KEYWORD_ONLY and p.default is UNSET and p.annotation == types[field]
        assert not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        code = fn.__code__
        assert code.co_flags & inspect.CO_VARKEYWORDS
        assert code.co_varnames[code.co_argcount + code.co_kwonlyargcount] == "overrides"
        assert not set(FIELDS) & set(code.co_varnames[:code.co_argcount + code.co_kwonlyargcount])

    def test_keywords_type_is_the_fields(self):
        """The ``**overrides`` type holds exactly the fields of ``FitOptions``, with their types."""
        hints = typing.get_type_hints(FitOptionKeywords)
        assert list(hints) == FIELDS and hints == typing.get_type_hints(tp.fit.FitOptions)
        assert FitOptionKeywords.__required_keys__ == frozenset()

    @pytest.mark.parametrize("name", FITS)
    def test_type_hints_resolve(self, name):
        hints = typing.get_type_hints(getattr(tp.fit, name))
        assert typing.get_args(hints["overrides"]) == (FitOptionKeywords,)  # Unpack[FitOptionKeywords]
        assert hints["options"] == (tp.fit.FitOptions | None)
