"""The physical contact (``contact="patch"``, the default; :mod:`mjbem.plugin.patch`) against
the analytic solutions on a thick block: a 12 x 12 x 6 cm box-like organ bonded (held) on its
bottom face, E = 100 kPa, pressed straight down at its top centre by a rigid mocap tool.

References (:mod:`mjbem.reference.contact`): Hertz's law with Dimitriadis et al.'s correction
for a bonded layer (Biophys. J. 82, 2002) for the spheres, Boussinesq's rigid flat punch with
the same layer's far-field correction for a cylinder's flat end.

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

from mjbem.plugin.coupling import OrganCoupling
from mjbem.reference import contact as ref
from mjbem.reference.scenes import MOCAP_PROBE

E, NU = 100e3, 0.49
H = ref.BLOCK_SIZE[2]


@pytest.fixture(scope="module")
def blocks():
    cache = {}

    def get(n, mask_scale=None, nu=NU):
        if (n, mask_scale, nu) not in cache:
            cache[n, mask_scale, nu] = ref.block_organ(n, nu, E, mask_scale=mask_scale)
        return cache[n, mask_scale, nu]

    return get


def corrected_hertz(R, d, nu=NU):
    return ref.corrected_hertz(E, nu, R, d, H)


def corrected_punch(a, d, nu=NU):
    return ref.corrected_punch(E, nu, a, d, H)


def press(organ, R, depths):
    return ref.press_sphere(organ, R, depths)


SPHERES = [0.0025, 0.005, 0.01, 0.02]
#: nu = 0.3 with the 20 mm sphere at 3 mm (contact radius 7.7 mm over points about 5 mm apart)
#: was 1.24-1.31 of the corrected law while the rows under the apex's patch pressed patches of
#: their own; since those rows are the apex's (mjbem.plugin.patch.covered_rows) it is in the
#: 8 % band with the rest.
POISSON = [(R, nu) for nu in (0.3, 0.45, 0.4999) for R in SPHERES]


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
    (F,), _ = ref.press_tool(blocks(1200), ref.punch_geoms(a), [d], 0.0)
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


@pytest.mark.parametrize("half", [(0.01, 0.002), (0.005, 0.005)], ids=["jaw side", "square"])
def test_box_face_is_a_rectangular_punch(blocks, half):
    """A box pressed 0.5 mm with the face across the push (a jaw's 20 x 4 mm side, a 10 mm
    square): its footprint is that face, whatever the box's other sides (Dobry and Gazetas'
    rectangle, 1.18 / 1.006 times the equal-area disc; within 10 %: the fit's own accuracy is a
    few percent). The smallest face's footprint made the jaw's side 0.56 of it."""
    hx, hy = half
    d = 0.0005
    geoms = [f'<geom type="box" size="{hx} {hy} 0.00075" pos="0 0 0.00075"/>']
    (F,), _ = ref.press_tool(blocks(1200), geoms, [d], 0.0)
    assert F == pytest.approx(ref.corrected_rectangle(E, NU, hx, hy, d, H), rel=0.10)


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


def test_compiled_hat_table_is_the_half_space_hat(blocks):
    """The hat table the runtime reads (:func:`mjbem.plugin.patch.hat_table`, compiled) holds
    :func:`mjbem.bem.halfspace.hat_normal` (the same quadrature, to round-off) for the vertices
    within its reach."""
    from mjbem.bem.halfspace import hat_normal
    from mjbem.plugin.patch import hat_table

    organ = blocks(600)
    v = np.asarray(organ.surfaces.coarse.vertices)
    f = np.asarray(organ.surfaces.coarse.faces)
    k = int(np.argmax(v[:, 2] - np.abs(v[:, 0]) - np.abs(v[:, 1])))
    near = np.flatnonzero(np.linalg.norm(v - v[k], axis=1) < 0.03)
    indptr, indices, values = hat_table(v, f, np.array([k]), 0.03)
    assert np.array_equal(indices[indptr[k]:indptr[k + 1]], near)
    expected = [hat_normal(v, f, k, v[m]) for m in near[:12]]
    np.testing.assert_allclose(values[indptr[k]:indptr[k] + 12], expected, rtol=1e-12, atol=0)


def test_compiled_correction_is_the_formula(blocks):
    """``dA`` of two contact points from the compiled kernels (the cached hat table, the taper,
    the directions) against the module's formula evaluated here with the half-space functions:
    ``s_ij / E* [patch_j(r_ij) - sum_m sum_k w_im w_jk H(k, x_m)] taper(r_ij)``."""
    from mjbem.bem import halfspace as hs
    from mjbem.plugin import patch

    organ = blocks(600)
    model = mujoco.MjModel.from_xml_string("<mujoco/>")
    cp = OrganCoupling(organ, model, [])
    pc = cp._patch
    pts = cp.points
    top = np.flatnonzero((pts.rest[:, 2] > pts.rest[:, 2].max() - 1e-9) & (pc.weights > 0).all(axis=1))
    i = top[np.argmin(np.linalg.norm(pts.rest[top, :2], axis=1))]
    j = top[np.argsort(np.abs(np.linalg.norm(pts.rest[top] - pts.rest[i], axis=1) - 1.8 * pc.edge))[0]]
    sel = np.array([i, j])
    e = np.array([[0.0, 0.0, -1.0], [0.3, 0.0, -1.0]])
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    radius = np.array([0.002, 0.003])
    kind = np.array([patch.CURVED, patch.FLAT])
    dA = pc.matrix(sel, e, kind, radius)
    v, f = pc.vertices, pc.faces
    expected = np.zeros((2, 2))
    for a in range(2):
        for b in range(2):
            r = np.linalg.norm(pts.rest[sel[a]] - pts.rest[sel[b]])
            t = np.clip((r / pc.edge - patch.TAPER_START) / (patch.CUTOFF - patch.TAPER_START), 0, 1)
            taper = 0.5 * (1 + np.cos(np.pi * t)) if r < patch.CUTOFF * pc.edge else 0.0
            cn = np.array([e[q] @ pts.normals[sel[q]] for q in range(2)])
            s = cn[a] * cn[b] + pc.tangential * (e[a] @ e[b] - cn[a] * cn[b])
            law = hs.hertz_normal if kind[b] == patch.CURVED else hs.punch_normal
            coarse = sum(pc.weights[sel[a], p] * pc.weights[sel[b], q]
                         * hs.hat_normal(v, f, pts.corners[sel[b], q], v[pts.corners[sel[a], p]])
                         for p in range(3) for q in range(3))
            expected[a, b] = s / pc.e_star * (float(law(r, radius[b])) - coarse) * taper
    assert abs(expected[0, 1]) > 1e-3 * abs(expected[0, 0])        # the pair is in the taper
    np.testing.assert_allclose(dA, expected, rtol=1e-10, atol=1e-12 * np.abs(expected).max())


@pytest.mark.slow
def test_sphere_force_does_not_depend_on_where_between_the_points_it_presses():
    # A 10 mm sphere pressed at three sites of the block's top (near the centre point, 1.3 and
    # 2.6 mm from the nearest points) at 600 and 2400 coarse vertices: the force is the tool's
    # and the tissue's, not the mesh's. With the patch centred on the points it was 0.27-1.22 of
    # the corrected Hertz law; with its apex row (OrganCoupling._seat_apexes) 0.982-0.994
    # (measured): 3 % allowed (the layer factor's fit and the sphere against the paraboloid).
    # (mjbem.bench.contact.between_rows: nu 0.48, d 0.5 / 1 / 3 mm, the bench's table)
    from mjbem.bench.contact import between_rows

    rows = between_rows((600, 2400))
    assert len(rows) == 6
    for n, off, ratio in rows:
        assert np.all(np.abs(ratio - 1.0) < 0.03), (n, off, ratio)


def test_contact_points_lie_on_the_true_surface():
    # The liver's contact points sit on its fine surface (ContactPoints.onto), not on the coarse
    # chords (its vertices 0.14 mm outside, its centroids inside); at rest each point's
    # current position is its rest position (the offset of the corners' blend carried along).
    from mjbem.models import MODELS_DIR
    from mjbem.plugin.scene import load_scene
    from mjbem.surfaces.projector import Projector

    _, _, plugin = load_scene(MODELS_DIR / "scenes" / "liver.xml")
    cp = plugin.organs["liver"].coupling
    fine = cp.organ.surfaces.fine
    projector = Projector(np.asarray(fine.vertices), np.asarray(fine.faces))
    rest = cp.points.rest
    off = np.linalg.norm(projector.closest(rest)[0] - rest, axis=1)
    assert np.mean(off < 1e-9) > 0.999, np.sort(off)[-10:]   # all but a fold's few
    coarse = np.asarray(cp.organ.surfaces.coarse.vertices)
    assert np.linalg.norm(projector.closest(coarse)[0] - coarse, axis=1).max() > 1e-4
    assert np.allclose(cp.point_targets(), rest, rtol=0, atol=1e-12)


def test_curvature_softens_a_sphere_on_a_convex_organ():
    # Hertz's effective radius 1/(1/R + H) with the organ's mean curvature at the point; capped
    # at MAX_CONFORMITY R on a concave one; flat tools unchanged.
    from mjbem.models import MODELS_DIR
    from mjbem.plugin import patch
    from mjbem.plugin.scene import load_scene

    _, _, plugin = load_scene(MODELS_DIR / "scenes" / "liver.xml")
    pc = plugin.organs["liver"].coupling._patch
    ids = np.arange(len(pc.curvature))
    R = np.full(len(ids), 0.01)
    kind = np.full(len(ids), patch.CURVED)
    eff = pc.effective_tool(kind, R, ids)
    H = pc.curvature
    convex = H > 1.0
    assert np.allclose(eff[convex], 1.0 / (1.0 / R[convex] + H[convex]))
    assert np.all(eff[convex] < R[convex])
    assert np.all(eff <= patch.MAX_CONFORMITY * R + 1e-15)
    flat = pc.effective_tool(np.full(len(ids), patch.FLAT), R, ids)
    assert np.array_equal(flat, R)
