"""The bridge: MAVLink vehicles (PX4, ArduPilot, the stand-in) to and from the swarm on Zenoh (docs/bridge.md)."""
