"""Validation references: FEM solutions, manufactured (exact) solutions, and the fixtures and
cases the tests share with the benchmarks.

Used by the tests and the benchmarks only: nothing in the runtime (the BEM, the organs, the
plugin, the environments) imports this package, so loading and stepping a scene needs neither
scikit-fem nor tetgen.

- :mod:`~mjbem.reference.fem`: P2 tetrahedral FEM of a body clamped on a region (graded at
  the clamp edge, p-multigrid PCG), the clamped-body benchmark;
- :mod:`~mjbem.reference.organ_patch`: the organ-patch benchmark's FEM reference;
- :mod:`~mjbem.reference.taylor_hood`: Taylor-Hood P2-P1 mixed FEM (nu up to 0.5);
- :mod:`~mjbem.reference.manufactured`: Kelvin's point-force field as an exact solution;
- :mod:`~mjbem.reference.scenes`: small organs, instrument scenes (one MJCF builder) and the
  dense BEM + NNLS reference force;
- :mod:`~mjbem.reference.hardcases`: the plugin's hard cases (press, strike, grasp), each run
  and judged against that reference, and their matrix;
- :mod:`~mjbem.reference.flex`: MuJoCo's tetrahedral flex of the organ benchmark (the
  alternative method's model) and the same mesh as linear P1 FEM.
"""
