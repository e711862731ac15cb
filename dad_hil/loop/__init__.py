"""The real-time loop: one control cycle every period on an absolute schedule, over a transport.

- :mod:`dad_hil.loop.controller` -- the cycle (SYNC, feedback with a deadline, law, setpoints)
  and its safety stops.
- :mod:`dad_hil.loop.recording` -- every frame of a run written by python-can's writers, off the
  control thread.
"""
