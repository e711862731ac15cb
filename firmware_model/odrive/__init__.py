"""Emulated ODrive axes (CAN Simple, firmware 0.5.x) and their rig: :mod:`.axis`, :mod:`.rig`, :mod:`.embedded`."""
