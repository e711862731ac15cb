"""Offline simulation: the control law and the rig physics in one jitted loop, no bus.

- :mod:`dad_hil.sim.offline` -- one simulated run (``dad-hil simulate``, ``compare``, ``sweep``).
- :mod:`dad_hil.sim.scenarios` -- the regulation and tracking scenarios ``compare`` runs.
"""
