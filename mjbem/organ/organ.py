"""An organ as a physical object: surfaces, material, compliance, pressure mask and particle state.

Data flow of :meth:`Organ.step` (Zhu & Gu 2012, sections 3.2-3.4)::

    loads on particles / surface points / coarse vertices        apply_forces()   (N)
      -> nodal forces on the coarse mesh (barycentric split)     held until clear_forces()
      -> forces on held vertices go into the support; the rest through the pressure mask
      -> coarse target displacements  u = Xi f                   Compliance      (m)
      -> particle targets  x_t = x_rest + B u                    barycentric map
      -> zero-length damped springs  x'' = k (x_t - x) - d x'    SpringLayer     (per unit mass)
      -> particle positions; render vertices on demand through the kernel map

Targets are recomputed only when the load changed; an organ whose particles have settled on
unchanged targets (in particular an untouched organ at rest) skips the spring update.

Units: metres, seconds, newtons, kilograms; the material's ``stiffness`` (1/s^2) and
``damping`` (1/s) are rates per unit particle mass (see :mod:`mjbem.organ.material`).
"""

from __future__ import annotations

import time
import warnings
from types import SimpleNamespace

import numpy as np
from scipy import sparse

from mjbem import checks
from mjbem.constants import DEFAULT_MASK_SCALE
from mjbem.organ.loads import (NO_LOAD, NodalLoad, TargetMap, check_barycentric, check_forces,
                               check_indices, check_sorted_load, project_points)
from mjbem.organ.material import PRESETS, Material
from mjbem.organ.springs import SpringLayer
from mjbem.surfaces.interp import barycentric_map
from mjbem.surfaces.meshcheck import organ_surface_arrays, signed_volume
from mjbem.surfaces.particles import particle_area_shares

__all__ = ["Organ", "OrganState", "SETTLE_TOLERANCE", "SETTLE_CHECK_INTERVAL"]

#: Default settle tolerance (m): when the load has not changed, every particle is within this
#: distance of its target and moves slower than ``tolerance * omega0``, the particles are snapped
#: onto their targets and the spring update stops until the load changes. 1 nm: far below what
#: a render or a contact can resolve, and 1e-8 of a 10 cm organ.
SETTLE_TOLERANCE = 1.0e-9

#: While the load is unchanged, the settle test (two passes over the state) runs every this many
#: steps, so that its cost is a small fraction of a spring update.
SETTLE_CHECK_INTERVAL = 8


class OrganState(SimpleNamespace):
    """A snapshot of an organ's dynamic state (copies), from :meth:`Organ.get_state`."""


def _as_readonly(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


class Organ:
    """A deformable organ: BEM statics, particle-spring dynamics, and their state.

    Parameters
    ----------
    surfaces : OrganSurfaces-like
        The organ's three surfaces (:mod:`mjbem.surfaces.build`): ``.coarse`` (``trimesh.Trimesh``, m,
        the BEM mesh, closed and outward), ``.particles`` (``.positions (p, 3)``, ``.face (p,)``
        and ``.barycentric (p, 3)`` on the coarse mesh) and, for :meth:`render_vertices`,
        ``.fine`` (``trimesh.Trimesh``) with a ``(r, p)`` particle -> render map.
    material : Material, optional
        Default :meth:`Material.porcine_liver`.
    fixed : (n,) bool, optional
        Held coarse vertices (zero displacement). Default: ``compliance.fixed`` if a compliance
        is given, else ``surfaces.fixed``. An organ must be held somewhere.
    compliance : mjbem.bem.operator.Compliance-like, optional
        Precomputed operator with ``.displacement(forces, indices=...)`` (and, if present, the
        fast ``.free_displacement(indices, forces)``, ``.young_modulus``, ``.poisson_ratio``,
        ``.fixed``, ``.with_young_modulus(E)``). Default: ``Compliance.build(...)`` on the coarse
        mesh (from the on-disk cache when available). One built for another ``E`` is rescaled;
        one built for another Poisson ratio is rejected.
    mask_scale : float or None
        The paper's mask scale (neighbours / coarse vertices, 0.01-0.05) of the default
        :class:`mjbem.bem.mask.PressureMask`, which leaves the held vertices out. ``None``: no mask
        (forces act on the vertices they land on).
    mask : object, optional
        A ready mask with ``.spread(indices, forces) -> (indices, forces)``; overrides
        ``mask_scale``.
    particle_masses : (p,) float or float, optional
        Particle masses (kg). Default: the organ's mass ``density * volume`` (volume enclosed
        by the coarse mesh) shared among the particles by surface-area fraction (see
        :func:`mjbem.surfaces.particles.particle_area_shares`). The masses do not change the motion (the spring rates
        are per unit mass); they set :meth:`spring_forces` and :meth:`kinetic_energy`.
    render_map : (r, p) sparse or dense, optional
        Particle displacements -> render-vertex displacements (rows normalized). Default: the
        surfaces' own map (``particles_to_render``, ``render_map`` or ``kernel_map``).
    integrator : {"exact", "rk2"}
        Spring integrator (:class:`mjbem.organ.springs.SpringLayer`). ``"exact"`` is stable for any
        step.
    settle_tolerance : float
        Distance (m) under which settled particles are snapped onto unchanged targets and stop
        being updated (:data:`SETTLE_TOLERANCE`); 0 disables settling.
    cache : bool
        Whether the default compliance may use the on-disk cache.

    Attributes
    ----------
    n_particles : int
    n_vertices : int
        Coarse vertices.
    fixed : (n,) bool
    particle_masses : (p,) float
        kg.
    volume : float
        Volume enclosed by the coarse mesh (m^3); set when the masses come from the density
        (``particle_masses`` not given).
    """

    def __init__(
        self,
        surfaces,
        material: Material | None = None,
        *,
        fixed=None,
        compliance=None,
        mask_scale: float | None = DEFAULT_MASK_SCALE,
        mask=None,
        particle_masses=None,
        render_map=None,
        integrator: str = "exact",
        settle_tolerance: float = SETTLE_TOLERANCE,
        cache: bool = True,
    ):
        material = Material.porcine_liver() if material is None else material
        if not isinstance(material, Material):
            raise TypeError(f"material must be a mjbem.Material, got {type(material).__name__}")
        vertices, faces, positions, face, bary, fine, own_map = organ_surface_arrays(surfaces)
        self.surfaces = surfaces
        n, p = len(vertices), len(positions)
        self.n_vertices, self.n_particles = n, p
        self._coarse_vertices, self._coarse_faces = vertices, faces
        self._particle_face, self._particle_bary = face, bary

        self.fixed = self._fixed_mask(fixed, compliance, surfaces, n)
        self._free = np.flatnonzero(~self.fixed)
        self.compliance = self._compliance(compliance, material, cache)
        self.mask = mask if mask is not None else self._default_mask(mask_scale)
        self._response = self._masked_compliance()

        B = barycentric_map(faces, face, bary, n)
        self.barycentric_map = B
        self.particle_masses = self._masses(particle_masses, material, B)
        self._render_map = self._check_render_map(render_map if render_map is not None else own_map, fine)
        self._fine_rest = None if fine is None else np.asarray(fine.vertices, dtype=float).copy()

        # Rest state: the particle positions the surfaces give (read-only, never written).
        self._rest = _as_readonly(positions.copy())
        self._x = positions.copy()
        self._v = np.zeros((p, 3))
        self._targets = positions.copy()
        self._target_map = TargetMap(B, self._free, self._rest)
        self._target_map.use(self.compliance, self._response, self.mask)
        self._loads = NodalLoad(n)             # nodal forces on coarse vertices, before the mask
        self._fixed_force = np.zeros(3)        # part of the load taken by the support (N)
        self._free_force = np.zeros(3)         # part of the load carried elastically (N)
        self._felt = np.zeros((1, 3))          # the free load filtered by the spring dynamics
        self._felt_rate = np.zeros((1, 3))
        self._time = 0.0

        self.integrator = integrator
        self.settle_tolerance = checks.nonnegative("settle_tolerance", settle_tolerance, "m")
        self._material = material
        self._build_springs()
        self._checked_dt = None  # last dt checked for RK2 stability
        self._dirty = False      # load changed since targets were computed
        self._settled = True     # particles sit exactly on their targets with zero velocity
        self._static_steps = 0   # steps since the load last changed
        self._last_load = NO_LOAD  # (indices, forces) on free vertices behind the targets

        self._x_view, self._v_view = _as_readonly(self._x), _as_readonly(self._v)
        self._targets_view = _as_readonly(self._targets)
        self._revision = 0       # bumped whenever the particle positions change
        self._targets_revision = 0   # ... and the particle targets
        #: Seconds the last :meth:`step` spent on the ``targets`` (load -> mask -> BEM ->
        #: particle targets; 0 when the load did not change) and on the ``springs``.
        self.step_timings = {"targets": 0.0, "springs": 0.0}

    @classmethod
    def from_model(cls, model, material: Material | None = None, *, coarse_vertices=None,
                   particle_density: float = 1.0, **kwargs) -> "Organ":
        """An organ from a model folder of ``models/`` (:func:`mjbem.models.load`).

        Parameters
        ----------
        model : str, path or mjbem.organ.loader.OrganModel
            ``"liver"``, ``"kidney"``, a model folder, or a loaded model.
        material : Material, optional
            Default: the model's preset (``Material.porcine_liver()`` / ``porcine_kidney()``)
            with the model's own ``young_modulus``, ``poisson_ratio`` and ``density``.
        coarse_vertices, particle_density
            Passed to :func:`mjbem.models.load` when ``model`` is a name or folder.
        **kwargs
            The other :class:`Organ` arguments (``mask_scale``, ``integrator``, ...).
        """
        if not hasattr(model, "surfaces"):
            from mjbem.organ.loader import load

            model = load(model, coarse_vertices=coarse_vertices, particle_density=particle_density)
        if material is None:
            spec = dict(getattr(model, "material", None) or {})
            preset = spec.pop("preset", None)
            material = Material.preset(preset) if preset in PRESETS else Material()
            fields = {k: spec[k] for k in ("young_modulus", "poisson_ratio", "density",
                                           "stiffness", "damping") if k in spec}
            material = material.replace(**fields) if fields else material
        kwargs.setdefault("fixed", getattr(model, "fixed", None))
        return cls(model.surfaces, material, **kwargs)

    # -----------------------------------------------------------------------------------------
    # construction helpers
    # -----------------------------------------------------------------------------------------

    @staticmethod
    def _fixed_mask(fixed, compliance, surfaces, n):
        source = "fixed"
        if fixed is None and compliance is not None and getattr(compliance, "fixed", None) is not None:
            fixed, source = compliance.fixed, "compliance.fixed"
        if fixed is None:
            fixed, source = getattr(surfaces, "fixed", None), "surfaces.fixed"
        if fixed is None:
            raise ValueError(
                "an organ must be held somewhere (a free body under traction has rigid-body "
                "modes): pass fixed=(n,) bool over the coarse vertices"
            )
        fixed = np.asarray(fixed)
        if fixed.dtype != bool or fixed.shape != (n,):
            raise ValueError(f"{source} must be a boolean mask of shape ({n},); got {fixed.dtype} {fixed.shape}")
        if not fixed.any() or fixed.all():
            raise ValueError(f"{source} must hold some but not all of the {n} coarse vertices; "
                             f"it holds {int(fixed.sum())}")
        if compliance is not None and getattr(compliance, "fixed", None) is not None:
            if not np.array_equal(np.asarray(compliance.fixed), fixed):
                raise ValueError("fixed differs from the compliance's own fixed region")
        return fixed.copy()

    def _compliance(self, compliance, material, cache):
        if compliance is None:
            from mjbem.bem.operator import Compliance

            return Compliance.build(self._coarse_vertices, self._coarse_faces, self.fixed,
                                    material.young_modulus, material.poisson_ratio, cache=cache)
        nu = getattr(compliance, "poisson_ratio", None)
        if nu is not None and not np.isclose(nu, material.poisson_ratio, rtol=0, atol=1e-12):
            raise ValueError(f"compliance was built for poisson_ratio {nu}, the material has "
                             f"{material.poisson_ratio}: rebuild it (nu cannot be rescaled)")
        E = getattr(compliance, "young_modulus", None)
        if E is not None and E != material.young_modulus:
            compliance = compliance.with_young_modulus(material.young_modulus)
        return compliance

    def _masked_compliance(self):
        """The operator a step applies: the compliance with the mask folded in when both allow
        it (:meth:`mjbem.bem.operator.Compliance.masked`), else None (spread, then multiply)."""
        if self.mask is None or not hasattr(self.mask, "matrix") or not hasattr(self.compliance, "masked"):
            return None
        return self.compliance.masked(self.mask.matrix)

    def _default_mask(self, mask_scale):
        if mask_scale is None:
            return None
        from mjbem.bem.mask import PressureMask

        return PressureMask(self._coarse_vertices, self._coarse_faces, scale=mask_scale,
                            exclude=self.fixed)

    def _masses(self, given, material, B):
        p = self.n_particles
        if given is not None:
            m = np.broadcast_to(np.asarray(given, dtype=float), (p,)).copy()
            if not (np.isfinite(m).all() and (m > 0).all()):
                i = int(np.flatnonzero(~(np.isfinite(m) & (m > 0)))[0])
                raise ValueError(f"particle_masses must be finite and > 0 kg; particle {i} has {m[i]}")
            self._masses_given = True
            return m
        volume = signed_volume(self._coarse_vertices, self._coarse_faces)
        if not volume > 0:
            raise ValueError(f"the coarse mesh encloses volume {volume} m^3: it must be closed and "
                             "outward-oriented to give the organ's mass")
        self._masses_given = False
        self.volume = volume
        return material.density * volume * particle_area_shares(self._coarse_vertices,
                                                                self._coarse_faces, B)

    def _check_render_map(self, render_map, fine):
        if render_map is None:
            return None
        R = render_map if sparse.issparse(render_map) else np.asarray(render_map, dtype=float)
        if R.ndim != 2 or R.shape[1] != self.n_particles:
            raise ValueError(f"render_map must be (r, {self.n_particles}); got {R.shape}")
        if fine is not None and R.shape[0] != len(fine.vertices):
            raise ValueError(f"render_map has {R.shape[0]} rows, the fine mesh {len(fine.vertices)} vertices")
        return sparse.csr_matrix(R) if sparse.issparse(R) else R

    def _build_springs(self):
        m = self._material
        self._springs = SpringLayer.from_rates(m.stiffness, m.damping, self.particle_masses,
                                               integrator=self.integrator)
        # The reaction filter: one unit-mass "particle" with the same rates (see reaction_force).
        self._filter = SpringLayer.from_rates(m.stiffness, m.damping, 1.0, integrator=self.integrator)

    # -----------------------------------------------------------------------------------------
    # material
    # -----------------------------------------------------------------------------------------

    @property
    def material(self) -> Material:
        """The organ's :class:`Material`. Assigning a new one takes effect at the next step:
        new spring rates and masses (density), ``E`` by rescaling the compliance (free); a new
        Poisson ratio needs a new compliance and raises ``ValueError``."""
        return self._material

    @material.setter
    def material(self, material: Material) -> None:
        if not isinstance(material, Material):
            raise TypeError(f"material must be a mjbem.Material, got {type(material).__name__}")
        old = self._material
        if material.poisson_ratio != old.poisson_ratio:
            raise ValueError(f"poisson_ratio {old.poisson_ratio} -> {material.poisson_ratio} needs "
                             "a new compliance operator: build a new Organ")
        if material.young_modulus != old.young_modulus:
            self.compliance = self.compliance.with_young_modulus(material.young_modulus)
            if self._response is not None:
                self._response = self._response.with_young_modulus(material.young_modulus)
            self._target_map.use(self.compliance, self._response, self.mask)
            self._dirty = True
            self._last_load = None  # same load, new targets
        if material.density != old.density and not self._masses_given:
            self.particle_masses = self.particle_masses * (material.density / old.density)
        self._material = material
        self._build_springs()
        self._checked_dt = None
        self._settled = False
        self._static_steps = 0

    # -----------------------------------------------------------------------------------------
    # loads
    # -----------------------------------------------------------------------------------------

    def apply_forces(self, forces, *, particles=None, faces=None, barycentric=None, points=None,
                     vertices=None) -> None:
        """Add point forces to the organ's load; the load is held until :meth:`clear_forces`.

        Give exactly one way to place the forces:

        - ``particles``: particle indices; the force acts at the particle's rest point on its
          coarse face;
        - ``faces`` and ``barycentric``: coarse face indices and barycentric coordinates;
        - ``points``: points (m), projected onto the rest coarse mesh (closest point);
        - ``vertices``: coarse vertex indices.

        Each force is split among its face's three coarse vertices by barycentric weight (this
        conserves the total force and, to first order, its moment). Forces that land on held
        vertices go straight into the support; the rest go through the pressure mask into the
        compliance at the next :meth:`step`.

        Parameters
        ----------
        forces : (k, 3) float or (3,) float
            Forces on the organ (N), world frame.
        particles : (k,) int, optional
        faces : (k,) int, optional
        barycentric : (k, 3) float, optional
            Non-negative, rows summing to 1 (within :data:`mjbem.organ.loads.BARYCENTRIC_TOLERANCE`).
        points : (k, 3) float, optional
        vertices : (k,) int, optional

        Raises
        ------
        ValueError
            A non-finite force (naming its index), wrong shapes, indices out of range, invalid
            barycentric coordinates, or not exactly one placement.
        """
        f = check_forces(forces)
        k = f.shape[0]
        given = [name for name, value in (("particles", particles), ("faces", faces),
                                          ("points", points), ("vertices", vertices))
                 if value is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of particles, faces (+barycentric), points, "
                             f"vertices; got {given or 'none'}")
        if (barycentric is not None) != (faces is not None):
            raise ValueError("faces and barycentric go together")
        if vertices is not None:
            idx = check_indices("vertices", vertices, k, self.n_vertices)
            self._add_nodal(idx, f)
            return
        if particles is not None:
            pid = check_indices("particles", particles, k, self.n_particles)
            tri, w = self._particle_face[pid], self._particle_bary[pid]
        elif faces is not None:
            tri = check_indices("faces", faces, k, len(self._coarse_faces))
            w = check_barycentric(barycentric, k)
        else:
            tri, w = project_points(self._coarse_vertices, self._coarse_faces, points, k)
        corners = self._coarse_faces[tri].reshape(-1)
        self._add_nodal(corners, (w[:, :, None] * f[:, None, :]).reshape(-1, 3))

    def _add_nodal(self, idx: np.ndarray, f: np.ndarray) -> None:
        if self._loads.add(idx, f):
            self._dirty = True

    def clear_forces(self) -> None:
        """Remove the whole load (the organ then recovers with its viscosity)."""
        if self._loads.clear():
            self._dirty = True

    def set_load(self, vertices, forces) -> None:
        """Replace the whole load by nodal forces on coarse vertices (N).

        ``clear_forces()`` then ``apply_forces(forces, vertices=vertices)`` in one call, for
        callers that hand the organ a new contact load every step (the MuJoCo coupling): the
        vertices must be sorted and distinct, which spares the bookkeeping a general load needs.

        Parameters
        ----------
        vertices : (k,) int
            Coarse vertices, strictly increasing.
        forces : (k, 3) float
            Their forces (N), finite.
        """
        idx, f = check_sorted_load(vertices, forces, self.n_vertices)
        self.clear_forces()
        if len(idx):
            self._loads.replace(idx, f)
            self._dirty = True

    @property
    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """The current load as nodal forces on coarse vertices, before the mask.

        Returns
        -------
        indices : (m,) int
            Loaded coarse vertices.
        forces : (m, 3) float
            Their forces (N).
        """
        return self._loads.current()

    def forces_for_displacement(self, vertices, displacements) -> np.ndarray:
        """Forces at a few free coarse vertices that put their targets at given displacements.

        Solves the small capacitance system ``C_ss f = u - u_load`` (ArtDefo), where ``C_ss``
        (3k x 3k) is the response at the vertices to forces at the vertices, through the mask
        and the compliance, and ``u_load`` the displacement that the current load already gives
        there. Adding the result with ``apply_forces(f, vertices=vertices)`` makes those targets
        ``u`` exactly (a prescribed-displacement contact, e.g. a probe held at a depth). Cost:
        ``3k`` compliance products and a ``3k`` solve; meant for a few vertices.

        Parameters
        ----------
        vertices : (k,) int
            Distinct, free coarse vertices.
        displacements : (k, 3) float
            Their target displacements from rest (m).

        Returns
        -------
        forces : (k, 3) float
            N.
        """
        u = check_forces(displacements, "displacements", "m", "displacement")
        k = u.shape[0]
        idx = check_indices("vertices", vertices, k, self.n_vertices)
        if len(np.unique(idx)) != k:
            raise ValueError("vertices must be distinct")
        if self.fixed[idx].any():
            raise ValueError(f"vertices {idx[self.fixed[idx]].tolist()} are held: their "
                             "displacement is zero whatever the force")
        C = np.empty((3 * k, 3 * k))
        for j in range(3 * k):
            unit = np.zeros((k, 3))
            unit[j // 3, j % 3] = 1.0
            C[:, j] = self._free_response(idx, unit)[idx].reshape(-1)
        current = self._free_response(*self.load)[idx] if self._loads.touched else np.zeros((k, 3))
        return np.linalg.solve(C, (u - current).reshape(-1)).reshape(k, 3)

    def _free_response(self, idx, f) -> np.ndarray:
        """(n, 3) coarse displacement of nodal forces on free vertices (mask, compliance)."""
        keep = ~self.fixed[idx]
        return self._target_map.displacement(idx[keep], f[keep])

    # -----------------------------------------------------------------------------------------
    # stepping
    # -----------------------------------------------------------------------------------------

    def _update_targets(self) -> None:
        """Load -> mask -> compliance -> particle targets, when the load really changed.

        A load equal (bit for bit) to the one behind the current targets, e.g. the same contact
        forces cleared and applied again, keeps the targets and the settle count.
        """
        self._dirty = False
        idx, f, held_force = self._loads.on_free(self.fixed)
        self._fixed_force[:] = 0.0 if held_force is None else held_force
        last = self._last_load
        if last is not None and np.array_equal(idx, last[0]) and np.array_equal(f, last[1]):
            return                                   # same load: the targets stand
        self._last_load = (idx, f)
        self._free_force[:] = f.sum(axis=0)
        self._static_steps = 0
        self._settled = False
        if idx.size == 0:
            self._targets[...] = self._rest
        else:
            self._target_map.compute(idx, f, self._targets)
        self._targets_revision += 1

    def targets_for(self, free_displacements, out=None) -> np.ndarray:
        """Particle targets for given displacements of the free coarse vertices.

        ``rest + B_free u_free`` (the barycentric map restricted to the free vertices), without
        temporaries.

        Parameters
        ----------
        free_displacements : (n_free, 3) or (3 n_free,) float
            Displacements of the free coarse vertices (m), in the order of ``~fixed``, as
            :meth:`mjbem.bem.operator.Compliance.free_displacement` returns them.
        out : (p, 3) float64 array, optional
            Where to write the result (a new array by default; never the organ's own state).

        Returns
        -------
        (p, 3) float
            Particle targets (m).
        """
        return self._target_map.targets_for(free_displacements, out)

    def step(self, dt: float) -> None:
        """Advance the organ by ``dt`` seconds under its current load.

        Recomputes the targets if the load changed, then moves every particle with the spring
        layer (targets held constant over the step) and advances the reaction force. Skips the
        spring update while the particles are settled on unchanged targets.

        Parameters
        ----------
        dt : float
            Step (s), > 0. Any size with the exact integrator.
        """
        dt = checks.positive("dt", dt, "s")
        self._time += dt
        if self.integrator == "rk2" and dt != self._checked_dt:
            self._check_rk2(dt)
        t0 = time.perf_counter()
        if self._dirty:
            self._update_targets()
        t1 = time.perf_counter()
        timings = self.step_timings
        timings["targets"] = t1 - t0
        if self._settled:
            timings["springs"] = 0.0
            return
        self._springs.step(self._x, self._v, self._targets, dt, out=(self._x, self._v))
        free = self._free_force[None, :]
        self._filter.step(self._felt, self._felt_rate, free, dt, out=(self._felt, self._felt_rate))
        self._static_steps += 1
        self._revision += 1
        if self.settle_tolerance > 0 and self._static_steps % SETTLE_CHECK_INTERVAL == 0:
            self._try_settle()
        timings["springs"] = time.perf_counter() - t1

    def _check_rk2(self, dt: float) -> None:
        self._checked_dt = dt
        radius = self._springs.spectral_radius(dt)
        if radius > 1.0:
            warnings.warn(
                f"rk2 is unstable at dt = {dt:g} s for k = {self._material.stiffness:g} 1/s^2, "
                f"d = {self._material.damping:g} 1/s: the error grows by {radius:.6g} per step "
                "(use integrator='exact', stable for any dt)",
                RuntimeWarning,
                stacklevel=3,
            )

    def _try_settle(self) -> None:
        tol = self.settle_tolerance
        if np.max(np.abs(self._v)) > tol * self._material.natural_frequency:
            return
        if np.max(np.abs(self._x - self._targets)) > tol:
            return
        self._revision += 1
        self._x[...] = self._targets
        self._v[...] = 0.0
        self._felt[0] = self._free_force
        self._felt_rate[...] = 0.0
        self._settled = True

    def reset(self) -> None:
        """Restore the rest state exactly: rest positions (bit for bit), zero velocities, no
        load, zero reaction, time 0. The material is kept."""
        self._loads.reset()
        self._x[...] = self._rest
        self._v[...] = 0.0
        self._revision += 1
        self._targets_revision += 1
        self._targets[...] = self._rest
        self._fixed_force[:] = 0.0
        self._free_force[:] = 0.0
        self._felt[...] = 0.0
        self._felt_rate[...] = 0.0
        self._time = 0.0
        self._dirty = False
        self._settled = True
        self._static_steps = 0
        self._last_load = NO_LOAD

    def get_state(self) -> OrganState:
        """A copy of the full dynamic state (for :meth:`set_state`: replays are bit-identical)."""
        return OrganState(
            positions=self._x.copy(), velocities=self._v.copy(), targets=self._targets.copy(),
            **self._loads.snapshot(),
            fixed_force=self._fixed_force.copy(), free_force=self._free_force.copy(),
            felt=self._felt.copy(), felt_rate=self._felt_rate.copy(), time=self._time,
            dirty=self._dirty, settled=self._settled, static_steps=self._static_steps,
            last_load=self._last_load,
        )

    def set_state(self, state: OrganState) -> None:
        """Restore a state taken with :meth:`get_state` on this organ."""
        if state.positions.shape != self._x.shape or state.load.shape != self._loads.forces.shape:
            raise ValueError("state belongs to an organ of another size")
        self._x[...] = state.positions
        self._v[...] = state.velocities
        self._revision += 1
        self._targets_revision += 1
        self._targets[...] = state.targets
        self._loads.restore(state.load, state.touched, getattr(state, "touched_unique", False))
        self._fixed_force[:] = state.fixed_force
        self._free_force[:] = state.free_force
        self._felt[...] = state.felt
        self._felt_rate[...] = state.felt_rate
        self._time = state.time
        self._dirty, self._settled = state.dirty, state.settled
        self._static_steps = state.static_steps
        self._last_load = state.last_load

    # -----------------------------------------------------------------------------------------
    # outputs
    # -----------------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated time since construction or :meth:`reset` (s)."""
        return self._time

    @property
    def at_rest(self) -> bool:
        """True when nothing loads the organ and its particles sit at rest on their rest
        positions: :meth:`step` then costs almost nothing."""
        return self._settled and not self._dirty and not self._loads.any_nonzero()

    @property
    def settled(self) -> bool:
        """True when the particles sit on unchanged targets with zero velocity (loaded or not)."""
        return self._settled and not self._dirty

    @property
    def rest_positions(self) -> np.ndarray:
        """(p, 3) float, read-only: the particles' rest positions (m)."""
        return self._rest

    @property
    def particle_positions(self) -> np.ndarray:
        """(p, 3) float, read-only view: current particle positions (m)."""
        return self._x_view

    @property
    def particle_velocities(self) -> np.ndarray:
        """(p, 3) float, read-only view: current particle velocities (m/s)."""
        return self._v_view

    @property
    def particle_targets(self) -> np.ndarray:
        """(p, 3) float, read-only view: the BEM target of every particle for the load at the
        last step (m)."""
        return self._targets_view

    @property
    def revision(self) -> int:
        """A counter that changes whenever the particle positions change (a step that moved
        them, :meth:`place_particles`, :meth:`reset`, :meth:`set_state`): a consumer that
        mirrors the surface (a collision surface, a render mesh) rewrites it only when this
        differs from the value it last saw."""
        return self._revision

    @property
    def targets_revision(self) -> int:
        """Like :attr:`revision`, for the particle targets (:attr:`particle_targets`)."""
        return self._targets_revision

    @property
    def response(self):
        """The operator a step multiplies the load by: the compliance with the pressure mask
        folded in (:meth:`mjbem.bem.operator.Compliance.masked`; forces on held vertices go into the
        support), the plain compliance when the organ has no mask, or None when a custom mask
        cannot be folded in (no ``.matrix``). Shared, not copied; read it, do not modify it."""
        if self._response is not None:
            return self._response
        return self.compliance if self.mask is None else None

    @property
    def springs(self) -> SpringLayer:
        """The particles' spring-damper layer (:class:`mjbem.organ.springs.SpringLayer`)."""
        return self._springs

    def place_particles(self, particles, positions) -> None:
        """Put particles at given positions, at rest (zero velocity), and wake the organ.

        For contacts that prescribe where the surface is (an instrument holding it): the
        particles then follow their targets from there with the spring dynamics. Their targets
        and the load are unchanged.

        Parameters
        ----------
        particles : (k,) int
            Distinct particle indices.
        positions : (k, 3) float
            Positions (m), finite.
        """
        idx = np.asarray(particles)
        if idx.ndim != 1 or idx.dtype.kind not in "iu":
            raise ValueError(f"particles must be (k,) integers; got {idx.shape} {idx.dtype}")
        pos = np.asarray(positions, dtype=float)
        if pos.shape != (idx.size, 3):
            raise ValueError(f"positions must be ({idx.size}, 3) (m); got {pos.shape}")
        if idx.size == 0:
            return
        lo, hi = idx.min(), idx.max()
        if lo < 0 or hi >= self.n_particles:
            raise ValueError(f"particles must lie in [0, {self.n_particles}); got {lo}..{hi}")
        if not np.isfinite(pos.sum()):
            raise ValueError("positions must be finite")
        self._x[idx] = pos
        self._v[idx] = 0.0
        self._settled = False
        self._revision += 1

    @property
    def displacements(self) -> np.ndarray:
        """(p, 3) float: particle displacements from rest (m), a new array."""
        return self._x - self._rest

    @property
    def has_render_mesh(self) -> bool:
        """Whether the organ has a render (fine) mesh and a particle -> render map."""
        return self._render_map is not None and self._fine_rest is not None

    def render_vertices(self, particle_positions=None) -> np.ndarray:
        """Deformed render (fine) mesh vertices through the kernel map.

        Parameters
        ----------
        particle_positions : (p, 3) float, optional
            A snapshot of :attr:`particle_positions` (m) to compute them from (a renderer on
            another thread); default the positions now.

        Returns
        -------
        vertices : (r, 3) float
            ``fine_rest + R @ (x - x_rest)`` (m).
        """
        if self._render_map is None or self._fine_rest is None:
            raise ValueError("this organ has no render mesh and particle -> render map "
                             "(surfaces.fine and its map, or render_map=...)")
        if particle_positions is None:
            if self._settled and not self._loads.any_nonzero():
                return self._fine_rest.copy()
            particle_positions = self._x
        return self._fine_rest + self._render_map @ (particle_positions - self._rest)

    @property
    def reaction_force(self) -> np.ndarray:
        """Total force the organ exerts on what loads it (N), world frame: ``(3,)``.

        It is minus the elastic force that holds the particle surface in its current shape,
        plus what the support takes directly::

            reaction = -(F_felt + F_held)

        ``F_held`` is the part of the load that landed on held vertices (the support pushes back
        at once). ``F_felt`` is the rest of the load passed through the particles' own spring
        dynamics: because every particle obeys the same linear ODE (rates per unit mass) and
        its target is linear in the load, the particle displacements are exactly those the
        BEM gives for the load ``F_felt`` (``x - x_rest = B Xi S F_felt`` for a load of fixed
        shape), i.e. ``F_felt`` is the force the current, lagging shape of the organ stores
        elastically. It is computed by the same integrator on one 3-vector: no compliance
        inverse is needed.

        In quasi-static equilibrium it is minus the applied load (Newton's third law). Under a
        constant push it grows smoothly from 0 to that value as the organ creeps (the paper's
        Fig. 9, chart 4: the least viscous organ reaches it fastest); after a release it decays
        as the organ recovers. The viscous part of the contact force, ``m d v``, is not in it.
        """
        return -(self._felt[0] + self._fixed_force)

    def spring_forces(self) -> np.ndarray:
        """(p, 3) float: spring-damper force on every particle, ``m (k (x_t - x) - d v)`` (N)."""
        m = self.particle_masses[:, None]
        mat = self._material
        return m * (mat.stiffness * (self._targets - self._x) - mat.damping * self._v)

    def kinetic_energy(self) -> float:
        """``sum 1/2 m |v|^2`` over the particles (J)."""
        return 0.5 * float(np.einsum("i,ij,ij->", self.particle_masses, self._v, self._v))

    @property
    def mass(self) -> float:
        """Total particle mass (kg)."""
        return float(self.particle_masses.sum())
