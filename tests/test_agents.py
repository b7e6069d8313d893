"""Ego policies behind one interface, in TAE-Stress and plain highway-env envs, and their evaluation."""

from __future__ import annotations

import gymnasium as gym
import highway_env  # noqa: F401
import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

import tae_env  # noqa: F401
from agents.evaluation import AgentEvalConfig, evaluate, summarize, wilson
from agents.policies import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, SLOWER, BehaviorAwarePolicy, make_policy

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
    s = env.unwrapped.state
    # a stopped vehicle 25 m ahead in the ego's lane
    s.x[1], s.y[1], s.speed[1], s.heading[1] = s.x[0] + 25.0, s.y[0], 0.0, 0.0
    env.unwrapped.history.backfill(s)
    action = BehaviorAwarePolicy().act(obs, env)
    assert action in (SLOWER, LANE_LEFT, LANE_RIGHT)
    assert action not in (FASTER, IDLE)


def test_make_policy_errors_name_the_choices(tmp_path):
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("aggressive")
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a PPO or DQN model"):
        make_policy(str(bad))


def test_rates_have_wilson_intervals_and_evaluation_is_repeatable():
    lo, hi = wilson(0, 100)
    assert lo == 0.0 and 0.03 < hi < 0.04
    s = summarize(
        [
            {"collision": True, "at_fault": True, "risky": True, "ego_mean_speed_mps": 20.0, "ego_distance_m": 100},
            {"collision": False, "at_fault": False, "risky": False, "ego_mean_speed_mps": 24.0, "ego_distance_m": 120},
        ]
    )
    assert s["collision_rate"] == 0.5 and s["ego_mean_speed_mps_mean"] == 22.0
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
