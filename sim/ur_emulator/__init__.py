"""A loopback UR e-Series controller emulator that the unmodified ur_rtde 1.6.5 client drives."""
