"""Sessions on disk: the recorder, MCAP reading and writing, channel schemas, Foxglove messages, inspection,
rendering recordings to video and pictures, and publishing them again.

It reads the wire through ``swarm.fabric`` and draws cities with ``world``; nothing below ``swarm`` imports it.
"""
