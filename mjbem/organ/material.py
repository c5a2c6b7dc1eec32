"""Material parameters of the hybrid model: elasticity for the BEM, spring rates for the dynamics.

Zhu & Gu (2012, Table 1) describe a soft organ with five numbers: Young's modulus ``E``, Poisson
ratio ``nu``, density ``rho``, spring stiffness ``k`` and damping ``d``. The first three have units
in the paper; ``k`` (0.2-0.6) and ``d`` (0.3-0.8) have none. :class:`Material` keeps all five in SI
units, with the spring parameters read as **rates per unit particle mass**:

``stiffness`` k (1/s^2) and ``damping`` d (1/s)
    Each surface particle obeys ``x'' = k (x_target - x) - d x'`` (plus ``f / m`` for a force
    applied directly to it). So ``k = omega0^2`` is the square of the undamped angular frequency
    and ``d = 2 zeta omega0`` is twice the decay rate; the damping ratio is
    ``zeta = d / (2 sqrt(k))``. A particle of mass ``m`` feels the spring force
    ``m k (x_target - x)`` (N) and the damping force ``-m d x'`` (N).

Why rates, not N/m per particle: a particle's mass is its share of the organ's mass, so it shrinks
as the particle surface is refined. A stiffness in N/m per particle would make the organ vibrate
faster every time the particle density is raised; a rate per unit mass makes the temporal
response a property of the material only, the same for every mesh. It also makes every particle of
an organ follow the *same* linear filter of its target, which is what lets
:class:`mjbem.organ.organ.Organ` report the organ's elastic reaction force exactly without inverting the
compliance (see :attr:`mjbem.organ.organ.Organ.reaction_force`).

Mapping from the paper's numbers
    The paper's damping ratios ``zeta = d / (2 sqrt(k))`` over its ranges are 0.19-0.89: lightly to
    nearly critically damped, which matches its Fig. 9 (visible vibration). That ratio does not
    depend on the unit of time; the time scale does. Reading the paper's ``k`` and ``d`` as
    dimensionless in a time unit ``tau`` gives ``k_SI = k / tau^2`` and ``d_SI = d / tau``. With
    ``tau = 0.1 s`` (:data:`PAPER_TIME_UNIT`) the paper's ranges become ``k`` 20-60 1/s^2 and ``d``
    3-8 1/s: natural frequencies of 0.7-1.2 Hz and decay times ``2 / d`` of 0.25-0.67 s, i.e. the
    vibrations, recoveries and creeps of the paper's Figs. 8 and 9 play out over 0.1-2 s, as they
    would in a visual/haptic simulator. (With ``tau = 1 s`` a recovery would take 3-10 s, and with
    the numbers as N/m per particle the response would depend on the particle count.)
    :meth:`Material.from_paper` applies this mapping; ``tau`` is a parameter.

The paper measured its ranges on porcine liver and kidney samples without separating the two
organs; the presets :meth:`Material.porcine_liver` (the default) and
:meth:`Material.porcine_kidney` are points inside those ranges, chosen by us (liver softer and
slightly less damped than kidney).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from mjbem import checks

__all__ = ["Material", "PAPER_TIME_UNIT", "PRESETS"]

#: Time unit (s) in which we read the paper's dimensionless spring stiffness and damping.
PAPER_TIME_UNIT = 0.1


#: The presets (:meth:`Material.preset`): porcine liver and kidney, points inside the paper's
#: ranges (SI units; stiffness and damping per unit particle mass).
PRESETS = {
    "porcine_liver": {"young_modulus": 100.0e3, "poisson_ratio": 0.48, "density": 1050.0,
                      "stiffness": 40.0, "damping": 6.0},
    "porcine_kidney": {"young_modulus": 110.0e3, "poisson_ratio": 0.47, "density": 1050.0,
                       "stiffness": 60.0, "damping": 8.0},
}


@dataclass(frozen=True)
class Material:
    """Elastic and dynamic parameters of one organ, in SI units.

    Parameters
    ----------
    young_modulus : float
        Young's modulus ``E`` (Pa), > 0. Scales the BEM compliance as ``1 / E``.
    poisson_ratio : float
        Poisson ratio ``nu``, in ``(-1, 0.5]`` (0.5, incompressible, is allowed: the BEM does not
        lock).
    density : float
        Mass density ``rho`` (kg/m^3), > 0. Gives the particle masses (the organ's mass shared
        among its particles); it does not change the spring dynamics, whose rates are per unit
        mass.
    stiffness : float
        Spring stiffness per unit particle mass ``k`` (1/s^2), > 0: ``k = omega0^2``.
    damping : float
        Spring damping per unit particle mass ``d`` (1/s), >= 0: ``d = 2 zeta omega0``.

    Raises
    ------
    ValueError
        If a value is not a finite real number or lies outside its range; the message names the
        parameter, the expected range and the value received.

    Examples
    --------
    >>> liver = Material.porcine_liver()
    >>> round(liver.damping_ratio, 3)
    0.474
    >>> softer = liver.replace(young_modulus=50e3)
    """

    young_modulus: float = 100.0e3
    poisson_ratio: float = 0.48
    density: float = 1050.0
    stiffness: float = 40.0
    damping: float = 6.0

    def __post_init__(self) -> None:
        E, nu = checks.check_material(self.young_modulus, self.poisson_ratio)
        rho = checks.positive("density", self.density, "kg/m^3")
        k = checks.positive("stiffness", self.stiffness, "1/s^2, per unit particle mass")
        d = checks.nonnegative("damping", self.damping, "1/s, per unit particle mass")
        # Store plain floats (so that e.g. numpy scalars compare and hash like floats).
        for name, value in zip(
            ("young_modulus", "poisson_ratio", "density", "stiffness", "damping"),
            (E, nu, rho, k, d),
        ):
            object.__setattr__(self, name, value)

    # ---------------------------------------------------------------------------------------
    # presets and conversions
    # ---------------------------------------------------------------------------------------

    @classmethod
    def porcine_liver(cls) -> "Material":
        """Porcine liver inside the paper's ranges (the default material).

        E 100 kPa, nu 0.48, rho 1050 kg/m^3, paper k 0.4 and d 0.6 (``k`` 40 1/s^2,
        ``d`` 6 1/s: 1.0 Hz, damping ratio 0.47).
        """
        return cls.preset("porcine_liver")

    @classmethod
    def porcine_kidney(cls) -> "Material":
        """Porcine kidney inside the paper's ranges.

        E 110 kPa, nu 0.47, rho 1050 kg/m^3, paper k 0.6 and d 0.8 (``k`` 60 1/s^2,
        ``d`` 8 1/s: 1.23 Hz, damping ratio 0.52).
        """
        return cls.preset("porcine_kidney")

    @classmethod
    def preset(cls, name: str) -> "Material":
        """A preset by name: one of :data:`PRESETS` (``"porcine_liver"``, ``"porcine_kidney"``)."""
        try:
            return cls(**PRESETS[name])
        except (KeyError, TypeError):
            raise ValueError(f"unknown material preset {name!r}; one of {sorted(PRESETS)}") from None

    @classmethod
    def from_paper(
        cls,
        young_modulus_kpa: float,
        poisson_ratio: float,
        density_g_cm3: float,
        stiffness: float,
        damping: float,
        *,
        time_unit: float = PAPER_TIME_UNIT,
    ) -> "Material":
        """Build a material from numbers in the units of the paper's Table 1.

        Parameters
        ----------
        young_modulus_kpa : float
            ``E`` in kPa (paper: 100-110).
        poisson_ratio : float
            ``nu`` (paper: 0.46-0.5).
        density_g_cm3 : float
            ``rho`` in g/cm^3 (paper: 1.0-1.1).
        stiffness, damping : float
            The paper's dimensionless ``k`` (0.2-0.6) and ``d`` (0.3-0.8).
        time_unit : float
            The time unit ``tau`` (s) in which ``k`` and ``d`` are read: ``k_SI = k / tau^2``
            (1/s^2), ``d_SI = d / tau`` (1/s). The damping ratio does not depend on it.

        Returns
        -------
        material : Material
        """
        tau = checks.positive("time_unit", time_unit, "s")
        return cls(
            young_modulus=1.0e3 * checks.finite("young_modulus_kpa", young_modulus_kpa, "kPa"),
            poisson_ratio=poisson_ratio,
            density=1.0e3 * checks.finite("density_g_cm3", density_g_cm3, "g/cm^3"),
            stiffness=checks.finite("stiffness", stiffness) / tau**2,
            damping=checks.finite("damping", damping) / tau,
        )

    def replace(self, **changes: float) -> "Material":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    # ---------------------------------------------------------------------------------------
    # derived quantities
    # ---------------------------------------------------------------------------------------

    @property
    def shear_modulus(self) -> float:
        """Shear modulus ``mu = E / (2 (1 + nu))`` (Pa)."""
        return self.young_modulus / (2.0 * (1.0 + self.poisson_ratio))

    @property
    def natural_frequency(self) -> float:
        """Undamped angular frequency of the spring layer ``omega0 = sqrt(k)`` (rad/s)."""
        return math.sqrt(self.stiffness)

    @property
    def damping_ratio(self) -> float:
        """Damping ratio ``zeta = d / (2 sqrt(k))`` (dimensionless; 1 is critical damping)."""
        return self.damping / (2.0 * math.sqrt(self.stiffness))

    @property
    def damped_frequency(self) -> float:
        """Angular frequency of free vibration ``omega0 sqrt(1 - zeta^2)`` (rad/s); 0 if
        ``zeta >= 1``."""
        zeta = self.damping_ratio
        return self.natural_frequency * math.sqrt(max(0.0, 1.0 - zeta * zeta))

    @property
    def decay_rate(self) -> float:
        """Slowest exponential decay rate of a released particle (1/s).

        ``d / 2`` when underdamped; ``d / 2 - sqrt(d^2 / 4 - k)`` (computed without cancellation)
        when overdamped: the creep/recovery rate of a very viscous organ, about ``k / d``.
        """
        a = 0.5 * self.damping
        disc = a * a - self.stiffness
        if disc <= 0.0:
            return a
        return self.stiffness / (a + math.sqrt(disc))
