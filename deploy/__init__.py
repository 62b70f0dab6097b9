"""Flying the swarm on PX4: the MAVLink gateway of one UAV and a PX4 emulator; imports no pybullet.

- ``deploy.gateway``: ``Gateway`` / ``GatewayConfig``, discrete actions to offboard position setpoints.
- ``deploy.gateway_zenoh``: the gateway's Zenoh side (``uav/<i>/action`` in, ``uav/<i>/telemetry`` out).
- ``deploy.px4_emulator``: ``Px4Emulator`` / ``EmulatorConfig``, a MAVLink vehicle that behaves as PX4 does.
- ``deploy.px4``: PX4's MAVLink conventions (custom modes, type masks) shared by both.
"""
