"""The simulated world: nonlinear TWIP plant, terrain, sensors, bus nodes. Never imports firmware_py."""
