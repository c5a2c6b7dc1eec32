"""Constants and tolerances shared across mjbem, in one place (as trimesh's ``constants.py``).

Module-specific tolerances (contact margins, active-set limits, remeshing targets) stay beside
the code they tune, named and documented there; what more than one part of the step uses is
here.
"""

#: A positive floor for divisions by a norm or a length that may vanish (a zero-length normal, a
#: degenerate triangle): far below any physical quantity in SI units, far above the denormals.
TINY = 1e-300

#: The paper's pressure-mask scale (neighbours / vertices, its range 0.01-0.05), for reproducing
#: its figures (the scene key ``mask_scale=``).
DEFAULT_MASK_SCALE = 0.02

#: Poisson ratio bounds of isotropic linear elasticity: ``-1 < nu <= 0.5`` (0.5: incompressible,
#: which the BEM handles exactly).
NU_MIN = -1.0
NU_MAX = 0.5
