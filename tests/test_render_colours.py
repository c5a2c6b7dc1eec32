"""Colouring the organ's render mesh by its displacement (mjbem.plugin.render): the texture
coordinate of each render vertex is its displacement on the colour map's scale, and the frames
show the map instead of the tissue colour."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import mjbem
from mjbem.plugin.render import TEXTURE_WIDTH, VIRIDIS, colour_table

SCENE = Path(__file__).resolve().parents[1] / "models" / "scenes" / "liver.xml"
SCALE = 0.004            # m at the map's top: about the press's largest displacement


@pytest.fixture(scope="module")
def pressed():
    """The liver scene, pressed; each test sets the colouring it needs and turns it off."""
    model, data, plugin = mjbem.load_scene(SCENE)
    h = plugin.organs["liver"]
    adr, n = int(model.mesh_vertadr[h.mesh_id]), int(model.mesh_vertnum[h.mesh_id])
    rest = model.mesh_vert[adr : adr + n].astype(float)
    start = data.mocap_pos[0].copy()
    for k in range(400):                     # the probe 2 cm into the right lobe (as test_render)
        data.mocap_pos[0] = start - [0, 0, min(1.0, k / 250) * 0.07]
        plugin.step()
    return model, data, plugin, h, rest, slice(adr, adr + n)


def test_colour_table_runs_through_the_anchors():
    table = colour_table(len(VIRIDIS))
    np.testing.assert_array_equal(table, VIRIDIS.astype(np.uint8))
    assert colour_table().shape == (TEXTURE_WIDTH, 3)


def test_texture_coordinates_are_the_displacement(pressed):
    model, data, plugin, h, rest, rows = pressed
    plain = (int(model.geom_matid[h.geom_id]), model.geom_rgba[h.geom_id].copy())
    plugin.colour_by_displacement("liver", SCALE)
    plugin.update_render_mesh()
    d = np.linalg.norm(model.mesh_vert[rows].astype(float) - rest, axis=1)
    assert d.max() > SCALE, "the press must reach the map's top"
    tc = model.mesh_texcoord[int(model.mesh_texcoordadr[h.mesh_id]):][: len(d)]
    expected = (0.5 + (TEXTURE_WIDTH - 1) * np.minimum(d / SCALE, 1.0)) / TEXTURE_WIDTH
    # float32 texture coordinates and vertices: a few 1e-7 on u
    np.testing.assert_allclose(tc[:, 0], expected, atol=1e-5)
    np.testing.assert_allclose(tc[:, 1], 0.5)
    assert model.geom_matid[h.geom_id] >= 0 and np.all(model.geom_rgba[h.geom_id] == 1.0)
    plugin.colour_by_displacement("liver", None)
    assert int(model.geom_matid[h.geom_id]) == plain[0]
    np.testing.assert_array_equal(model.geom_rgba[h.geom_id], plain[1])


@pytest.mark.parametrize("scale", [0.0, -1e-3, float("nan")])
def test_a_bad_scale_is_an_error(pressed, scale):
    plugin = pressed[2]
    with pytest.raises(ValueError, match="scale must be finite and > 0"):
        plugin.colour_by_displacement("liver", scale)


def _colour_map_share(image, organ_pixels):
    """Share of the organ's pixels in the colour map's hues (green or blue at least 3/4 of red:
    viridis everywhere, never the tissue's red), against shading, which scales the channels."""
    rgb = image[organ_pixels].astype(float)
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    return float(np.mean((g > 0.75 * r) | (b > 0.75 * r)))


def test_frames_show_the_colour_map(pressed):
    import mujoco

    model, data, plugin, h, rest, rows = pressed
    try:
        renderer = mujoco.Renderer(model, 240, 320)
    except Exception as exc:  # no GL backend on this machine
        pytest.skip(f"no offscreen GL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {exc}")
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera="laparoscope")
    organ_pixels = renderer.render()[..., 0] == h.geom_id
    renderer.disable_segmentation_rendering()
    assert organ_pixels.sum() > 1000
    shares = []
    for scale in (None, SCALE):
        plugin.colour_by_displacement("liver", scale)
        plugin.update_render_mesh(renderer)
        renderer.update_scene(data, camera="laparoscope")
        shares.append(_colour_map_share(renderer.render(), organ_pixels))
    plugin.colour_by_displacement("liver", None)
    renderer.close()
    assert shares[0] < 0.2 and shares[1] > 0.9, shares
