"""Control side: reference trajectories, the feedback-linearising tracking law, velocity
estimation and drive / anti-drive torque allocation. Never imports the emulator."""
