"""Driving a real cable robot: hardware adapters, the control loop, its safety state machine and a digital twin.

Data flows one way: devices (winches, tension DAQ, pose source) -> the control loop (observation, agent,
compensator, safety) -> winch setpoints and the run's logs. See ``rig/PROTOCOL.md`` for the wire protocols.
"""
