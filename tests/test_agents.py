"""Ego policies behind one interface, in TAE-Stress and plain highway-env envs, and their evaluation."""

from __future__ import annotations

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

import tae_env  # noqa: F401
from agents.behavior_aware import BehaviorAwarePolicy, PlannedVehicle
from agents.ego_policy import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER
from agents.evaluation import AgentEvalConfig, evaluate, summarize
from agents.policies import make_policy
from agents.statistics import wilson_interval

SMALL = {"vehicles_count": 8, "duration": 5.0}


@pytest.mark.parametrize("name", ["idm", "keep-lane", "behavior-aware"])
@pytest.mark.parametrize("env_id", ["TAE-Stress-v0", "highway-fast-v0"])
def test_every_policy_drives_every_env(name, env_id):
    config = SMALL if env_id.startswith("TAE") else {"vehicles_count": 8, "duration": 5}
    env = gym.make(env_id, config=config)
    policy = make_policy(name)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    if name == "idm":
        assert isinstance(env.unwrapped.vehicle, IDMVehicle)
    for _ in range(3):
        obs, _, terminated, truncated, _ = env.step(policy.act(obs, env))
        assert env.observation_space.contains(obs)
        if terminated or truncated:
            break


def test_behavior_aware_policy_avoids_a_stopped_vehicle_ahead():
    env = gym.make("TAE-Stress-v0", config={**SMALL, "lanes_count": 3, "initial_lane_id": 1})
    obs, _ = env.reset(seed=0)
    s = env.unwrapped.traffic
    # a stopped vehicle 25 m ahead in the ego's lane
    s.x[1], s.y[1], s.speed[1], s.heading[1] = s.x[0] + 25.0, s.y[0], 0.0, 0.0
    env.unwrapped.history.backfill(s)
    action = BehaviorAwarePolicy().act(obs, env)
    assert action in (SLOWER, LANE_LEFT, LANE_RIGHT)
    assert action not in (FASTER, IDLE)


def _scene(lanes: dict[int, tuple[float, float, float]]):
    """A 3-lane TAE-Stress env whose ego (lane 1, 25 m/s) has only the vehicles ``{row: (dx m, lane, speed m/s)}``
    near it (the others moved 600 m behind), with constant-velocity histories; returns (env, obs)."""
    env = gym.make("TAE-Stress-v0", config={**SMALL, "lanes_count": 3, "initial_lane_id": 1})
    obs, _ = env.reset(seed=0)
    base = env.unwrapped
    s = base.traffic
    s.speed[0] = base.vehicle.speed = 25.0
    for row in range(1, s.n):
        dx, lane, speed = lanes.get(row, (-600.0 - 10.0 * row, row % 3, 25.0))
        s.x[row], s.y[row], s.speed[row], s.heading[row] = s.x[0] + dx, 4.0 * lane, speed, 0.0
    base.history.backfill(s)
    return env, obs


def test_planned_vehicle_follows_meta_actions_and_never_reverses():
    env, obs = _scene({1: (40.0, 1, 0.0)})  # a stopped vehicle 40 m ahead
    policy = BehaviorAwarePolicy()
    policy.reset(env)
    ego = env.unwrapped.vehicle
    assert isinstance(ego, PlannedVehicle) and not ego.enable_lane_change
    lane = ego.target_lane_index
    ego.act("LANE_LEFT")
    assert ego.target_lane_index[2] == lane[2] - 1
    ego.act("LANE_RIGHT")
    assert ego.target_lane_index == lane
    before = ego.target_speed
    ego.act("SLOWER")
    assert ego.target_speed < before
    speeds = []
    for _ in range(8):  # IDM brakes for the stopped vehicle; the ego stops and stays stopped
        env.step(IDLE)
        speeds.append(ego.speed)
    assert min(speeds) >= 0.0 and speeds[-1] < 1.0


def test_behavior_aware_policy_passes_a_slow_leader_only_through_a_safe_gap():
    # a slow leader 30 m ahead and a free left lane: the planner changes lanes to the left
    env, obs = _scene({1: (30.0, 1, 15.0), 2: (30.0, 2, 15.0)})
    assert BehaviorAwarePolicy().act(obs, env) == LANE_LEFT
    # the same with a fast vehicle closing in from behind in the left lane: it stays, IDM following the leader
    env, obs = _scene({1: (30.0, 1, 15.0), 2: (30.0, 2, 15.0), 3: (-12.0, 0, 32.0)})
    policy = BehaviorAwarePolicy()
    assessed = policy.assess(env)
    left = assessed["actions"].index(LANE_LEFT)
    assert assessed["margin"][left] < policy.SAFE_MARGIN_M
    assert policy.act(obs, env) in (IDLE, SLOWER)


def test_behavior_aware_choice_rules():
    policy = BehaviorAwarePolicy()
    env, _ = _scene({})
    policy.reset(env)
    ego = env.unwrapped.vehicle
    actions = [IDLE, FASTER, SLOWER, LANE_LEFT, LANE_RIGHT]

    def choose(margin, progress, braking=(0, 0, 0, 0, 0)):
        unsafe_after = np.where(np.asarray(margin) < policy.SAFE_MARGIN_M, 0.0, 3.0)
        return policy._choose(ego, actions, np.asarray(margin, float), np.asarray(progress, float), unsafe_after,
                              np.asarray(braking, float))  # fmt: skip

    assert choose([9, 9, 9, 9, 9], [70, 75, 60, 76, 76]) == FASTER  # lane changes gain too little
    assert choose([9, 9, 9, 9, 9], [70, 70.2, 60, 80, 76]) == LANE_LEFT
    assert choose([9, 9, 9, 9, 9], [70, 70, 60, 80, 76], braking=(0, 0, 0, 3, 0)) == LANE_RIGHT  # too hard braking
    assert choose([9, 9, 9, 9, 9], [70, 70, 60, 80, 76], braking=(4, 4, 4, 3, 0)) == LANE_LEFT  # no harder than staying
    assert choose([9, 2, 9, 2, 2], [70, 75, 60, 90, 90]) == IDLE  # unsafe actions are never taken
    assert choose([1, 1, 2, 0.5, 8], [70, 75, 60, 90, 90]) == LANE_RIGHT  # the only safe action
    assert choose([1, 1, 2, 3, 3.5], [70, 75, 60, 90, 90]) == SLOWER  # nothing safe: stay, largest margin


def test_make_policy_errors_name_the_choices(tmp_path):
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("aggressive")
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a PPO or DQN model"):
        make_policy(str(bad))


def test_rates_have_wilson_intervals_and_evaluation_is_repeatable():
    lo, hi = wilson_interval(0, 100)
    assert lo == 0.0 and 0.03 < hi < 0.04
    records = [
        {"collision": True, "at_fault": True, "risky": True, "ego_mean_speed_mps": 20.0, "ego_distance_m": 100},
        {"collision": False, "at_fault": False, "risky": False, "ego_mean_speed_mps": 24.0, "ego_distance_m": 120},
    ]
    s = summarize(records)
    assert s["collision_rate"] == 0.5 and s["ego_mean_speed_mps_mean"] == 22.0
    assert s["conflict_rate"] is None  # records without the surrogate safety measures
    with_ssm = summarize([{**r, "conflict": c} for r, c in zip(records, (True, False), strict=True)])
    assert with_ssm["conflict_rate"] == 0.5 and with_ssm["conflict_rate_ci95"] == list(wilson_interval(1, 2))
    cfg = AgentEvalConfig(policy="keep-lane", behavior={"program": "sweep", "offset": 1.0}, episodes=2, config=SMALL)
    a = evaluate(cfg, progress=False)
    b = evaluate(cfg, progress=False)
    assert a["episodes"] == b["episodes"]
    assert [e["seed"] for e in a["episodes"]] == [0, 1]
    with pytest.raises(ValueError, match="TAE-Stress envs only"):
        AgentEvalConfig(policy="idm", env="highway-v0", behavior="sample")
    with pytest.raises(ValueError, match="episodes"):
        AgentEvalConfig(policy="idm", episodes=0)


def test_eval_agent_cli_writes_json(tmp_path, capsys):
    import json

    from tae_env.cli import main

    out = tmp_path / "r.json"
    assert main(["eval-agent", "--policy", "idm", "--episodes", "2", "--quiet", "--json", str(out)]) == 0
    assert "| idm |" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["summary"]["episodes"] == 2 and len(data["episodes"]) == 2
    assert main(["eval-agent", "--policy", "idm", "--offset", "1", "--episodes", "1", "--quiet"]) == 2
    np.testing.assert_equal(data["seeds"], [0, 1])
    from generators.model_store import checkpoint_identity

    assert data["checkpoint"] == checkpoint_identity()
    # one episode: its t interval is undefined and is written as null, not as invalid JSON
    one = tmp_path / "one.json"
    assert main(["eval-agent", "--policy", "idm", "--episodes", "1", "--quiet", "--json", str(one)]) == 0
    assert json.loads(one.read_text())["summary"]["ego_mean_speed_mps_ci95"] == [None, None]
