"""Gymnasium environments of clothgrad's tasks (imports ``gymnasium``).

Importing this package registers:

- ``clothgrad/Basket-v0``: :class:`~clothgrad.envs.basket.BasketEnv`, the motion-control task
  of the paper (§4.3): drop the cloth into the basket with corner forces.

``gymnasium.make("clothgrad/Basket-v0", settings=TaskSettings(...), max_force=1.0)`` passes
its keywords to the environment.
"""

import gymnasium

from clothgrad.envs.basket import BasketEnv

BASKET_ENV_ID = "clothgrad/Basket-v0"
"""The registered id of :class:`BasketEnv`."""

if BASKET_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=BASKET_ENV_ID, entry_point="clothgrad.envs.basket:BasketEnv")

__all__ = ["BASKET_ENV_ID", "BasketEnv"]
