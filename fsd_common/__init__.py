"""fsd shared library: wire messages, key expressions, session config, Zenoh sessions, protocols."""

__version__ = "0.1.0"
