"""The command line: one CLI with a lazy registry of subcommands, the local supervisor ``up`` and the router."""
