"""The simulated world: field, vehicle, steering plant, sensors, one clock."""
