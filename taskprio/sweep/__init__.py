"""Parameter sweeps of scenario files on Dask distributed (``taskprio sweep``).

:mod:`~taskprio.sweep.spec` reads what to sweep (``--set`` grids, ``[sweep]`` tables, random
draws), :mod:`~taskprio.sweep.run` runs one point on a worker, :mod:`~taskprio.sweep.engine`
submits them to a Dask cluster, :mod:`~taskprio.sweep.report` writes the tables and
``sweep.html``, and :mod:`~taskprio.sweep.command` is the command line.
"""
