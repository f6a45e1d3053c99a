"""The SITL stand-in: many kinematic multicopters as real MAVLink peers, and the world publisher (docs/sitl.md)."""
