"""Zero-length damped springs that pull each surface particle towards its BEM target.

Each particle obeys the linear ODE (Zhu & Gu 2012, eqs. 14-16 with ``l0 = 0``, as corrected in
``DESIGN.md``)::

    m x'' = k (x_t - x) - d x' + f

with mass ``m`` (kg), stiffness ``k`` (N/m), damping ``d`` (N s/m), target ``x_t`` (m) and an
optional external force ``f`` (N), all per particle; ``x_t`` and ``f`` are held constant over a
step (or ``x_t`` moves linearly over it, see :meth:`SpringLayer.step`). The three Cartesian
components decouple, so one step is a 2x2 linear map of the error ``e = x - x_t - f / k`` and
the velocity ``v``::

    [e, v](t + dt) = Phi(dt) [e, v](t)

Integrators
-----------
``"exact"`` (default)
    ``Phi = expm(A dt)`` with ``A = [[0, 1], [-w^2, -2 a]]``, ``w^2 = k / m``, ``a = d / (2 m)``,
    evaluated in closed form: with ``b^2 = a^2 - w^2``,
    ``expm(A t) = exp(-a t) [[C + a S, S], [-w^2 S, C - a S]]``, ``C = cosh(b t)``,
    ``S = sinh(b t) / b``, both entire functions of ``b^2 t^2`` (cos/sin when underdamped, a
    Taylor series near critical damping, exponentials written with ``expm1`` and the slow rate
    ``w^2 / (a + b)`` when overdamped). No formula divides by ``b``, so nothing blows up near
    critical damping, and nothing overflows for ``k / m`` up to 1e8 and ``dt`` of 0.1 s or more.
    The map is the exact flow of the ODE: stable for any ``dt``; the energy
    ``1/2 m v^2 + 1/2 k e^2`` never grows and is conserved (to rounding) when ``d = 0``.
``"rk2"``
    The paper's second-order Runge-Kutta (midpoint; Heun gives the same map on a linear ODE):
    ``Phi = I + A dt + (A dt)^2 / 2``. Conditionally stable: an eigenvalue ``lambda`` of ``A``
    is damped only while ``|1 + lambda dt + (lambda dt)^2 / 2| <= 1``; for a critically or
    over-damped particle that is ``|lambda| dt <= 2``, and an undamped one gains energy by a factor
    ``1 + (w dt)^4 / 4`` every step, whatever ``dt``.

Coefficients are computed once per distinct ``(k / m, d / m)`` pair and cached per ``dt``; a step
is then a handful of fused array operations over preallocated buffers (about 20 us for 3000
particles here).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from mjbem import checks

__all__ = ["SpringLayer", "propagator", "INTEGRATORS"]

#: Names accepted by :class:`SpringLayer` ``integrator``.
INTEGRATORS = ("exact", "rk2")

#: Below this ``|b^2 dt^2|`` the exact propagator uses its Taylor series in ``b^2 dt^2`` (the
#: truncation error, ``z^4 / 9!``, is then below 3e-22: far under double rounding).
_SERIES_LIMIT = 1.0e-4


def _exact_coefficients(omega2: np.ndarray, c: np.ndarray, dt: float) -> np.ndarray:
    """Closed-form ``expm(A dt)``, ``A = [[0, 1], [-omega2, -c]]``, vectorized.

    Parameters
    ----------
    omega2 : (q,) float
        ``k / m`` (1/s^2), > 0.
    c : (q,) float
        ``d / m`` (1/s), >= 0.
    dt : float
        Step (s), > 0.

    Returns
    -------
    phi : (q, 2, 2) float
    """
    omega2 = np.asarray(omega2, dtype=float)
    c = np.asarray(c, dtype=float)
    a = 0.5 * c
    b2 = a * a - omega2                      # an absolute error ~eps*omega2 here is harmless:
    z = b2 * dt * dt                         # C and S below are smooth in z.
    ec = np.empty_like(z)                    # exp(-a dt) C
    es = np.empty_like(z)                    # exp(-a dt) S

    small = np.abs(z) < _SERIES_LIMIT
    if small.any():
        zs = z[small]
        decay = np.exp(-a[small] * dt)
        ec[small] = decay * (1.0 + zs / 2.0 * (1.0 + zs / 12.0 * (1.0 + zs / 30.0)))
        es[small] = decay * dt * (1.0 + zs / 6.0 * (1.0 + zs / 20.0 * (1.0 + zs / 42.0)))

    under = (z < 0.0) & ~small
    if under.any():
        w = np.sqrt(-b2[under])
        decay = np.exp(-a[under] * dt)
        ec[under] = decay * np.cos(w * dt)
        es[under] = decay * np.sin(w * dt) / w

    over = (z > 0.0) & ~small
    if over.any():
        b = np.sqrt(b2[over])
        slow = omega2[over] / (a[over] + b)  # a - b without cancellation: the slow decay rate
        e_slow = np.exp(-slow * dt)
        e_gap = np.exp(-2.0 * b * dt)        # fast mode relative to the slow one
        ec[over] = 0.5 * e_slow * (1.0 + e_gap)
        es[over] = e_slow * (-np.expm1(-2.0 * b * dt)) / (2.0 * b)

    phi = np.empty(z.shape + (2, 2))
    phi[..., 0, 0] = ec + a * es
    phi[..., 0, 1] = es
    phi[..., 1, 0] = -omega2 * es
    phi[..., 1, 1] = ec - a * es
    return phi


def _rk2_coefficients(omega2: np.ndarray, c: np.ndarray, dt: float) -> np.ndarray:
    """``I + A dt + (A dt)^2 / 2`` for ``A = [[0, 1], [-omega2, -c]]``; shapes as above."""
    omega2 = np.asarray(omega2, dtype=float)
    c = np.asarray(c, dtype=float)
    h = dt
    phi = np.empty(omega2.shape + (2, 2))
    phi[..., 0, 0] = 1.0 - 0.5 * omega2 * h * h
    phi[..., 0, 1] = h - 0.5 * c * h * h
    phi[..., 1, 0] = -omega2 * h + 0.5 * c * omega2 * h * h
    phi[..., 1, 1] = 1.0 - c * h + 0.5 * (c * c - omega2) * h * h
    return phi


_COEFFICIENTS = {"exact": _exact_coefficients, "rk2": _rk2_coefficients}


def propagator(stiffness, damping, mass, dt: float, integrator: str = "exact") -> np.ndarray:
    """One-step map of ``[x - x_t, v]`` for the oscillator ``m x'' = -k (x - x_t) - d x'``.

    Parameters
    ----------
    stiffness : float or (q,) float
        ``k`` (N/m), > 0.
    damping : float or (q,) float
        ``d`` (N s/m), >= 0.
    mass : float or (q,) float
        ``m`` (kg), > 0.
    dt : float
        Step (s), > 0.
    integrator : {"exact", "rk2"}

    Returns
    -------
    phi : (2, 2) or (q, 2, 2) float
        ``[e, v](t + dt) = phi @ [e, v](t)``.
    """
    k, d, m = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (stiffness, damping, mass)))
    _check_parameters(k, d, m)
    dt = checks.positive("dt", dt, "s")
    return _coefficient_function(integrator)(k / m, d / m, dt)


def _coefficient_function(integrator: str):
    try:
        return _COEFFICIENTS[integrator]
    except (KeyError, TypeError):
        raise ValueError(
            f"integrator must be one of {INTEGRATORS}, got {integrator!r}"
        ) from None


def _check_parameters(k: np.ndarray, d: np.ndarray, m: np.ndarray) -> None:
    for name, arr, unit in (("stiffness", k, "N/m"), ("damping", d, "N s/m"), ("mass", m, "kg")):
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.flatnonzero(bad.ravel())[0])
            raise ValueError(f"{name} must be finite ({unit}); entry {i} is {arr.ravel()[i]}")
    for name, arr, strict in (("stiffness", k, True), ("damping", d, False), ("mass", m, True)):
        bad = (arr <= 0.0) if strict else (arr < 0.0)
        if bad.any():
            i = int(np.flatnonzero(bad.ravel())[0])
            op = "> 0" if strict else ">= 0"
            raise ValueError(f"{name} must be {op}; entry {i} is {arr.ravel()[i]}")


class SpringLayer:
    """Zero-length damped springs for ``p`` particles: ``m x'' = k (x_t - x) - d x' + f``.

    Parameters
    ----------
    stiffness : float or (p,) float
        Spring stiffness ``k`` per particle (N/m), > 0.
    damping : float or (p,) float
        Damping ``d`` per particle (N s/m), >= 0.
    mass : float or (p,) float
        Particle mass ``m`` (kg), > 0.
    integrator : {"exact", "rk2"}
        ``"exact"`` (default): the closed-form flow, stable for any ``dt``. ``"rk2"``: the
        paper's midpoint Runge-Kutta, stable only for small ``sqrt(k/m) dt`` (see module notes).

    Notes
    -----
    Only the rates ``k / m`` and ``d / m`` enter the motion; :meth:`from_rates` builds a layer
    from them directly (as :class:`mjbem.organ.organ.Organ` does with a :class:`mjbem.Material`).
    The layer holds no particle state: :meth:`step` maps a state to the next one.
    """

    def __init__(self, stiffness, damping, mass=1.0, integrator: str = "exact"):
        k, d, m = np.broadcast_arrays(
            *(np.asarray(a, dtype=float) for a in (stiffness, damping, mass))
        )
        if k.ndim > 1:
            raise ValueError(f"stiffness, damping and mass must be scalars or (p,), got {k.shape}")
        _check_parameters(k, d, m)
        self._setup(k / m, d / m, m, integrator)

    @classmethod
    def from_rates(cls, stiffness_rate, damping_rate, mass=1.0, integrator: str = "exact"):
        """Build a layer from the per-unit-mass rates.

        Parameters
        ----------
        stiffness_rate : float or (p,) float
            ``k / m`` (1/s^2), > 0: the square of the undamped angular frequency.
        damping_rate : float or (p,) float
            ``d / m`` (1/s), >= 0.
        mass : float or (p,) float
            ``m`` (kg), > 0; it only scales the response to an external force.
        integrator : {"exact", "rk2"}

        Returns
        -------
        layer : SpringLayer
        """
        w2, c, m = np.broadcast_arrays(
            *(np.asarray(a, dtype=float) for a in (stiffness_rate, damping_rate, mass))
        )
        if w2.ndim > 1:
            raise ValueError(f"rates and mass must be scalars or (p,), got shape {w2.shape}")
        _check_parameters(w2, c, m)
        layer = cls.__new__(cls)
        layer._setup(w2, c, m, integrator)
        return layer

    def _setup(self, omega2, c, mass, integrator):
        self._coefficients_of = _coefficient_function(integrator)
        self.integrator = integrator
        self._omega2 = omega2
        self._c = c
        self._mass = mass
        # Distinct (k/m, d/m) pairs: coefficients are computed once per pair and per dt.
        if omega2.ndim == 0:
            self._unique = (omega2[None], c[None])
            self._inverse = None
        else:
            pairs = np.column_stack([omega2, c])
            uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
            self._unique = (uniq[:, 0], uniq[:, 1])
            self._inverse = None if len(uniq) == 1 else inverse.reshape(-1)
        self._uniform = self._inverse is None
        # Per-particle factors as scalars when uniform, else (p, 3) (broadcasting a (p, 1)
        # column over (p, 3) is 2-3x slower in NumPy than a full (p, 3) operand).
        inv_k = 1.0 / (omega2 * mass)
        ratio = c / omega2
        self._inv_stiffness = self._spread(inv_k)
        self._c_over_w2 = self._spread(ratio)
        self._cached_dt = None
        self._phi = None
        self._buffers = {}

    def _spread(self, values: np.ndarray):
        values = np.asarray(values, dtype=float)
        if values.ndim == 0 or np.all(values == values.flat[0]):
            return float(values.flat[0])
        return np.ascontiguousarray(np.repeat(values[:, None], 3, axis=1))

    # -----------------------------------------------------------------------------------------
    # parameters
    # -----------------------------------------------------------------------------------------

    @property
    def stiffness_rate(self) -> np.ndarray:
        """``k / m`` (1/s^2): scalar or (p,)."""
        return self._omega2

    @property
    def damping_rate(self) -> np.ndarray:
        """``d / m`` (1/s): scalar or (p,)."""
        return self._c

    @property
    def mass(self) -> np.ndarray:
        """Particle masses ``m`` (kg): scalar or (p,)."""
        return self._mass

    @property
    def stiffness(self) -> np.ndarray:
        """``k`` (N/m): scalar or (p,)."""
        return self._omega2 * self._mass

    @property
    def damping(self) -> np.ndarray:
        """``d`` (N s/m): scalar or (p,)."""
        return self._c * self._mass

    @property
    def n_particles(self) -> int | None:
        """Number of particles the layer was built for; ``None`` if its parameters are scalars
        (then it steps any number of particles)."""
        return None if self._omega2.ndim == 0 else int(self._omega2.shape[0])

    def coefficients(self, dt: float) -> tuple:
        """The one-step map ``phi`` for this ``dt``, as ``(a11, a12, a21, a22)``.

        Each entry is a float when every particle shares the same rates, else a ``(p, 3)``
        array. ``x - x_t <- a11 (x - x_t) + a12 v`` and ``v <- a21 (x - x_t) + a22 v``.
        Cached: recomputed only when ``dt`` changes.
        """
        if dt == self._cached_dt:        # the hot path: same step as last time
            return self._phi
        dt = checks.positive("dt", dt, "s")
        if dt != self._cached_dt:
            phi = self._coefficients_of(self._unique[0], self._unique[1], dt)
            if self._uniform:
                self._phi = tuple(float(phi[0, i, j]) for i in (0, 1) for j in (0, 1))
            else:
                full = phi[self._inverse]           # (p, 2, 2)
                self._phi = tuple(
                    np.ascontiguousarray(np.repeat(full[:, i, j, None], 3, axis=1))
                    for i in (0, 1) for j in (0, 1)
                )
            self._cached_dt = dt
        return self._phi

    def spectral_radius(self, dt: float) -> float:
        """Largest ``|eigenvalue|`` of the one-step map over the particles: above 1 the error
        grows without bound (RK2 beyond its stability limit); the exact map gives
        ``exp(-slowest decay rate * dt) <= 1``."""
        phi = self._coefficients_of(self._unique[0], self._unique[1], checks.positive("dt", dt, "s"))
        return float(np.abs(np.linalg.eigvals(phi)).max())

    def energy(self, positions, velocities, targets) -> np.ndarray:
        """Per-particle energy ``1/2 m |v|^2 + 1/2 k |x - x_t|^2`` (J).

        Parameters
        ----------
        positions, velocities, targets : (p, 3) float
            m, m/s, m.

        Returns
        -------
        energy : (p,) float
        """
        e = np.asarray(positions, dtype=float) - np.asarray(targets, dtype=float)
        v = np.asarray(velocities, dtype=float)
        k = self._omega2 * self._mass
        return 0.5 * self._mass * np.einsum("ij,ij->i", v, v) + 0.5 * k * np.einsum("ij,ij->i", e, e)

    # -----------------------------------------------------------------------------------------
    # stepping
    # -----------------------------------------------------------------------------------------

    def _buffer(self, name: str, shape: tuple) -> np.ndarray:
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = np.empty(shape)
            self._buffers[name] = buf
        return buf

    @staticmethod
    def _check_state(name, arr, shape=None):
        if type(arr) is not np.ndarray or arr.dtype != np.float64:
            arr = np.asarray(arr, dtype=float)
        if shape is None:
            if arr.ndim == 2 and arr.shape[1] == 3:
                return arr
            expected = "(p, 3)"
        else:
            if arr.shape == shape:
                return arr
            expected = str(shape)
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")

    def step(
        self,
        positions,
        velocities,
        targets,
        dt: float,
        external_force=None,
        *,
        targets_end=None,
        out=None,
    ):
        """Advance every particle by one step.

        Parameters
        ----------
        positions : (p, 3) float
            Particle positions at the start of the step (m).
        velocities : (p, 3) float
            Particle velocities (m/s).
        targets : (p, 3) float
            Spring targets ``x_t`` (m), held constant over the step (or the value at the start
            of the step when ``targets_end`` is given).
        dt : float
            Step (s), > 0.
        external_force : (p, 3) float, optional
            Force applied to each particle (N), constant over the step. It is exact to treat it
            as a shift of the target by ``f / k``.
        targets_end : (p, 3) float, optional
            Targets at the end of the step: the target moves linearly from ``targets`` to
            ``targets_end`` over the step (velocity ``r``). Integrated exactly by moving to the
            frame ``z = x - x_t(t) + (d / k) r``, in which the motion is free; ``"rk2"`` applies
            its map in that frame too.
        out : tuple of two (p, 3) float arrays, optional
            Where to write the new positions and velocities; they may be ``positions`` and
            ``velocities`` themselves (in-place update, no allocation).

        Returns
        -------
        positions, velocities : (p, 3) float
            The state at the end of the step (``out`` if given).
        """
        x = self._check_state("positions", positions)
        shape = x.shape
        v = self._check_state("velocities", velocities, shape)
        t = self._check_state("targets", targets, shape)
        n = self.n_particles
        if n is not None and shape[0] != n:
            raise ValueError(f"this layer has {n} particles; got positions of shape {shape}")
        a11, a12, a21, a22 = self.coefficients(dt)

        if out is None:
            ox, ov = np.empty(shape), np.empty(shape)
        else:
            ox, ov = out
            if ox.shape != shape or ov.shape != shape or ox is ov:
                raise ValueError(f"out must be two distinct arrays of shape {shape}")
            if ox is t or ov is t or ox is v or ov is x:
                raise ValueError("out may alias (positions, velocities) in that order, not the targets")
        if external_force is None and targets_end is None and isinstance(a11, float):
            # the common step (constant targets, no external force, one set of rates): one
            # compiled pass, the same arithmetic as below in the same order
            _exact_kernel(x, v, t, a11, a12, a21, a22, ox, ov)
            return ox, ov
        e = self._buffer("e", shape)
        tmp = self._buffer("tmp", shape)

        # Equilibrium at the end of the step, before the transform: x_end = x_t(end) + f / k.
        t_end = t if targets_end is None else self._check_state("targets_end", targets_end, shape)
        np.subtract(x, t, out=e)
        if external_force is not None:
            f = self._check_state("external_force", external_force, shape)
            np.multiply(f, self._inv_stiffness, out=tmp)
            np.subtract(e, tmp, out=e)
        if targets_end is not None:
            rate = self._buffer("rate", shape)           # target velocity r (m/s)
            np.subtract(t_end, t, out=rate)
            np.multiply(rate, 1.0 / float(dt), out=rate)
            np.multiply(rate, self._c_over_w2, out=tmp)  # (d / k) r: steady lag behind x_t
            np.add(e, tmp, out=e)
            vrel = self._buffer("vrel", shape)
            np.subtract(v, rate, out=vrel)
        else:
            vrel = v

        # New positions first (reads e and vrel), then velocities (ov may alias v = vrel).
        np.multiply(vrel, a12, out=tmp)
        np.multiply(e, a11, out=ox)
        np.add(ox, tmp, out=ox)
        np.add(ox, t_end, out=ox)
        if external_force is not None:
            np.multiply(f, self._inv_stiffness, out=tmp)
            np.add(ox, tmp, out=ox)
        if targets_end is not None:
            np.multiply(rate, self._c_over_w2, out=tmp)
            np.subtract(ox, tmp, out=ox)
        np.multiply(e, a21, out=tmp)
        np.multiply(vrel, a22, out=ov)
        np.add(ov, tmp, out=ov)
        if targets_end is not None:
            np.add(ov, rate, out=ov)
        return ox, ov


@njit(cache=True)
def _exact_kernel(x, v, t, a11, a12, a21, a22, ox, ov):
    """Compiled ``x - x_t <- a11 (x - x_t) + a12 v``, ``v <- a21 (x - x_t) + a22 v`` (targets
    constant over the step), elementwise: ``ox``/``ov`` may be ``x``/``v`` themselves. The same
    arithmetic, in the same order, as the NumPy path of :meth:`SpringLayer.step`."""
    for i in range(x.shape[0]):
        for a in range(3):
            e = x[i, a] - t[i, a]
            w = v[i, a]
            ox[i, a] = (e * a11 + w * a12) + t[i, a]
            ov[i, a] = w * a22 + e * a21
