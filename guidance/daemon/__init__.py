"""The guidance service: Zenoh inputs in, the law at a fixed rate, setpoints out (docs/daemon.md)."""
