"""The organ's flex collision surface only where another body can touch it
(mjbem.plugin.collision.geoms_reaching, the ``collision_surface`` organ key).

The rule rests on a MuJoCo fact checked here first: a flex whose vertices all belong to the world
body (the organ's surface) is rigid, and MuJoCo collides it with moving bodies only."""

import mujoco
import numpy as np
import pytest

import mjbem
from mjbem.plugin.collision import FlexSurface, geoms_reaching
from mjbem.reference.scenes import body_scene, organ_like_organ

STATIC_AND_MOVING = """
<mujoco>
  <worldbody>
    <geom name="table" type="box" size="0.3 0.3 0.05"/>
    <body name="welded" pos="0.2 0 0.02"><geom name="block" type="box" size="0.05 0.05 0.05"/></body>
    <body name="ball" pos="-0.2 0 0.02"><freejoint/><geom name="ball" size="0.05"/></body>
    <body name="ghost" pos="0 0 0.02"><freejoint/><geom name="ghost" size="0.05" contype="0"/></body>
  </worldbody>
</mujoco>"""


def test_mujoco_collides_a_world_flex_with_moving_bodies_only():
    """A world-attached flex through a static table, a welded block and a free ball (all
    overlapping it): MuJoCo reports contacts with the ball only."""
    spec = mujoco.MjSpec.from_string(STATIC_AND_MOVING)
    v = np.array([[-0.4, -0.1, 0.0], [0.4, -0.1, 0.0], [0.4, 0.1, 0.0], [-0.4, 0.1, 0.0]])
    FlexSurface.add_to_spec(spec, "surface", v, np.array([[0, 1, 2], [0, 2, 3]]))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with_flex = {model.geom(int(c.geom[0] if c.geom[0] >= 0 else c.geom[1])).name
                 for c in data.contact[:data.ncon] if (np.asarray(c.flex) >= 0).any()}
    assert with_flex == {"ball"}, with_flex


def test_geoms_reaching_lists_colliding_moving_geoms():
    """The free ball reaches; the static table and welded block cannot (previous test), nor the
    free body whose geom does not collide (contype 0); a mocap body does."""
    assert geoms_reaching(mujoco.MjSpec.from_string(STATIC_AND_MOVING)) == ["ball"]
    mocap = STATIC_AND_MOVING.replace('<body name="ball" pos="-0.2 0 0.02"><freejoint/>',
                                      '<body name="ball" pos="-0.2 0 0.02" mocap="true">')
    assert geoms_reaching(mujoco.MjSpec.from_string(mocap)) == ["ball"]
    static = STATIC_AND_MOVING.replace("<freejoint/><geom name=\"ball\"", "<geom name=\"ball\"")
    assert geoms_reaching(mujoco.MjSpec.from_string(static)) == []


@pytest.fixture(scope="module")
def organ():
    return organ_like_organ(100e3, held="bottom")


def _scene(kind: str, surface: str | None = None) -> str:
    """The organ-like body with a plate above it: free (it can fall on the organ), static, or
    declared an instrument (the coupling resolves its contacts)."""
    elements = (["<freejoint/>"] if kind == "free" else []) + [
        '<geom name="plate" type="box" size="0.01 0.01 0.002" mass="0.01"/>']
    xml = body_scene("plate", elements, instrument=(kind == "instrument"), mocap=(kind == "instrument"))
    xml = xml.format(dt=0.002, x=0.0, y=0.0, z=0.2)
    if surface is not None:
        xml = xml.replace('<text name="mjbem:organ:organ" data="',
                          f'<text name="mjbem:organ:organ" data="collision_surface={surface}; ')
        assert f"collision_surface={surface}" in xml
    return xml


@pytest.mark.parametrize("kind, surface, expected", [
    ("free", None, True),            # a free plate can fall on the organ
    ("static", None, False),         # a static plate cannot touch the rigid flex
    ("instrument", None, False),     # an instrument's contacts are the coupling's
    ("static", "on", True),
    ("free", "off", False),
])
def test_the_surface_only_where_something_reaches(organ, kind, surface, expected):
    model, data, plugin = mjbem.load_scene(mujoco.MjSpec.from_string(_scene(kind, surface)),
                                           organs={"organ": organ})
    has = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, "mjbem_organ_surface") >= 0
    assert has == expected and (plugin.organs["organ"].flex is not None) == expected
    assert model.nflex == int(expected)
    for _ in range(5):
        plugin.step()
    assert np.all(np.isfinite(data.qpos))


def test_a_bad_collision_surface_value_is_an_error(organ):
    with pytest.raises(ValueError, match="collision_surface must be auto, on or off"):
        mjbem.load_scene(mujoco.MjSpec.from_string(_scene("free", "maybe")), organs={"organ": organ})
