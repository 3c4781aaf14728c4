"""The simulated vehicle: nonlinear plant, drive, sensors, faults, scenarios, and the
in-process ``"sim"`` HAL backend.  docs/simulator.md derives the model and lists every
parameter."""

__all__: list[str] = []  # the API is in the modules
