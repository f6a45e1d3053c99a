"""The contracts every part shares: Zenoh keys and payloads, the scenario schema, frames, MAVLink framing."""
