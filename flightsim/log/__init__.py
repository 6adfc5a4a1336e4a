"""The MCAP flight log: the writer of the log contract (docs/log-format.md)."""
