"""The facade atlas file that TinyRenderer loads: one shared, content-named file."""

from __future__ import annotations

import tempfile

import numpy as np
from cosfly_sim.world import textures
from PIL import Image


def test_atlas_file_holds_the_atlas_and_repairs_a_damaged_copy(monkeypatch, tmp_path):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(textures, "_ATLAS", None)
    path = textures.atlas_file()
    assert path.parent == tmp_path
    np.testing.assert_array_equal(np.asarray(Image.open(path)), textures.atlas_image())

    # Another process finds the same name; a damaged copy there is written again, whole.
    path.write_bytes(b"half a png")
    monkeypatch.setattr(textures, "_ATLAS", None)
    assert textures.atlas_file() == path
    np.testing.assert_array_equal(np.asarray(Image.open(path)), textures.atlas_image())
    assert sorted(tmp_path.iterdir()) == [path]
