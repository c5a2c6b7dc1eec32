"""Analytic contact references and the presses that check the physical contact against them
(issue 11; :mod:`mjbem.plugin.patch`): validation only, never imported by the runtime.

- :func:`corrected_hertz`: Hertz's ``F = 4/3 E* sqrt(R) d^1.5`` (``E* = E / (1 - nu^2)``) with
  Dimitriadis et al.'s correction for a layer of thickness ``h`` bonded to a rigid base
  (Biophys. J. 82, 2002, eqs. 10-11; their bonded-sample ``alpha_0(nu)``, ``beta_0(nu)``),
  ``x = sqrt(R d) / h``;
- :func:`corrected_punch`: Boussinesq's rigid flat punch ``F = 2 a E* d`` with the same layer's
  correction to second order in ``x = a / h``, ``1 / (1 + 2 alpha_0 x / pi)``: the first two
  terms of Dimitriadis' series come from the layer's far-field compliance and hold for any
  pressure distribution (the third-order term is below 0.02 % for ``a / h <= 0.1``);
- :func:`block_organ`: a box-like organ bonded on its bottom face (the layer);
- :func:`press_tool`, :func:`press_sphere`: a mocap tool lowered onto an organ's highest
  contact point (or one given) and held, its settled force.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["layer_coefficients", "corrected_hertz", "corrected_punch", "corrected_rectangle",
           "block_organ",
           "dome", "sphere_geoms", "punch_geoms", "press_tool", "press_sphere", "BLOCK_SIZE"]

#: The block's size (m): 12 x 12 cm, 6 cm thick (the layer thickness ``h``).
BLOCK_SIZE = (0.12, 0.12, 0.06)


def layer_coefficients(nu: float) -> tuple[float, float]:
    """Dimitriadis' ``alpha_0``, ``beta_0`` for a layer bonded to its base."""
    alpha = -(1.2876 - 1.4678 * nu + 1.3442 * nu**2) / (1.0 - nu)
    beta = (0.6387 - 1.0277 * nu + 1.5164 * nu**2) / (1.0 - nu)
    return alpha, beta


def corrected_hertz(E, nu, R, d, h):
    """Force (N) of a rigid sphere of radius ``R`` pressed ``d`` (m) into a bonded layer of
    thickness ``h`` (m), modulus ``E`` (Pa), Poisson ratio ``nu``."""
    x = np.sqrt(R * d) / h
    a0, b0 = layer_coefficients(nu)
    pi = np.pi
    series = (1.0 - 2.0 * a0 / pi * x + 4.0 * a0**2 / pi**2 * x**2
              - 8.0 / pi**3 * (a0**3 + 4.0 * pi**2 / 15.0 * b0) * x**3
              + 16.0 * a0 / pi**4 * (a0**3 + 3.0 * pi**2 / 5.0 * b0) * x**4)
    return 4.0 / 3.0 * E / (1.0 - nu**2) * np.sqrt(R) * np.asarray(d) ** 1.5 * series


def corrected_punch(E, nu, a, d, h):
    """Force (N) of a rigid flat punch of radius ``a`` pressed ``d`` (m) into the layer."""
    a0, _ = layer_coefficients(nu)
    return 2.0 * a * E / (1.0 - nu**2) * np.asarray(d) / (1.0 + 2.0 * a0 / np.pi * a / h)


def corrected_rectangle(E, nu, half_length, half_width, d, h):
    """Force (N) of a rigid rectangular punch (half sides ``half_length >= half_width``, m)
    pressed ``d`` into the layer: Dobry and Gazetas' fit for the rectangle's vertical stiffness
    on a half-space (J. Geotech. Eng. 112, 1986; ``K = 2 G L / (1 - nu) (0.73 + 1.54 chi^0.75)``,
    ``chi = A / (4 L^2)``, within a few percent of the exact solutions; a square is 1.006 times
    the equal-area disc, a 5:1 rectangle 1.18 times), with the layer's far-field correction of
    the equal-area disc (:func:`corrected_punch`)."""
    L, B = max(half_length, half_width), min(half_length, half_width)
    area = 4.0 * L * B
    chi = area / (4.0 * L * L)
    G = E / (2.0 * (1.0 + nu))
    a = np.sqrt(area / np.pi)
    a0, _ = layer_coefficients(nu)
    stiffness = 2.0 * G * L / (1.0 - nu) * (0.73 + 1.54 * chi**0.75)
    return stiffness * np.asarray(d) / (1.0 + 2.0 * a0 / np.pi * a / h)


def block_organ(n, nu, E=100e3, mask_scale=None, size=BLOCK_SIZE):
    """A box-like organ of about ``n`` coarse vertices (one particle each) bonded on its bottom
    face, modulus ``E``, Poisson ratio ``nu`` (the porcine liver's other material values)."""
    from mjbem.organ.material import Material
    from mjbem.organ.organ import Organ
    from mjbem.reference.scenes import _plate_mesh, particle_surfaces

    v, f = _plate_mesh(size, n)
    fixed = v[:, 2] < v[:, 2].min() + 1e-6
    mat = Material.porcine_liver().replace(young_modulus=E, poisson_ratio=nu)
    return Organ(particle_surfaces(v, f, fixed), mat, fixed=fixed, mask_scale=mask_scale)


def dome(rest):
    """The liver's right-lobe dome: its highest contact point with x < -3 cm (organ frame)."""
    lobe = np.flatnonzero(rest[:, 0] < -0.03)
    return rest[lobe[np.argmax(rest[lobe, 2])]]


def sphere_geoms(R):
    """A probe of radius ``R``: its sphere tip and a capsule shaft of the same radius."""
    return [f'<geom name="tip" type="sphere" size="{R!r}"/>',
            f'<geom name="shaft" type="capsule" size="{R!r} 0.05" pos="0 0 0.05"/>']


def punch_geoms(a):
    """A cylinder of radius ``a`` standing on its flat end (the body's origin)."""
    return [f'<geom type="cylinder" size="{a!r} 0.02" pos="0 0 0.02"/>']


def press_tool(organ, geoms, depths, bottom, site=None, steps=60, hold=10, organ_keys="",
               direction=None):
    """The settled force (N, its magnitude) of a mocap body with ``geoms`` (its lowest point
    ``bottom`` m below the body's origin) lowered over ``steps`` steps of 2 ms from 1 mm above
    ``site`` (organ frame, or a function of the contact points' rest positions giving it;
    default the contact point at the organ's top nearest its top centre) to each depth below
    it and held ``hold`` steps; and the coupling. ``organ`` an
    :class:`~mjbem.organ.organ.Organ`, or a model folder (then ``organ_keys``, e.g.
    ``"; coarse_vertices=600"``, go into its scene entry). ``direction``: the unit push (into
    the organ; default ``-z``), the body turned so that its own ``-z`` points along it."""
    import mujoco

    from mjbem.plugin.scene import load_scene
    from mjbem.reference.scenes import body_scene

    xml = body_scene("probe", geoms, mocap=True, option="", world=['<light pos="0 0 1"/>'])
    xml = xml.format(dt=0.002, x=0, y=0, z=0.3)
    if isinstance(organ, (str, os.PathLike)):
        xml = xml.replace('data="pos=0 0 0"', f'data="model={organ}; pos=0 0 0{organ_keys}"')
        model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml))
    else:
        model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    cp = plugin.organs["organ"].coupling
    rest = cp.points.rest
    if site is None:
        top = np.flatnonzero(rest[:, 2] > rest[:, 2].max() - 1e-9)
        site = rest[top[np.argmin(np.linalg.norm(rest[top, :2], axis=1))]]
    elif callable(site):
        site = site(rest)
    site = np.asarray(site, dtype=float)
    push = np.array([0.0, 0.0, -1.0]) if direction is None else np.asarray(direction, dtype=float)
    push = push / np.linalg.norm(push)
    mujoco.mju_quatZ2Vec(data.mocap_quat[0], -push)
    forces = []
    for d in np.atleast_1d(depths):
        plugin.reset()
        # travel: how far the tool's lowest point is past the site along the push
        for travel in np.r_[np.linspace(-1e-3, d, steps), np.full(hold, d)]:
            data.mocap_pos[0] = site + (travel - bottom) * push
            plugin.step()
        forces.append(float(np.linalg.norm(plugin.force("organ"))))
    return np.array(forces), cp


def press_sphere(organ, R, depths, **kw):
    """:func:`press_tool` with :func:`sphere_geoms` of radius ``R``."""
    return press_tool(organ, sphere_geoms(R), depths, R, **kw)
