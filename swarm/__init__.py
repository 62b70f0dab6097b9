"""Keyspace, wire codec, Zenoh configuration and access control, launcher, recorder and the `swarm` CLI."""

__version__ = "0.1.0"
