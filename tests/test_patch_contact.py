"""The physical contact (``contact="patch"``, :mod:`mjbem.plugin.patch`) against Hertz on a thick
block: a 12 x 12 x 6 cm box-like organ bonded (held) on its bottom face, E = 100 kPa, pressed
straight down at its top centre by a rigid mocap sphere.

The reference is Hertz's ``F = 4/3 E* sqrt(R) d^1.5`` with Dimitriadis et al.'s correction for a
bonded layer of thickness ``h`` (Biophys. J. 82, 2002), whose coefficients are given here for
nu = 0.5; the organ has nu = 0.49 (the BEM's kernels want nu < 0.5), where the coefficients
differ by under 2 % (the correction itself by under 0.3 % at these depths), and ``E*`` is
``E / (1 - 0.49^2)``. The probe is placed over the contact point nearest the top centre (the
contact's rest points are where the tool's approach is measured).
"""

import mujoco
import numpy as np
import pytest

from mjbem.organ.material import Material
from mjbem.organ.organ import Organ
from mjbem.plugin.coupling import OrganCoupling
from mjbem.plugin.scene import load_scene
from mjbem.reference.scenes import MOCAP_PROBE, _plate_mesh, particle_surfaces

E, NU, H = 100e3, 0.49, 0.06
SIZE = (0.12, 0.12, H)


@pytest.fixture(scope="module")
def blocks():
    cache = {}

    def get(n, mask_scale=None):
        if (n, mask_scale) not in cache:
            v, f = _plate_mesh(SIZE, n)
            fixed = v[:, 2] < v[:, 2].min() + 1e-6            # bonded bottom face
            mat = Material.porcine_liver().replace(young_modulus=E, poisson_ratio=NU)
            cache[n, mask_scale] = Organ(particle_surfaces(v, f, fixed), mat, fixed=fixed,
                                         mask_scale=mask_scale)
        return cache[n, mask_scale]

    return get


def corrected_hertz(R, d):
    """Hertz with the bonded-layer correction (nu = 0.5 coefficients), N."""
    x = np.sqrt(R * d) / H
    hertz = 4.0 / 3.0 * E / (1.0 - NU**2) * np.sqrt(R) * d**1.5
    return hertz * (1 + 1.133 * x + 1.283 * x**2 + 0.769 * x**3 + 0.0975 * x**4)


def press(organ, R, depths, contact="patch"):
    """The settled force (N, up) of a mocap sphere of radius ``R`` lowered over 60 steps to each
    depth and held 10, and the coupling."""
    xml = MOCAP_PROBE.format(dt=0.002, x=0, y=0, z=0.2, r=R).replace(
        'data="pos=0 0 0"', f'data="pos=0 0 0; contact={contact}"')
    model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    cp = plugin.organs["organ"].coupling
    rest = cp.points.rest
    top = np.flatnonzero(rest[:, 2] > rest[:, 2].max() - 1e-9)
    p = rest[top[np.argmin(np.linalg.norm(rest[top, :2], axis=1))]]
    forces = []
    for d in depths:
        plugin.reset()
        for z in np.r_[np.linspace(p[2] + R + 1e-3, p[2] + R - d, 60), np.full(10, p[2] + R - d)]:
            data.mocap_pos[0] = [p[0], p[1], z]
            plugin.step()
        forces.append(float(plugin.force("organ")[2]))
    return np.array(forces), cp


@pytest.mark.parametrize("R", [0.0025, 0.005, 0.01])
def test_sphere_force_is_corrected_hertz(blocks, R):
    d = min(0.3 * R, 0.003)
    (F,), cp = press(blocks(1200), R, [d])
    assert F == pytest.approx(corrected_hertz(R, d), rel=0.08)
    assert 1 <= cp.stats["patch_iterations"] <= 8


def test_force_grows_as_depth_to_the_three_halves(blocks):
    R = 0.005
    d = np.array([0.75e-3, 1.5e-3])
    F, _ = press(blocks(1200), R, d)
    analytic = corrected_hertz(R, d)
    assert F[1] / F[0] == pytest.approx(analytic[1] / analytic[0], rel=0.05)


def test_force_ratio_between_radii(blocks):
    d = 0.75e-3
    (small,), _ = press(blocks(1200), 0.0025, [d])
    (large,), _ = press(blocks(1200), 0.01, [d])
    analytic = corrected_hertz(0.01, d) / corrected_hertz(0.0025, d)
    assert large / small == pytest.approx(analytic, rel=0.08)


@pytest.mark.parametrize("R", [0.0025, 0.01])
def test_two_resolutions_agree(blocks, R):
    d = min(0.3 * R, 0.003)
    (coarse,), _ = press(blocks(600), R, [d])
    (fine,), _ = press(blocks(1200), R, [d])
    assert coarse == pytest.approx(fine, rel=0.05)


def test_mask_stays_the_default_and_excludes_the_patch(blocks):
    masked = blocks(600, mask_scale=0.02)
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body mocap="true"><geom type="sphere" size="0.005"/></body>'
        "</worldbody></mujoco>")
    assert OrganCoupling(masked, model, []).contact == "mask"
    with pytest.raises(ValueError, match="mask_scale=None"):
        OrganCoupling(masked, model, [], contact="patch")
    with pytest.raises(ValueError, match="contact must be"):
        OrganCoupling(blocks(600), model, [], contact="hertz")
    xml = MOCAP_PROBE.format(dt=0.002, x=0, y=0, z=0.2, r=0.005).replace(
        'data="pos=0 0 0"', 'data="pos=0 0 0; contact=patch; mask_scale=0.02"')
    with pytest.raises(ValueError, match="drop mask_scale"):
        load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": blocks(600)})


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
