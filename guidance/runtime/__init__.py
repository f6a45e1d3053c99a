"""Process plumbing shared by every command: the Zenoh session layer, signals, free ports, child processes."""
