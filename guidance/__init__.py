"""swarm-guidance: the Yan-Guan-Tan (2010) guidance law, the daemon around it, and its tools (docs/architecture.md)."""
