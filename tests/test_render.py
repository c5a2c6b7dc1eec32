"""Offscreen render of the liver scene: the organ's pixels change between rest and a press, and
the render mesh is touched only when a frame is rendered."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import mjbem

SCENE = Path(__file__).resolve().parents[1] / "models" / "scenes" / "liver.xml"
SIZE = (240, 320)
#: A pixel "changed" when its RGB moves by more than this (0-255, summed over channels).
PIXEL_THRESHOLD = 30
#: Pixels that must change in the organ's region (1% of the frame).
MIN_CHANGED = SIZE[0] * SIZE[1] // 100


def _renderer(model):
    import mujoco

    try:
        return mujoco.Renderer(model, *SIZE)
    except Exception as exc:  # no GL backend on this machine
        pytest.skip(f"no offscreen GL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {exc}")


def test_press_changes_the_organ_pixels():
    model, data, plugin = mjbem.load_scene(SCENE)
    renderer = _renderer(model)
    geom = plugin.organs["liver"].geom_id
    plugin.update_render_mesh(renderer)
    renderer.update_scene(data, camera="overview")
    rest = renderer.render().copy()
    # the organ's own pixels: render with only the organ's mesh visible (segmentation)
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera="overview")
    seg = renderer.render()[..., 0].copy()
    renderer.disable_segmentation_rendering()
    organ_pixels = seg == geom
    assert organ_pixels.sum() > MIN_CHANGED, "the liver must be in view of the overview camera"

    # press: the probe goes 2 cm into the right lobe; the organ moves, the render mesh does not
    # until a frame is rendered
    mesh_before = model.mesh_vert.copy()
    start = data.mocap_pos[0].copy()
    for k in range(400):
        data.mocap_pos[0] = start - [0, 0, min(1.0, k / 250) * 0.07]
        plugin.step()
    force = np.linalg.norm(data.sensor("liver_probe_force").data)
    assert force > 1.0, f"the probe must press the liver (force {force:.3f} N)"
    assert np.array_equal(model.mesh_vert, mesh_before), "stepping must not touch the render mesh"
    assert plugin.update_render_mesh(renderer)
    renderer.update_scene(data, camera="overview")
    pressed = renderer.render().copy()
    changed = np.abs(pressed.astype(int) - rest.astype(int)).sum(axis=-1) > PIXEL_THRESHOLD
    in_organ = int((changed & organ_pixels).sum())
    print(f"{in_organ} organ pixels changed of {int(organ_pixels.sum())} (force {force:.2f} N)")
    assert in_organ > MIN_CHANGED, f"only {in_organ} organ pixels changed (need {MIN_CHANGED})"
    assert not plugin.update_render_mesh(renderer), "nothing moved since: no second upload"
