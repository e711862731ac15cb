"""What a run leaves behind: its metrics, its series files and its figures.

- :mod:`dad_hil.results.metrics` -- settling time, errors, copper and mesh figures, measured and true.
- :mod:`dad_hil.results.orderstats` -- exact percentiles of series too long for memory.
- :mod:`dad_hil.results.output` -- the output folder: series (NPZ/CSV), metrics JSON, figures.
- :mod:`dad_hil.results.plots` -- the figures.
"""
