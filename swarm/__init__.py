"""The `swarm` command line and the tools around the processes.

- ``swarm.fabric``: the wire (keyspace, codec, action set, access control, credentials, sessions, router);
- ``swarm.recording``: the recorder, MCAP files, inspection, rendering and republishing recordings;
- ``swarm.launcher`` and ``swarm.processes``: starting and supervising a run's processes;
- ``swarm.commands`` and ``swarm.cli``: the ``swarm`` command, the only part that imports every package.
"""

__version__ = "0.1.0"
