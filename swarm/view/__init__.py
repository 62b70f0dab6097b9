"""The live view: a run's traffic, or a recording, served to Foxglove over its WebSocket protocol with foxglove-sdk.

``channels`` turns what a ``SessionRecorder`` writes into foxglove-sdk channels (the recorder's own message building,
so the live view and the MCAP file show the same messages); ``live`` is the ``swarm view`` process on a running
session; ``served`` is ``swarm replay --view``, a recording with playback controls.

Nothing is imported here, so that the command line can name the defaults without loading numpy, Zenoh or
foxglove-sdk (a process that starts threads before it masks its stop signals loses them to those threads).
"""

DEFAULT_LISTEN = "127.0.0.1:8765"
"""Where the viewer serves Foxglove unless told otherwise."""
