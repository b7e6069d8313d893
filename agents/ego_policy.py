"""The ego-policy interface and the meta actions, shared by every ego policy of :mod:`agents`.

An :class:`EgoPolicy` is told when an episode starts (``reset(env)``, after ``env.reset``) and maps each observation to
an action (``act(obs, env)``); :func:`replace_ego` swaps the ego vehicle for one that drives itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: DiscreteMetaAction indices of highway-env.
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = 0, 1, 2, 3, 4
META_ACTIONS = (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER)


class EgoPolicy:
    """An ego driver: ``reset(env)`` after every ``env.reset``, then ``act(obs, env)`` each step."""

    name = "policy"

    def reset(self, env) -> None:
        """Prepare for a new episode of ``env`` (already reset)."""

    def act(self, obs: np.ndarray, env) -> Any:
        """The action for this step."""
        raise NotImplementedError


def unwrapped(env):
    """The innermost env under Gymnasium wrappers (``env`` itself when unwrapped)."""
    return getattr(env, "unwrapped", env)


def replace_ego(base, vehicle) -> None:
    """Put ``vehicle`` in the place of ``base``'s ego (road, controlled vehicles, action and observation types)."""
    ego = base.vehicle
    road = base.road
    road.vehicles[road.vehicles.index(ego)] = vehicle
    base.controlled_vehicles[base.controlled_vehicles.index(ego)] = vehicle
    for owner in (getattr(base, "action_type", None), getattr(base, "observation_type", None)):
        for attr in ("controlled_vehicle", "observer_vehicle"):
            if owner is not None and getattr(owner, attr, None) is ego:
                setattr(owner, attr, vehicle)
