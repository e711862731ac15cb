"""The transport: opening a python-can bus and moving frames over it.

- :mod:`dad_hil.transport.bus` -- choosing and opening the bus the config and ``--bus`` name.
- :mod:`dad_hil.transport.link` -- :class:`~dad_hil.transport.link.Link`, sending with bounded
  retries, receiving with a deadline and waiting to a deadline, for the controller, the
  emulator and replay alike.
"""
