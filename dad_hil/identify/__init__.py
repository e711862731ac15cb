"""``dad-hil identify``: commissioning experiments over the bus and the rig parameters they give.

:mod:`~dad_hil.identify.experiments` plans each experiment and runs it as the loop's setpoint
source, :mod:`~dad_hil.identify.estimators` fits backlash, friction, gravity and inertia from the
encoder and current feedback alone, :mod:`~dad_hil.identify.session` runs the chosen tests in order
and :mod:`~dad_hil.identify.report` writes the data, the figures and the config.
"""
