"""The DDPG agent (training side) and the loaded driver (``Agent``) that controllers use."""

from cdpr_ti.agent.policy import Agent

__all__ = ["Agent"]
