"""Receiver-format readers: each turns one vendor format into the shared types, once."""
