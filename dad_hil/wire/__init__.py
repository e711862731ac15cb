"""The wire: what a CAN frame of dad-hil carries and how much of the bus the schedule takes.

- :mod:`dad_hil.wire.protocol` -- build and parse the frames of controller and drives from the
  CAN database ``config/dad_hil.dbc`` (both sides of the bus use it).
- :mod:`dad_hil.wire.busload` -- the worst-case bus load of a schedule, from the same database.
"""
