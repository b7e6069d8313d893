"""The adversary PettingZoo env of :mod:`tae_env.multi_agent` against a named ego policy.

>>> from agents.adversary_env import parallel_env
>>> env = parallel_env(ego="idm", k=3, config={"vehicles_count": 20})
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from agents.policies import make_policy
from tae_env.multi_agent import AdversaryParallelEnv


def parallel_env(
    ego: Any = "idm", k: int = 3, config: Mapping[str, Any] | None = None, render_mode: str | None = None, **kwargs
) -> AdversaryParallelEnv:
    """The adversary ``ParallelEnv`` with ``k`` agents against ``ego``: a policy name (``idm``, ``keep-lane``,
    ``behavior-aware``), the path of an SB3 ``.zip``, or a policy object or factory (see
    :class:`tae_env.multi_agent.AdversaryParallelEnv` for the other keyword arguments)."""
    policy = make_policy(ego) if isinstance(ego, str) else ego
    return AdversaryParallelEnv(ego=policy, k=k, config=config, render_mode=render_mode, **kwargs)
