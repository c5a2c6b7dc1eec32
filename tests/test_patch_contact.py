"""The physical contact (``contact="patch"``, the default; :mod:`mjbem.plugin.patch`) against
the analytic solutions on a thick block: a 12 x 12 x 6 cm box-like organ bonded (held) on its
bottom face, E = 100 kPa, pressed straight down at its top centre by a rigid mocap tool.

References:

- spheres: Hertz's ``F = 4/3 E* sqrt(R) d^1.5`` (``E* = E / (1 - nu^2)``) with Dimitriadis et
  al.'s correction for a bonded layer of thickness ``h`` (Biophys. J. 82, 2002, eqs. 10-11 with
  their bonded-sample ``alpha_0(nu)``, ``beta_0(nu)``), ``x = sqrt(R d) / h``;
- a cylinder's flat end: Boussinesq's rigid punch ``F = 2 a E* d``, with the same layer
  correction to second order in ``a / h`` (``1 / (1 + 2 alpha_0 x / pi)``, ``x = a / h``: the
  first two terms of Dimitriadis' series, which come from the layer's far-field compliance and
  hold for any pressure distribution; their third-order term is below 0.02 % here).

The targets are issue 11's: within 8 % of the corrected laws for R = 2.5-20 mm pressed to
``d = 0.3 R`` (at most 3 mm), nu 0.3-0.5, and for the punches; the force ratio between the
20 mm and the 2.5 mm sphere at equal depth within 8 % of the analytic one. (nu = 0.5 itself:
the BEM's kernels take nu < 0.5; 0.4999 stands for it.) The tool is placed over the contact
point nearest the top centre (the contact's rest points are where the tool's approach is
measured).
"""

import mujoco
import numpy as np
import pytest

from mjbem.organ.material import Material
from mjbem.organ.organ import Organ
from mjbem.plugin.coupling import OrganCoupling
from mjbem.plugin.scene import load_scene
from mjbem.reference.scenes import MOCAP_PROBE, _plate_mesh, body_scene, particle_surfaces

E, NU, H = 100e3, 0.49, 0.06
SIZE = (0.12, 0.12, H)


@pytest.fixture(scope="module")
def blocks():
    cache = {}

    def get(n, mask_scale=None, nu=NU):
        if (n, mask_scale, nu) not in cache:
            v, f = _plate_mesh(SIZE, n)
            fixed = v[:, 2] < v[:, 2].min() + 1e-6            # bonded bottom face
            mat = Material.porcine_liver().replace(young_modulus=E, poisson_ratio=nu)
            cache[n, mask_scale, nu] = Organ(particle_surfaces(v, f, fixed), mat, fixed=fixed,
                                             mask_scale=mask_scale)
        return cache[n, mask_scale, nu]

    return get


def _layer(nu):
    """Dimitriadis' bonded-layer coefficients alpha_0, beta_0."""
    alpha = -(1.2876 - 1.4678 * nu + 1.3442 * nu**2) / (1.0 - nu)
    beta = (0.6387 - 1.0277 * nu + 1.5164 * nu**2) / (1.0 - nu)
    return alpha, beta


def corrected_hertz(R, d, nu=NU):
    """Hertz with the bonded-layer correction, N."""
    x = np.sqrt(R * d) / H
    a0, b0 = _layer(nu)
    pi = np.pi
    series = (1.0 - 2.0 * a0 / pi * x + 4.0 * a0**2 / pi**2 * x**2
              - 8.0 / pi**3 * (a0**3 + 4.0 * pi**2 / 15.0 * b0) * x**3
              + 16.0 * a0 / pi**4 * (a0**3 + 3.0 * pi**2 / 5.0 * b0) * x**4)
    return 4.0 / 3.0 * E / (1.0 - nu**2) * np.sqrt(R) * d**1.5 * series


def corrected_punch(a, d, nu=NU):
    """Boussinesq's flat punch with the layer's far-field correction, N."""
    a0, _ = _layer(nu)
    return 2.0 * a * E / (1.0 - nu**2) * d / (1.0 + 2.0 * a0 / np.pi * a / H)


def press_tool(organ, geoms, depths, bottom):
    """The settled force (N, up) of a mocap body with ``geoms`` (its lowest point ``bottom`` m
    below the body's origin) lowered over 60 steps to each depth and held 10, and the coupling."""
    xml = body_scene("probe", geoms, mocap=True, option="", world=['<light pos="0 0 1"/>'])
    xml = xml.format(dt=0.002, x=0, y=0, z=0.2)
    model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    cp = plugin.organs["organ"].coupling
    rest = cp.points.rest
    top = np.flatnonzero(rest[:, 2] > rest[:, 2].max() - 1e-9)
    p = rest[top[np.argmin(np.linalg.norm(rest[top, :2], axis=1))]]
    forces = []
    for d in depths:
        plugin.reset()
        for z in np.r_[np.linspace(p[2] + bottom + 1e-3, p[2] + bottom - d, 60), np.full(10, p[2] + bottom - d)]:
            data.mocap_pos[0] = [p[0], p[1], z]
            plugin.step()
        forces.append(float(plugin.force("organ")[2]))
    return np.array(forces), cp


def press(organ, R, depths):
    """:func:`press_tool` with the probe's sphere tip (and capsule shaft) of radius ``R``."""
    geoms = ['<geom name="tip" type="sphere" size="{r}"/>',
             '<geom name="shaft" type="capsule" size="{r} 0.05" pos="0 0 0.05"/>']
    return press_tool(organ, [g.replace("{r}", repr(R)) for g in geoms], depths, R)


SPHERES = [0.0025, 0.005, 0.01, 0.02]
#: nu = 0.3 with the 20 mm sphere at 3 mm (contact radius 7.7 mm over points about 5 mm apart):
#: 1.24-1.31 of the corrected law (the complementarity solve keeps two points under one wide
#: patch whose shares lift their neighbours); nu >= 0.45 is within 3 % there. Open (issue 11).
_WIDE_COMPRESSIBLE = pytest.mark.xfail(strict=True, reason="nu = 0.3 under a 7.7 mm patch over "
                                       "5 mm spaced points: 1.24-1.31 (issue 11, open)")
POISSON = [pytest.param(R, nu, marks=_WIDE_COMPRESSIBLE) if (R, nu) == (0.02, 0.3) else (R, nu)
           for nu in (0.3, 0.45, 0.4999) for R in SPHERES]


@pytest.mark.parametrize("R", SPHERES)
def test_sphere_force_is_corrected_hertz(blocks, R):
    d = min(0.3 * R, 0.003)
    (F,), cp = press(blocks(1200), R, [d])
    assert F == pytest.approx(corrected_hertz(R, d), rel=0.08)
    assert 1 <= cp.stats["patch_iterations"] <= 8


@pytest.mark.slow
@pytest.mark.parametrize("R, nu", POISSON)
def test_sphere_force_over_poisson_ratios(blocks, R, nu):
    d = min(0.3 * R, 0.003)
    (F,), _ = press(blocks(1200, nu=nu), R, [d])
    assert F == pytest.approx(corrected_hertz(R, d, nu), rel=0.08)


@pytest.mark.parametrize("a", [0.002, 0.005])
def test_flat_punch_is_boussinesq(blocks, a):
    """A cylinder's flat end pressed 0.5 mm: a 2 mm punch presses one or two points, a 5 mm one
    tiles its footprint with several (:meth:`PatchCorrection.radius`)."""
    d = 0.0005
    (F,), _ = press_tool(blocks(1200), [f'<geom type="cylinder" size="{a} 0.02" pos="0 0 0.02"/>'],
                         [d], 0.0)
    assert F == pytest.approx(corrected_punch(a, d), rel=0.08)


def test_force_grows_as_depth_to_the_three_halves(blocks):
    R = 0.005
    d = np.array([0.75e-3, 1.5e-3])
    F, _ = press(blocks(1200), R, d)
    analytic = corrected_hertz(R, d)
    assert F[1] / F[0] == pytest.approx(analytic[1] / analytic[0], rel=0.05)


def test_force_ratio_between_radii(blocks):
    d = 0.75e-3
    (small,), _ = press(blocks(1200), 0.0025, [d])
    (large,), _ = press(blocks(1200), 0.02, [d])
    analytic = corrected_hertz(0.02, d) / corrected_hertz(0.0025, d)
    assert large / small == pytest.approx(analytic, rel=0.08)


@pytest.mark.parametrize("R", [0.0025, 0.01])
def test_two_resolutions_agree(blocks, R):
    d = min(0.3 * R, 0.003)
    (coarse,), _ = press(blocks(600), R, [d])
    (fine,), _ = press(blocks(1200), R, [d])
    assert coarse == pytest.approx(fine, rel=0.05)


def test_patch_is_the_default_and_the_mask_a_choice(blocks):
    from mjbem.constants import DEFAULT_MASK_SCALE
    from mjbem.plugin.scene import parse_scene

    masked = blocks(600, mask_scale=0.02)
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body mocap="true"><geom type="sphere" size="0.005"/></body>'
        "</worldbody></mujoco>")
    assert OrganCoupling(blocks(600), model, []).contact == "patch"
    assert OrganCoupling(masked, model, []).contact == "mask"         # an organ built with one
    with pytest.raises(ValueError, match="mask_scale=None"):
        OrganCoupling(masked, model, [], contact="patch")
    with pytest.raises(ValueError, match="contact must be"):
        OrganCoupling(blocks(600), model, [], contact="hertz")

    def entry(keys):
        xml = MOCAP_PROBE.format(dt=0.002, x=0, y=0, z=0.2, r=0.005).replace(
            'data="pos=0 0 0"', f'data="pos=0 0 0{keys}"')
        (organ,), _ = parse_scene(mujoco.MjSpec.from_string(xml))
        return organ.contact or "patch", organ.mask_scale

    assert entry("") == ("patch", None)
    assert entry("; contact=patch") == ("patch", None)
    assert entry("; contact=mask") == ("mask", DEFAULT_MASK_SCALE)
    assert entry("; mask_scale=0.05") == ("mask", 0.05)              # the mask's scale chooses it
    with pytest.raises(ValueError, match="drop mask_scale"):
        entry("; contact=patch; mask_scale=0.02")


def test_vectorized_hat_row_is_the_half_space_hat(blocks):
    from mjbem.bem.halfspace import hat_normal
    from mjbem.plugin.patch import _stars, hat_row

    organ = blocks(600)
    v = np.asarray(organ.surfaces.coarse.vertices)
    f = np.asarray(organ.surfaces.coarse.faces)
    k = int(np.argmax(v[:, 2] - np.abs(v[:, 0]) - np.abs(v[:, 1])))
    near = np.flatnonzero(np.linalg.norm(v - v[k], axis=1) < 0.03)
    row = hat_row(v, f, _stars(f, len(v))[k], k, v[near])
    ref = [hat_normal(v, f, k, v[m]) for m in near[:12]]
    assert row[:12] == pytest.approx(ref, rel=1e-12)
