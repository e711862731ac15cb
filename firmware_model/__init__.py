"""The emulated side of the bus: drive firmware (CAN handling, enable/fault state machine,
current loop, watchdog) and the rig physics (two DC motors, gear meshes with backlash, pendulum).

It shares only the wire protocol and the config schema with :mod:`dad_hil`; it never imports
the control law, so the emulator cannot know what the controller will do.
"""
