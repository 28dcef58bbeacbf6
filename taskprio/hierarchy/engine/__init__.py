"""The compiled engine: the prioritized recursion of :mod:`taskprio.hierarchy.reference`.

It runs in numba, with its own SVD (:mod:`~taskprio.hierarchy.engine.svd`), the inverse
policies as kernel rows (:mod:`~taskprio.hierarchy.engine.policies`) and the recursion with
set-based rows (:mod:`~taskprio.hierarchy.engine.kernel`). :func:`taskprio.hierarchy.resolve`
is its entry.
"""
