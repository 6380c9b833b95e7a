"""Colour output: sRGB encoding and decoding (kornia), exposure, clamping, grids, difference images, PNG files."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from torchphong.color import difference_image, from_srgb, image_grid, load_png, save_png, to_srgb, to_uint8


def srgb_reference(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1), written plainly."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


class TestToSrgb:
    def test_smoke(self, dtype):
        x = torch.rand(2, 3, 4, 5, dtype=dtype, generator=torch.Generator().manual_seed(0))
        out = to_srgb(x)
        assert out.shape == (2, 3, 4, 5) and out.dtype == dtype
        # measured: 1.2e-7 (float32), 2.2e-16 (float64)
        np.testing.assert_allclose(out.double().numpy(), srgb_reference(x.double().numpy()), rtol=0,
                                   atol=4 * torch.finfo(dtype).eps)

    def test_unit(self):
        x = np.linspace(-0.5, 2.0, 61)
        image = torch.from_numpy(np.tile(x, (1, 3, 1, 1)))
        # float64, measured: 1.1e-16
        torch.testing.assert_close(to_srgb(image)[0, 0, 0].numpy(), srgb_reference(x), rtol=0, atol=1e-15)
        torch.testing.assert_close(to_srgb(image, exposure=0.5)[0, 0, 0].numpy(), srgb_reference(0.5 * x),
                                   rtol=0, atol=1e-15)

    def test_inverse(self, dtype):
        x = torch.rand(1, 3, 6, 6, dtype=dtype, generator=torch.Generator().manual_seed(0))
        # measured: 1.2e-7 (float32), 3.3e-16 (float64) absolute on values in [0, 1)
        eps = torch.finfo(dtype).eps
        torch.testing.assert_close(from_srgb(to_srgb(x)), x, rtol=0, atol=8 * eps)

    def test_exception(self):
        with pytest.raises(ValueError, match="image"):
            to_srgb(torch.rand(3, 4, 4))
        with pytest.raises(ValueError, match="exposure"):
            to_srgb(torch.rand(1, 3, 2, 2), exposure=0.0)
        with pytest.raises(TypeError, match="image"):
            from_srgb(np.zeros((1, 3, 2, 2)))


class TestImageGrid:
    def test_cardinality(self):
        images = torch.arange(5.0).view(5, 1, 1, 1).expand(5, 3, 4, 6)
        grid = image_grid(images, columns=3, pad=2)
        assert grid.shape == (3, 2 * 4 + 2, 3 * 6 + 2 * 2)
        # image 4 sits in row 1, column 1; padding stays 0
        assert bool((grid[:, 6:10, 8:14] == 4).all()) and bool((grid[:, 4:6] == 0).all())

    def test_difference_image(self):
        a = torch.zeros(2, 3, 3, 3)
        b = a.clone()
        b[0, 1, 1, 1] = 0.1
        b[1, 2, 0, 0] = -0.5
        d = difference_image(a, b, gain=4.0)
        assert d.shape == (2, 3, 3, 3)
        torch.testing.assert_close(d[0, :, 1, 1], torch.full((3,), 0.4))
        torch.testing.assert_close(d[1, :, 0, 0], torch.ones(3))  # clamped
        assert float(d[0].sum()) == pytest.approx(1.2)
        with pytest.raises(ValueError, match="shape"):
            difference_image(a, b[:1])
        with pytest.raises(ValueError, match="gain"):
            difference_image(a, b, gain=-1.0)


class TestPng:
    def test_round_trip(self, tmp_path):
        x = torch.rand(1, 3, 5, 7, dtype=torch.float64)
        path = save_png(x[0], tmp_path / "x.png")
        with Image.open(path) as im:
            assert im.size == (7, 5) and im.mode == "RGB"
            stored = np.asarray(im)
        # the file holds the sRGB encoding rounded to 8 bits
        ref = np.round(srgb_reference(x[0].permute(1, 2, 0).numpy()) * 255)
        assert np.abs(stored.astype(np.float64) - ref).max() <= 1
        back = load_png(path, dtype=torch.float64)
        assert back.shape == (1, 3, 5, 7)
        assert float((to_srgb(back) - to_srgb(x)).abs().max()) <= 1.0 / 255 + 1e-6
        stored_01 = torch.from_numpy(stored / 255.0).permute(2, 0, 1)[None].float()
        assert torch.equal(load_png(path, linear=False), stored_01)

    def test_batch_grid(self, tmp_path):
        levels = torch.tensor([0.5, 0.25, 0.1, 1.0], dtype=torch.float64)
        path = save_png(levels.view(4, 1, 1, 1).expand(4, 3, 3, 5), tmp_path / "grid.png", columns=2)
        with Image.open(path) as im:
            assert im.size == (2 * 5 + 2, 2 * 3 + 2)
            stored = np.asarray(im)
        # image k at row k // 2, column k % 2 holds the 8-bit sRGB of its level; the 2-pixel padding is black
        expected = np.round(srgb_reference(levels.numpy()) * 255)
        for k in range(4):
            r, c = divmod(k, 2)
            assert (stored[r * 5:r * 5 + 3, c * 7:c * 7 + 5] == expected[k]).all(), k
        assert (stored[3:5] == 0).all() and (stored[:, 5:7] == 0).all()

    def test_to_uint8(self):
        out = to_uint8(torch.tensor([0.0, 0.5, 1.0, 2.0]).view(1, 1, 4).expand(3, 1, 4))
        assert out.dtype == np.uint8 and out.shape == (1, 4, 3)
        assert out[0, :, 0].tolist() == [0, 128, 255, 255]

    def test_exception(self, tmp_path):
        with pytest.raises(ValueError, match="does not exist"):
            save_png(torch.rand(3, 2, 2), tmp_path / "missing" / "x.png")
        with pytest.raises(ValueError, match="image"):
            save_png(torch.rand(4, 2, 2), tmp_path / "x.png")
        with pytest.raises(ValueError, match="does not exist"):
            load_png(tmp_path / "nothing.png")
        junk = tmp_path / "junk.png"
        junk.write_bytes(b"not an image")
        with pytest.raises(ValueError, match="cannot read"):
            load_png(junk)
