"""Shared pure science core (wave transform, channel, plants, metrics), wire format, logs and CLI."""
