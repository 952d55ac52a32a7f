"""The ray-cast renderer: exact visibility, colours from the values, clean errors."""

import numpy as np
import pytest

from surfkf.errors import InputError
from surfkf.render import render_scalar, render_scalar_png
from surfkf.shapes import icosphere


def test_front_surface_hides_the_back_and_background_is_white():
    V, F = icosphere(3, 1.0)
    # value 1 on the half facing the camera (+x), 0 behind
    vals = (V[:, 0] > 0).astype(float)
    img = render_scalar(V, F, vals, view=(0.0, 0.0), size=(64, 48), cmap="gray", vmin=0.0, vmax=1.0)
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    centre = img[24, 32].astype(int)
    assert centre.min() > 150  # the front (white in 'gray', shaded by the headlight facing it)
    assert np.all(img[0, 0] == 255) and np.all(img[-1, -1] == 255)  # background
    img2 = render_scalar(V, F, vals, view=(0.0, 180.0), size=(64, 48), cmap="gray", vmin=0.0, vmax=1.0)
    assert img2[24, 32].max() < 10  # from behind: the zero half, black


def test_png_written_and_bad_input(tmp_path):
    V, F = icosphere(2, 1.0)
    p = render_scalar_png(tmp_path / "a.png", V, F, V[:, 2], label="z (m)", title="t", size=(80, 60))
    from PIL import Image

    im = Image.open(p)
    assert im.size[1] == 60 and im.size[0] > 80
    with pytest.raises(InputError, match="one per vertex"):
        render_scalar(V, F, np.zeros(3))
    with pytest.raises(InputError, match="up"):
        render_scalar(V, F, V[:, 0], up="w")
