"""Offline simulation: the control law and the rig physics in one jitted loop, no bus.

- :mod:`dad_hil.sim.offline` -- one simulated run: the time series.
- :mod:`dad_hil.sim.studies` -- the studies on it, with their metrics: one run, the allocations
  compared, a grid sweep (the library of ``dad-hil simulate``, ``compare``, ``sweep``).
- :mod:`dad_hil.sim.scenarios` -- the regulation and tracking scenarios ``compare`` runs.
"""
