"""mdn_priors: the mdn-priors environments as Gymnasium environments and its mixture density
network action prior as numpy calls, from the Rust library (docs/python.md).

Importing registers ``mdn_priors/Cross-v0`` and ``mdn_priors/Pothole-v0`` with Gymnasium.
"""

import gymnasium

from ._native import Domain
from .client import PriorClient
from .envs import NavEnv, VectorEnv, make_env
from .prior import Prior, train_prior

__all__ = ["Domain", "NavEnv", "VectorEnv", "make_env", "Prior", "PriorClient", "train_prior"]


def register_envs():
    for name, domain in (("Cross-v0", "cross"), ("Pothole-v0", "pothole")):
        env_id = f"mdn_priors/{name}"
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="mdn_priors.envs:NavEnv",
                kwargs={"domain": domain},
                vector_entry_point="mdn_priors.envs:VectorEnv",
            )


register_envs()
