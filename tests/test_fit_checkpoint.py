"""Checkpoint integrity: a bit flipped inside a stored tensor is refused on resume, naming the file (the zip
records' CRC-32 is checked; ``torch.load`` itself does not check it)."""

from __future__ import annotations

import io
import zipfile

import pytest
import torch
from test_fit import fit, sphere_scene

KW = {"init": "constant", "optimizer": "adam", "steps": 3}


@pytest.fixture
def saved(tmp_path):
    g, lights, _, image = sphere_scene(12)
    path = tmp_path / "ck.pt"
    fit(image, g, lights, checkpoint=path, **KW)
    return g, lights, image, path


def _payload_offsets(data: bytes) -> dict[str, tuple[int, int]]:
    """``name -> (first byte, size)`` of each tensor record's stored bytes (``archive/data/<key>``)."""
    out = {}
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        for info in archive.infolist():
            if "/data/" in info.filename and info.file_size:
                header = data[info.header_offset:info.header_offset + 30]
                start = info.header_offset + 30 + int.from_bytes(header[26:28], "little") + \
                    int.from_bytes(header[28:30], "little")  # past the local header, its name and its extra field
                out[info.filename] = start, info.file_size
    return out


class TestCheckpointIntegrity:
    def test_flipped_bit_in_a_tensor(self, saved, tmp_path):
        g, lights, image, good = saved
        data = bytearray(good.read_bytes())
        records = _payload_offsets(bytes(data))
        name, (start, size) = max(records.items(), key=lambda item: item[1][1])
        data[start + size // 2] ^= 0x10  # one bit of one stored value: the zip's structure is untouched
        path = tmp_path / "flipped.pt"
        path.write_bytes(bytes(data))
        # Without the check the damage loads silently, as another value.
        before, after = (torch.load(p, weights_only=True) for p in (good, path))
        assert any(not torch.equal(a, b) for a, b in zip(_tensors(before), _tensors(after), strict=True))
        with pytest.raises(ValueError, match="fails its CRC-32 check") as info:
            fit(image, g, lights, resume=path, **(KW | {"steps": 5}))
        message = str(info.value)
        assert str(path) in message and repr(name) in message and "\n" not in message

    def test_written_with_checksums_whatever_torch_is_set_to(self, tmp_path):
        # A fit's checkpoints carry their CRC-32 even where torch.save was told not to write them.
        g, lights, _, image = sphere_scene(12)
        path = tmp_path / "ck.pt"
        saved = torch.serialization.get_crc32_options()
        torch.serialization.set_crc32_options(False)
        try:
            fit(image, g, lights, checkpoint=path, **KW)
            assert not torch.serialization.get_crc32_options()  # the caller's setting is restored
        finally:
            torch.serialization.set_crc32_options(saved)
        with zipfile.ZipFile(path) as archive:
            assert all(info.CRC for info in archive.infolist()) and archive.testzip() is None
        assert fit(image, g, lights, resume=path, **(KW | {"steps": 5})).resumed_from == 3


def _tensors(value):
    """Every tensor in a nested dict / list, in a fixed order."""
    if isinstance(value, torch.Tensor):
        return [value]
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list | tuple) else ()
    return [t for item in items for t in _tensors(item)]
