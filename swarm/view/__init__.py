"""The live view: a run's traffic, or a recording, served to Foxglove over its WebSocket protocol with foxglove-sdk.

``channels`` turns what a ``SessionRecorder`` writes into foxglove-sdk channels (the recorder's own message building,
so the live view and the MCAP file show the same messages); ``live`` is the ``swarm view`` process on a running
session; ``served`` is ``swarm replay --view``, a recording with playback controls.
"""
