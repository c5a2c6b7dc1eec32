"""The boundary element core: Kelvin kernels, quadrature, the operator and its compliance.

- :mod:`~mjbem.bem.kelvin`: Kelvin's fundamental solutions (``u*``, ``p*``);
- :mod:`~mjbem.bem.quadrature`, :mod:`~mjbem.bem.integrals`: triangle rules and the compiled
  far-field, near-field and singular integrals;
- :mod:`~mjbem.bem.operator`: assembly of ``H`` and ``G``, the mixed solve
  (:func:`solve_mixed`) and the compliance operator (:class:`Compliance`);
- :mod:`~mjbem.bem.mask`: the paper's pressure mask (an explicit choice, for its figures);
- :mod:`~mjbem.bem.cache`: the on-disk cache of operators.
"""

from mjbem.bem.operator import METHOD_VERSION, Compliance, assemble, solve_mixed

__all__ = ["solve_mixed", "Compliance", "assemble", "METHOD_VERSION"]
