"""dad-hil: hardware-in-the-loop controller over CAN for a Drive-Anti-Drive backlash rig.

The controller side: configuration, wire protocol, control law, torque allocation, the
offline simulator driver, the real-time loop, recording, replay and analysis. The plant
emulator lives apart in :mod:`firmware_model` and never imports the control law.
"""

__version__ = "0.1.0"
