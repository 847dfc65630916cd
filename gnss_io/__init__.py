"""gnss_io: receiver logs, the MCAP log format, orbits, corrections and single-point solutions."""

__version__ = "0.1.0"
