"""The real-time loop: one control cycle every period on an absolute schedule, over a transport.

- :mod:`dad_hil.loop.controller` -- the cycle (SYNC, feedback with a deadline, law, setpoints).
- :mod:`dad_hil.loop.drives` -- the drives' start-up and shutdown and the safety stops on their
  frames.
- :mod:`dad_hil.loop.timing` -- when a run's timing broke the control, the schedule report,
  deliberate stalls.
- :mod:`dad_hil.loop.ostune` -- the OS switches (SCHED_FIFO, CPU pinning, gc freeze) as a
  context manager.
- :mod:`dad_hil.loop.status` -- the live status line, an observer of the loop.
- :mod:`dad_hil.loop.recording` -- every frame of a run written by python-can's writers, off the
  control thread (the link's recorder).
- :mod:`dad_hil.loop.run` -- :func:`~dad_hil.loop.run.run_rig`, a whole run as a library call.
"""
