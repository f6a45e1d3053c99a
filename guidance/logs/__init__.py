"""Run logs (MCAP): writing and reading them, recording a live run, replaying one, re-checking the law on one."""
