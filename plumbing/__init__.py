"""Toolkit-wide plumbing: errors, command-line launchers and option types, set-wise atomic
product writers, worker pools. Imports nothing from the GNSS packages."""
