"""Gymnasium environments over the batched simulator, registered as ``cdpr_ti/CDPR-v0``.

    env = gymnasium.make("cdpr_ti/CDPR-v0", preset="paper")
    envs = gymnasium.make_vec("cdpr_ti/CDPR-v0", num_envs=4096, vectorization_mode="vector_entry_point")
"""

import gymnasium

ENV_ID = "cdpr_ti/CDPR-v0"


def register_envs() -> None:
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="cdpr_ti.envs.single:CDPREnv",
            vector_entry_point="cdpr_ti.envs.vector:CDPRVectorEnv",
            disable_env_checker=True,
        )


register_envs()

from cdpr_ti.envs.single import CDPREnv  # noqa: E402
from cdpr_ti.envs.vector import CDPRVectorEnv  # noqa: E402

__all__ = ["ENV_ID", "CDPREnv", "CDPRVectorEnv", "register_envs"]
