"""The dent a tool leaves is visible: the render vertices under a pressing instrument take its
shape (issue 11), not only the coarse surface a few millimetres apart.

The liver scene's probe (a 2.5 mm sphere) is lowered 2 mm into the right lobe's dome and held.
Each render vertex inside the contact patch (Hertz's radius) must move down with the tip: by
the distance from its rest position down to the tip's lower surface, within 20 % of the
indentation depth (the issue's figure; the vertices also carry the organ's sag under the load). Before the render mesh followed the tools it moved 0.7 mm under a 3.4 mm press
(the kernel interpolation between particles 2-3 mm apart smooths the dent away).
"""

import mujoco
import numpy as np
import pytest

from mjbem.plugin.scene import load_scene
from mjbem.reference.contact import dome
from mjbem.models import MODELS_DIR

DEPTH = 0.002
R = 0.0025


@pytest.fixture(scope="module")
def pressed():
    model, data, plugin = load_scene(MODELS_DIR / "scenes" / "liver.xml")
    h = plugin.organs["liver"]
    cp = h.coupling
    site = cp.to_world(dome(cp.points.rest)[None])[0]
    probe = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "probe")
    mocap = int(model.body_mocapid[probe])
    assert mocap >= 0, "the scene's probe is a mocap body"
    tip = model.geom("probe_tip")
    offset = data.geom_xpos[tip.id] - data.xpos[probe]
    rest_centre = site + [0.0, 0.0, R]
    for z in np.r_[np.linspace(0.004, -DEPTH, 150), np.full(50, -DEPTH)]:
        data.mocap_pos[mocap] = rest_centre + [0.0, 0.0, z] - offset
        plugin.step()
    plugin.update_render_mesh()
    return model, data, plugin, h, data.geom_xpos[tip.id].copy()


def _render_world(model, data, h):
    adr, n = int(model.mesh_vertadr[h.mesh_id]), int(model.mesh_vertnum[h.mesh_id])
    local = np.asarray(model.mesh_vert[adr:adr + n], dtype=float)
    return local @ data.geom_xmat[h.geom_id].reshape(3, 3).T + data.geom_xpos[h.geom_id]


def test_render_vertices_under_the_tip_follow_it(pressed):
    model, data, plugin, h, centre = pressed
    rest = h.coupling.to_world(h.organ.render_vertices(h.organ.rest_positions))
    now = _render_world(model, data, h)
    lateral = np.linalg.norm(rest[:, :2] - centre[:2], axis=1)
    bottom = centre[2] - np.sqrt(np.maximum(R**2 - lateral**2, 0.0))
    # inside the contact patch: Hertz's radius sqrt(R d) (between it and the overlap's rim,
    # sqrt(2 R d - d^2), the tissue sinks in below the tool and leaves it)
    patch = (lateral < np.sqrt(R * DEPTH)) & (rest[:, 2] > bottom)
    assert patch.sum() >= 2, patch.sum()
    need = rest[patch, 2] - bottom[patch]                  # down to the tip's lower surface
    got = rest[patch, 2] - now[patch, 2]
    assert need.max() > 0.5 * DEPTH                        # a vertex well under the tip
    np.testing.assert_array_less(np.abs(got - need), 0.2 * DEPTH)


def test_no_render_vertex_stays_inside_the_tip(pressed):
    model, data, plugin, h, centre = pressed
    now = _render_world(model, data, h)
    # 2 um: the tip's surface, reached by moving along the push (round-off of the line's exit)
    assert np.linalg.norm(now - centre, axis=1).min() > R - 2e-6
