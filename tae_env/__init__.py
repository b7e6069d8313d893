"""tae-stress: closed-loop stress testing with TAE-driven highway-env traffic.

Importing the package registers the Gymnasium ids ``TAE-Stress-v1`` (highway) and ``TAE-Stress-Merge-v1``
(highway-env's merge road), and their frozen predecessors ``TAE-Stress-v0`` and ``TAE-Stress-Merge-v0``::

    import gymnasium as gym
    import tae_env

    env = gym.make("TAE-Stress-v1", config={"behavior": {"program": "sweep", "offset": 1.5}})

``tae_env.parallel_env(ego=policy, k=3)`` is a PettingZoo ``ParallelEnv`` whose agents steer the behavior latents of
the TAE vehicles nearest the ego, an ego policy object (``reset(env)``, ``act(obs, env)``) or a factory of one (see
:mod:`tae_env.multi_agent`; imported on first use). ``agents.adversary_env.parallel_env(ego="idm", k=3)`` builds it
with a named ego (``idm``, ``keep-lane``, ``behavior-aware`` or an SB3 ``.zip``).

The command line lives in :mod:`tae_env.cli` (``tae-stress --help``).
"""

from gymnasium.envs.registration import register, registry

from generators import __version__

__all__ = ["DEFAULT_ENV_ID", "DEFAULT_MERGE_ENV_ID", "ENV_IDS", "__version__", "parallel_env"]

#: Registered env ids and their entry points.
ENV_IDS = {
    "TAE-Stress-v1": "tae_env.env:TAEStressEnvV1",
    "TAE-Stress-Merge-v1": "tae_env.env:TAEStressMergeEnvV1",
    "TAE-Stress-v0": "tae_env.env:TAEStressEnv",
    "TAE-Stress-Merge-v0": "tae_env.env:TAEStressMergeEnv",
}
#: The highway and merge ids every command and benchmark uses by default.
DEFAULT_ENV_ID, DEFAULT_MERGE_ENV_ID = "TAE-Stress-v1", "TAE-Stress-Merge-v1"

for _id, _entry in ENV_IDS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry)


def parallel_env(*args, **kwargs):
    """The adversary PettingZoo ``ParallelEnv`` (:func:`tae_env.multi_agent.parallel_env`)."""
    from tae_env.multi_agent import parallel_env as make

    return make(*args, **kwargs)
