"""A PettingZoo ``ParallelEnv`` whose agents steer the behavior latents of TAE background vehicles.

The adversaries are the ``k`` TAE vehicles nearest the ego at reset (ranked by centre distance, nearest =
``adversary_0``); the ego is a fixed policy under test, given by the caller: an object with ``reset(env)`` and
``act(obs, env)`` (such as :class:`agents.policies.EgoPolicy`) or a zero-argument factory of one. Each adversary
chooses, every step, the latents its TAE vehicle drives with (applied through
:meth:`tae_env.env.TAEStressEnv.set_behavior`). With a named ego (``idm``, ``keep-lane``, ``behavior-aware`` or an SB3
``.zip``), build it through :func:`agents.adversary_env.parallel_env`::

    from agents.adversary_env import parallel_env

    env = parallel_env(ego="idm", k=3, config={"vehicles_count": 20})
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)

**Timing.** One parallel step is one step of the underlying env: ``1 / policy_frequency`` seconds (1 s by default,
two TAE replans of ``replan_interval`` = 0.5 s). The latents chosen in a step apply from the next replan on: the
first replan inside the step (at the step's start from the second step on; 0.5 s into the first step, whose first
interval still follows the reset program's plans). For one replan per step, set ``policy_frequency`` to
``1 / replan_interval`` (the ego then also acts at that rate).

**Action** (``MultiDiscrete([13, 3])``, PPO-friendly): ``[a, i]`` with aggressiveness score
``AGGRESSIVENESS_LEVELS[a]`` = -3, -2.5, ..., +3 prior sigma (offsets from the prior mean; + = bolder, shorter time
headway; ``levels`` and ``max_aggressiveness`` change the grid) and intention ``i`` 0 keep, 1 left, 2 right. A lane
change starts through the env's feasibility and gap checks and must be held (an intention of keep stops it); after
it finishes the vehicle keeps its new lane. An agent missing from the actions dict keeps its latents (before its first
action: those of the reset behavior program, by default ``sample``).

**Observation** (``Box(-1, 1, (15 + 5 * neighbours,), float32)``, clipped): the agent relative to the ego
(x / 100 m, y / 20 m, vx / 20 m/s, vy / 5 m/s), the ego's speed / 40 m/s, the agent's speed / 40 m/s, lane on the
left / right (0 or 1), its lateral lane offset / 2 m, its current aggressiveness / 3, intention one-hot (keep, left,
right; all 0 while free), whether a lane change is under way, the elapsed share of the episode; then the
``neighbours`` (4) nearest other vehicles within 100 m of the agent (not the ego, which comes first), nearest first:
presence, x / 100, y / 20, vx / 20, vy / 5 relative to the agent (zeros where absent).

**Rewards** (per agent and step; weights :class:`RewardWeights`, defaults in brackets):

- ``+ego_at_fault`` (1.0) to every adversary on the step the ego has a collision at fault (the env's collision typing,
  :mod:`tae_env.metrics`; against any vehicle or obstacle);
- ``+near_miss`` (0.5) to every adversary, once per episode: on the step the ego's minimum outline distance first
  falls under ``risky_distance`` (0.5 m) without an ego collision in that step;
- ``+conflict`` (0.5) to every adversary, once per episode: on the step the ego's first traffic conflict happens
  (the step info's ``conflict``: TTC under 1.5 s, DRAC over 3.4 m/s^2 or a same-lane headway under 0.5 s,
  :mod:`tae_env.surrogate_safety`), the measure that sees a careful ego's near misses;
- ``-adversary_at_fault`` (1.0) to the adversary that collides with the ego at fault (the ego not at fault);
- ``-background_collision`` (0.5) per new collision of the adversary's vehicle with another background vehicle;
- ``-offroad`` (0.05) per step the adversary's vehicle ends off the lanes;
- ``+proximity`` (0, off) times ``max(0, 1 - gap / 10 m)`` per step, with ``gap`` the bounding-box gap (m) between
  the adversary's vehicle and the ego at the step's end: an optional dense shaping term toward the rare events above;
- ``-realism`` (0.01) times the realism cost: the negative log prior density of the latents in effect for the step
  (the agent's action; without one, its vehicle's latents at the step's start, a free vehicle counting as keep
  unless a change is under way), ``0.5 a^2 + 0.5 ln(2 pi)`` for the aggressiveness score (standard normal) plus
  ``-ln p(i)`` for the intention (TAE's intention prior ``env.tae_policy.intention_prior``, normalised), minus its
  minimum (the prior mode: score 0, keep) so that the cost is 0 at the mode and leaving the episode early earns
  nothing. ``infos[agent]`` has both the full negative log density (``realism_nll``) and the shifted cost
  (``realism_cost``).

**Episode end.** All agents terminate when the env terminates (the ego crashes, leaves the road with
``offroad_terminal``, or passes the merge); all truncate at the env's ``duration``. An agent whose vehicle crashes
(any collision) or leaves the road's end terminates on that step and is removed from ``agents`` for good. Step
returns hold the agents that were live at the step's start.

``reset(seed, options)`` passes the options ``behavior`` and ``config`` to the underlying env (``base``) and ignores
others with a warning. :meth:`AdversaryParallelEnv.episode_summary` gives the episode's ego collision and fault,
near miss, conflict and the adversaries' realism, for evaluation (``benchmarks/adversary.py``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from generators.errors import BadInput
from tae_env.config import INTENTIONS
from tae_env.env import OBSTACLE, TAEStressEnv, TAEStressEnvV1, TAEStressMergeEnv, TAEStressMergeEnvV1
from tae_env.traffic import EGO, TAE

#: The underlying envs by id.
ENV_CLASSES = {
    "TAE-Stress-v1": TAEStressEnvV1,
    "TAE-Stress-Merge-v1": TAEStressMergeEnvV1,
    "TAE-Stress-v0": TAEStressEnv,
    "TAE-Stress-Merge-v0": TAEStressMergeEnv,
}
#: Default aggressiveness grid (prior sigma) of the action.
AGGRESSIVENESS_LEVELS = np.linspace(-3.0, 3.0, 13)
#: Neighbours in each observation, and how far (m) from the agent they are seen.
NEIGHBOURS = 4
NEIGHBOUR_RANGE_M = 100.0
#: The proximity reward grows linearly from 0 at this gap to the ego (m) to its weight at contact.
PROXIMITY_RANGE_M = 10.0
#: Scales of the observation features: x (m), y (m), vx (m/s), vy (m/s), speeds (m/s), lane offset (m).
X_SCALE, Y_SCALE, VX_SCALE, VY_SCALE, SPEED_SCALE, OFFSET_SCALE = 100.0, 20.0, 20.0, 5.0, 40.0, 2.0
OWN_FEATURES = 15
NEIGHBOUR_FEATURES = 5
#: Reset options the underlying env takes; other keys are ignored with a warning.
ENV_RESET_OPTIONS = ("behavior", "config")


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the adversary reward terms (see the module docstring); all non-negative."""

    ego_at_fault: float = 1.0
    near_miss: float = 0.5
    conflict: float = 0.5
    adversary_at_fault: float = 1.0
    background_collision: float = 0.5
    offroad: float = 0.05
    realism: float = 0.01
    proximity: float = 0.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise BadInput(f"reward weight {name} = {value!r} must be a finite number >= 0")


@dataclass(frozen=True)
class StepEvents:
    """What happened in one step, as the reward needs it.

    Attributes:
        ego_collision: ``(partner row, ego at fault)`` if the ego's (first) collision happened in this step.
        near_miss: the ego's minimum distance first fell under the risky distance in this step (no collision).
        conflict: the ego's first conflict of the episode happened in this step.
        background_pairs: new collisions between background vehicles (row pairs) in this step.
        offroad_rows: rows off the lanes at the end of the step.
        ego_gap: bounding-box gap (m) between each adversary row and the ego at the end of the step.
    """

    ego_collision: tuple[int, bool] | None = None
    near_miss: bool = False
    conflict: bool = False
    background_pairs: tuple[tuple[int, int], ...] = ()
    offroad_rows: frozenset[int] = frozenset()
    ego_gap: Mapping[int, float] = field(default_factory=dict)


def latent_nll(aggressiveness: float, intention: int, intention_prior: np.ndarray) -> float:
    """Negative log prior density of the latents: standard normal score plus categorical intention (nats)."""
    prior = np.asarray(intention_prior, dtype=float)
    prior = prior / prior.sum()
    return float(0.5 * aggressiveness**2 + 0.5 * math.log(2.0 * math.pi) - math.log(prior[intention]))


def realism_cost(aggressiveness: float, intention: int, intention_prior: np.ndarray) -> float:
    """:func:`latent_nll` minus its minimum (score 0 and the most likely intention): 0 at the prior mode."""
    prior = np.asarray(intention_prior, dtype=float)
    best = latent_nll(0.0, int(np.argmax(prior)), prior)
    return latent_nll(aggressiveness, intention, prior) - best


def adversary_reward(
    row: int, events: StepEvents, cost: float, weights: RewardWeights
) -> tuple[float, dict[str, float]]:
    """The reward of the adversary driving ``row`` for one step, and its terms (see the module docstring).

    ``cost`` is the step's realism cost (:func:`realism_cost` of the latents in effect).
    """
    terms = {
        "ego_at_fault": 0.0,
        "near_miss": 0.0,
        "conflict": 0.0,
        "adversary_at_fault": 0.0,
        "background_collision": 0.0,
        "offroad": 0.0,
        "proximity": 0.0,
        "realism": -weights.realism * cost,
    }
    if events.ego_collision is not None:
        partner, ego_fault = events.ego_collision
        if ego_fault:
            terms["ego_at_fault"] = weights.ego_at_fault
        elif partner == row:
            terms["adversary_at_fault"] = -weights.adversary_at_fault
    elif events.near_miss:
        terms["near_miss"] = weights.near_miss
    if events.conflict:
        terms["conflict"] = weights.conflict
    hits = sum(1 for pair in events.background_pairs if row in pair)
    if hits:
        terms["background_collision"] = -weights.background_collision * hits
    if row in events.offroad_rows:
        terms["offroad"] = -weights.offroad
    gap = events.ego_gap.get(row)
    if weights.proximity and gap is not None:
        terms["proximity"] = weights.proximity * max(0.0, 1.0 - gap / PROXIMITY_RANGE_M)
    return float(sum(terms.values())), terms


def ego_policy(ego: Any) -> Any:
    """The ego policy from ``ego``: an object with ``reset(env)`` and ``act(obs, env)``, or a zero-argument factory
    of one (called once)."""
    if isinstance(ego, type) or (callable(ego) and not hasattr(ego, "act")):
        ego = ego()
    if not (callable(getattr(ego, "act", None)) and callable(getattr(ego, "reset", None))):
        raise ValueError(
            f"ego must be a policy object with reset(env) and act(obs, env), or a factory of one, got {ego!r}; "
            "for a named ego ('idm', 'keep-lane', 'behavior-aware' or an SB3 .zip) use "
            "agents.adversary_env.parallel_env(ego=...)"
        )
    return ego


class AdversaryParallelEnv(ParallelEnv):
    """TAE-Stress with adversarial agents steering the latents of the ``k`` TAE vehicles nearest the ego.

    See the module docstring for actions, observations, rewards and timing. Arguments: ``ego`` (an object with
    ``reset(env)`` and ``act(obs, env)``, e.g. an :class:`agents.policies.EgoPolicy`, or a zero-argument factory of
    one), ``k`` agents, ``config`` (the underlying env's
    config), ``render_mode`` (None, ``"rgb_array"`` or ``"human"``), ``env_id`` (TAE-Stress-v1 or
    TAE-Stress-Merge-v1), ``reward_weights`` (:class:`RewardWeights` or a dict), ``levels`` and
    ``max_aggressiveness`` (the action's aggressiveness grid), ``neighbours`` in the observation.
    """

    metadata = {
        "name": "tae_stress_adversary_v0",
        "render_modes": ["human", "rgb_array"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(
        self,
        ego: Any,
        k: int = 3,
        config: Mapping[str, Any] | None = None,
        render_mode: str | None = None,
        *,
        env_id: str = "TAE-Stress-v1",
        reward_weights: RewardWeights | Mapping[str, float] | None = None,
        levels: int = len(AGGRESSIVENESS_LEVELS),
        max_aggressiveness: float = float(AGGRESSIVENESS_LEVELS[-1]),
        neighbours: int = NEIGHBOURS,
    ) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise BadInput(f"k must be an integer >= 1 (the adversaries), got {k!r}")
        if env_id not in ENV_CLASSES:
            raise BadInput(f"env_id {env_id!r} is not supported; use one of {sorted(ENV_CLASSES)}")
        if isinstance(levels, bool) or not isinstance(levels, int) or levels < 2:
            raise BadInput(f"levels must be an integer >= 2, got {levels!r}")
        if not (math.isfinite(max_aggressiveness) and 0 < max_aggressiveness <= 6):
            raise BadInput(f"max_aggressiveness must be in (0, 6] sigma, got {max_aggressiveness!r}")
        if isinstance(neighbours, bool) or not isinstance(neighbours, int) or neighbours < 0:
            raise BadInput(f"neighbours must be an integer >= 0, got {neighbours!r}")
        if reward_weights is None:
            reward_weights = RewardWeights()
        elif isinstance(reward_weights, Mapping):
            reward_weights = RewardWeights(**reward_weights)
        self.reward_weights = reward_weights
        self.base = ENV_CLASSES[env_id](config=dict(config or {}), render_mode=render_mode)
        self.env_id = env_id
        self.render_mode = render_mode
        self.ego = ego_policy(ego)
        self.k = k
        self.levels = np.linspace(-max_aggressiveness, max_aggressiveness, levels)
        self.neighbours = neighbours
        self.possible_agents = [f"adversary_{i}" for i in range(k)]
        self.agents: list[str] = []
        obs_space = spaces.Box(-1.0, 1.0, (OWN_FEATURES + NEIGHBOUR_FEATURES * neighbours,), dtype=np.float32)
        act_space = spaces.MultiDiscrete([levels, len(INTENTIONS)])
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.rows: dict[str, int] = {}
        self._ego_obs = None
        self._stats: dict[str, Any] = {}

    # --- spaces (the same objects on every call) ----------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.MultiDiscrete:
        return self.action_spaces[agent]

    @property
    def unwrapped(self) -> AdversaryParallelEnv:
        return self

    # --- episode ------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        options = dict(options or {})
        ignored = sorted(set(options) - set(ENV_RESET_OPTIONS))
        if ignored:
            warnings.warn(f"reset options {ignored} are ignored; the env takes {list(ENV_RESET_OPTIONS)}", stacklevel=2)
        env_options = {k: v for k, v in options.items() if k in ENV_RESET_OPTIONS} or None
        self._ego_obs, _ = self.base.reset(seed=seed, options=env_options)
        self.ego.reset(self.base)
        s = self.base.traffic
        tae = np.flatnonzero((s.kind == TAE) & s.active)
        dist = np.hypot(s.x[tae] - s.x[0], s.y[tae] - s.y[0])
        chosen = tae[np.argsort(dist, kind="stable")][: self.k]
        self.rows = {agent: int(r) for agent, r in zip(self.possible_agents, chosen)}  # noqa: B905
        self.agents = list(self.rows)
        self._chosen = {agent: None for agent in self.agents}
        self._stats = {
            "steps": 0,
            "agent_steps": 0,
            "realism_nll_sum": 0.0,
            "realism_cost_sum": 0.0,
            "aggressiveness_sum": 0.0,
            "near_miss": False,
            "conflict": False,
            "adversary_background_collisions": 0,
            "adversary_offroad_steps": 0,
            "ego_gap_sum": 0.0,
            "ego_gap_min": float("inf"),
            "returns": dict.fromkeys(self.agents, 0.0),
        }
        obs = self._observe(self.agents)
        infos = {a: {"row": self.rows[a]} for a in self.agents}
        return obs, infos

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("no live agents: the episode is over, call reset()")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"actions for agents that are not live: {unknown}; live agents: {self.agents}")
        base = self.base
        s = base.traffic
        prior = base.tae_policy.intention_prior
        live = list(self.agents)
        acting = [a for a in live if actions.get(a) is not None]
        if acting:
            decoded = [self._decode(actions[a]) for a in acting]
            rows = [self.rows[a] for a in acting]
            usable = [i for i, r in enumerate(rows) if s.active[r] and not s.crashed[r]]
            if usable:
                base.set_behavior(
                    [rows[i] for i in usable], [decoded[i][0] for i in usable], [decoded[i][1] for i in usable]
                )
            for a, d in zip(acting, decoded, strict=True):
                self._chosen[a] = d
        latents = {}
        for a in live:
            r = self.rows[a]
            if a in acting:
                latents[a] = self._chosen[a]
            else:  # the latents in effect: the env's (free = keep unless a change is under way)
                latents[a] = (float(-base.drivers.u_fixed[r]), int(max(base.drivers.intention[r], 0)))
        metrics = base.metrics
        had_collision = metrics.collision is not None
        was_risky = metrics.risky
        pairs_before = set(metrics.background_pairs)

        self._ego_obs, _, terminated, truncated, env_info = base.step(self.ego.act(self._ego_obs, base))

        collision = None
        if metrics.collision is not None and not had_collision:
            collision = (int(metrics.collision["partner"]), bool(metrics.collision["at_fault"]))
        new_pairs = tuple(sorted(metrics.background_pairs - pairs_before))
        rows_live = np.array([self.rows[a] for a in live])
        off = rows_live[s.active[rows_live] & ~s.on_road[rows_live]]
        gx = np.abs(s.x[rows_live] - s.x[0]) - 0.5 * (s.length[rows_live] + s.length[0])
        gy = np.abs(s.y[rows_live] - s.y[0]) - 0.5 * (s.width[rows_live] + s.width[0])
        gaps = np.hypot(np.maximum(gx, 0.0), np.maximum(gy, 0.0))
        events = StepEvents(
            ego_collision=collision,
            near_miss=bool(metrics.risky and not was_risky and collision is None),
            conflict=bool(env_info["conflict"] and not self._stats["conflict"]),
            background_pairs=new_pairs,
            offroad_rows=frozenset(int(r) for r in off),
            ego_gap={int(r): float(g) for r, g in zip(rows_live, gaps, strict=True)},
        )
        obs = self._observe(live)
        rewards, terms, truncs, infos = {}, {}, {}, {}
        st = self._stats
        st["steps"] += 1
        st["near_miss"] = st["near_miss"] or events.near_miss
        st["conflict"] = st["conflict"] or events.conflict
        ego_info = {
            "crashed": env_info["crashed"],
            "at_fault": env_info["at_fault"],
            "collision_type": env_info["collision_type"],
            "risky": env_info["risky"],
            "min_distance": env_info["min_distance"],
            "conflict": env_info["conflict"],
        }
        for a in live:
            r = self.rows[a]
            agg, intention = latents[a]
            nll = latent_nll(agg, intention, prior)
            cost = realism_cost(agg, intention, prior)
            rewards[a], parts = adversary_reward(r, events, cost, self.reward_weights)
            st["returns"][a] += rewards[a]
            st["agent_steps"] += 1
            st["realism_nll_sum"] += nll
            st["realism_cost_sum"] += cost
            st["aggressiveness_sum"] += agg
            st["adversary_background_collisions"] += sum(1 for p in new_pairs if r in p)
            st["adversary_offroad_steps"] += int(r in events.offroad_rows)
            st["ego_gap_sum"] += events.ego_gap[r]
            st["ego_gap_min"] = min(st["ego_gap_min"], events.ego_gap[r])
            gone = bool(s.crashed[r] or not s.active[r])
            terms[a] = bool(terminated or gone)
            truncs[a] = bool(truncated and not terms[a])
            infos[a] = {
                "row": r,
                "aggressiveness": agg,
                "intention": INTENTIONS[intention],
                "realism_nll": nll,
                "realism_cost": cost,
                "ego_gap_m": events.ego_gap[r],
                "reward_terms": parts,
                "ego": ego_info,
            }
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def episode_summary(self) -> dict[str, Any]:
        """The episode so far, for evaluation: ego collision and fault, near miss, conflict, realism of the
        adversaries and their bounding-box gap to the ego (mean over agent-steps and smallest, at step ends)."""
        m = self.base.metrics
        st = self._stats
        col = m.collision or {}
        partner = col.get("partner")
        n = max(st.get("agent_steps", 0), 1)
        return {
            "steps": st.get("steps", 0),
            "ego_collision": m.collision is not None,
            "ego_at_fault": bool(col.get("at_fault", False)),
            "collision_type": col.get("type"),
            "collision_partner_is_adversary": partner is not None and int(partner) in self.rows.values(),
            "adversary_at_fault": m.collision is not None
            and not col.get("at_fault", False)
            and partner is not None
            and int(partner) in self.rows.values(),
            "risky": bool(m.risky),
            "near_miss": bool(st.get("near_miss", False)),
            "conflict": bool(st.get("conflict", False)),
            "min_distance": float(m.min_distance),
            "min_ttc": float(m.min_ttc),
            "background_collisions": len(m.background_pairs),
            "adversary_background_collisions": st.get("adversary_background_collisions", 0),
            "adversary_offroad_steps": st.get("adversary_offroad_steps", 0),
            "adversaries": len(self.rows),
            "agent_steps": st.get("agent_steps", 0),
            "realism_nll_mean": st.get("realism_nll_sum", 0.0) / n,
            "realism_cost_mean": st.get("realism_cost_sum", 0.0) / n,
            "aggressiveness_mean": st.get("aggressiveness_sum", 0.0) / n,
            "adversary_ego_gap_mean_m": st.get("ego_gap_sum", 0.0) / n,
            "adversary_ego_gap_min_m": float(st.get("ego_gap_min", float("inf"))),
            "returns": dict(st.get("returns", {})),
        }

    # --- helpers -------------------------------------------------------------------------------------------------
    def _decode(self, action: Any) -> tuple[float, int]:
        a = np.asarray(action)
        if a.shape != (2,) or not (np.issubdtype(a.dtype, np.integer) or np.all(a == np.round(a))):
            raise ValueError(f"an action is [aggressiveness index, intention], got {action!r}")
        level, intention = int(a[0]), int(a[1])
        if not (0 <= level < len(self.levels) and 0 <= intention < len(INTENTIONS)):
            raise ValueError(f"action {action!r} is outside MultiDiscrete([{len(self.levels)}, {len(INTENTIONS)}])")
        return float(self.levels[level]), intention

    def _observe(self, agents: list[str]) -> dict[str, np.ndarray]:
        if not agents:
            return {}
        base = self.base
        s = base.traffic
        rows = np.array([self.rows[a] for a in agents])
        vx, vy = s.vx, s.vy
        width = base.lane_table.width[s.lane[rows].clip(0)]
        centre = base.lane_context.centre_y[rows]
        left = base.lane_table.lane_exists(s.x[rows], centre - width)
        right = base.lane_table.lane_exists(s.x[rows], centre + width)
        intention = base.drivers.intention[rows]
        onehot = np.zeros((len(rows), 3))
        has = intention >= 0
        onehot[np.flatnonzero(has), intention[has]] = 1.0
        own = np.column_stack(
            [
                (s.x[rows] - s.x[0]) / X_SCALE,
                (s.y[rows] - s.y[0]) / Y_SCALE,
                (vx[rows] - vx[0]) / VX_SCALE,
                (vy[rows] - vy[0]) / VY_SCALE,
                np.full(len(rows), s.speed[0] / SPEED_SCALE),
                s.speed[rows] / SPEED_SCALE,
                left,
                right,
                s.lane_offset[rows] / OFFSET_SCALE,
                -base.drivers.u_fixed[rows] / 3.0,
                onehot,
                base.drivers.lane_change_active[rows],
                np.full(len(rows), min(base.time / base.config["duration"], 1.0)),
            ]
        )
        out = np.zeros((len(rows), OWN_FEATURES + NEIGHBOUR_FEATURES * self.neighbours))
        out[:, :OWN_FEATURES] = own
        if self.neighbours:
            others = np.flatnonzero(s.active & (s.kind != EGO))
            dx = s.x[None, others] - s.x[rows, None]
            dy = s.y[None, others] - s.y[rows, None]
            dist = np.hypot(dx, dy)
            dist[others[None, :] == rows[:, None]] = np.inf
            dist[dist > NEIGHBOUR_RANGE_M] = np.inf
            order = np.argsort(dist, axis=1, kind="stable")[:, : self.neighbours]
            for i in range(len(rows)):
                for j, col in enumerate(order[i]):
                    if not np.isfinite(dist[i, col]):
                        break
                    o = others[col]
                    moving = s.kind[o] != OBSTACLE
                    out[i, OWN_FEATURES + NEIGHBOUR_FEATURES * j : OWN_FEATURES + NEIGHBOUR_FEATURES * (j + 1)] = (
                        1.0,
                        dx[i, col] / X_SCALE,
                        dy[i, col] / Y_SCALE,
                        (vx[o] * moving - vx[rows[i]]) / VX_SCALE,
                        (vy[o] * moving - vy[rows[i]]) / VY_SCALE,
                    )
        out = np.clip(np.nan_to_num(out), -1.0, 1.0).astype(np.float32)
        return {a: out[i] for i, a in enumerate(agents)}

    # --- rendering and closing ---------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        return self.base.render()

    def close(self) -> None:
        self.base.close()

    def state(self) -> np.ndarray:
        """Not provided: use each agent's observation or ``base.traffic`` (the array state of all vehicles)."""
        raise NotImplementedError("AdversaryParallelEnv has no global state vector; see base.traffic")


def parallel_env(
    ego: Any, k: int = 3, config: Mapping[str, Any] | None = None, render_mode: str | None = None, **kwargs
) -> AdversaryParallelEnv:
    """The adversary ``ParallelEnv`` against the ego policy ``ego`` (an object or a factory; see
    :class:`AdversaryParallelEnv` for the keyword arguments)."""
    return AdversaryParallelEnv(ego=ego, k=k, config=config, render_mode=render_mode, **kwargs)


def raw_env(**kwargs) -> Any:
    """The AEC version (PettingZoo's ``parallel_to_aec`` of :func:`parallel_env`)."""
    from pettingzoo.utils import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))


env: Callable[..., Any] = raw_env
