"""The adversary ParallelEnv, its reward, the ParallelEnv-to-VecEnv conversion and train-adversary."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from agents.adversary_env import parallel_env
from tae_env.multi_agent import (
    AdversaryParallelEnv,
    RewardWeights,
    StepEvents,
    adversary_reward,
    latent_nll,
    realism_cost,
)
from tae_env.traffic import TAE

SMALL = {"vehicles_count": 10, "duration": 5}
KEEP, LEFT, RIGHT = 0, 1, 2


def small_env(**kwargs) -> AdversaryParallelEnv:
    return parallel_env(ego=kwargs.pop("ego", "idm"), k=kwargs.pop("k", 3), config=dict(SMALL), **kwargs)


def neutral(env: AdversaryParallelEnv) -> dict:
    """Score 0 and keep for every live agent."""
    mid = len(env.levels) // 2
    return {a: np.array([mid, KEEP]) for a in env.agents}


def place(env: AdversaryParallelEnv, row: int, ref: int, dx: float) -> None:
    """Put ``row`` ``dx`` m ahead of ``ref`` in its lane with its speed and heading, driven by IDM this step."""
    base = env.base
    s = base.traffic
    s.x[row], s.y[row] = s.x[ref] + dx, s.y[ref]
    s.heading[row], s.speed[row] = s.heading[ref], s.speed[ref]
    s.lane[row], s.lane_offset[row] = s.lane[ref], s.lane_offset[ref]
    base.lane_context.centre_y[row] = base.lane_context.centre_y[ref]
    s.plan_ok[row] = False
    base.history.backfill(s)


# --- PettingZoo API ---------------------------------------------------------------------------------------------------
def test_parallel_api_test_passes():
    env = small_env()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="reset options")
        parallel_api_test(env, num_cycles=8)
    assert env.metadata["name"] == "tae_stress_adversary_v0" and env.metadata["is_parallelizable"]


def test_parallel_seed_test_passes():
    parallel_seed_test(small_env, num_cycles=8)


def test_spaces_are_the_same_objects_on_every_call():
    env = small_env()
    spaces_before = {a: (env.observation_space(a), env.action_space(a)) for a in env.possible_agents}
    obs, _ = env.reset(seed=0)
    for a in env.possible_agents:
        assert env.observation_space(a) is env.observation_space(a) is spaces_before[a][0]
        assert env.action_space(a) is env.action_space(a) is spaces_before[a][1]
        assert env.observation_space(a) == env.observation_space(env.possible_agents[0])
    assert env.possible_agents == ["adversary_0", "adversary_1", "adversary_2"]
    for a, o in obs.items():
        assert env.observation_space(a).contains(o)
    env.reset(seed=1)
    assert all(env.observation_space(a) is spaces_before[a][0] for a in env.possible_agents)


def test_agents_are_the_nearest_tae_vehicles_ranked_by_distance():
    env = small_env()
    env.reset(seed=3)
    s = env.base.traffic
    tae = np.flatnonzero(s.kind == TAE)
    dist = np.hypot(s.x[tae] - s.x[0], s.y[tae] - s.y[0])
    expected = tae[np.argsort(dist, kind="stable")][:3]
    assert [env.rows[a] for a in env.possible_agents] == expected.tolist()


# --- set_behavior --------------------------------------------------------------------------------------------------
def test_set_behavior_sets_latents_and_starts_lane_changes():
    env = small_env()
    env.reset(seed=0)
    base = env.base
    row = env.rows["adversary_0"]
    base.set_behavior([row], 2.0, KEEP)
    assert base.drivers.u_fixed[row] == -2.0 and base.drivers.intention[row] == 0 and base.drivers.baseline[row] == 0
    lanes_count = base.config["lanes_count"]
    side = LEFT if base.traffic.lane[row] > 0 else RIGHT
    infeasible_before = base.metrics.infeasible_intentions
    base.set_behavior(row, -1.0, side)
    assert base.drivers.u_fixed[row] == 1.0 and base.drivers.intention[row] == side
    assert base.drivers.intention_dir_y[row] == (-1.0 if side == LEFT else 1.0)
    assert base.metrics.infeasible_intentions == infeasible_before
    base.set_behavior(row, -1.0, KEEP)  # keep stops the change
    assert base.drivers.intention[row] == 0 and not base.drivers.lane_change_active[row]
    # a change toward a missing lane becomes keep and is counted
    s = base.traffic
    leftmost = np.flatnonzero((s.kind == TAE) & (s.lane == 0))
    rightmost = np.flatnonzero((s.kind == TAE) & (s.lane == lanes_count - 1))
    edge, away = (int(leftmost[0]), LEFT) if len(leftmost) else (int(rightmost[0]), RIGHT)
    base.set_behavior(edge, 0.0, away)
    assert base.drivers.intention[edge] == 0
    assert base.metrics.infeasible_intentions == infeasible_before + 1
    with pytest.raises(ValueError, match="TAE"):
        base.set_behavior([0], 0.0, KEEP)  # the ego
    with pytest.raises(ValueError, match="intention"):
        base.set_behavior([row], 0.0, 3)
    with pytest.raises(ValueError, match="finite"):
        base.set_behavior([row], math.nan, KEEP)


def test_actions_reach_the_env_latents():
    env = small_env()
    env.reset(seed=0)
    top = len(env.levels) - 1
    obs, _, _, _, infos = env.step({a: np.array([top, KEEP]) for a in env.agents})
    for a in env.agents:
        assert env.base.drivers.u_fixed[env.rows[a]] == -3.0
        assert infos[a]["aggressiveness"] == 3.0 and infos[a]["intention"] == "keep"
        assert obs[a][9] == pytest.approx(1.0)  # current aggressiveness / 3
        assert obs[a][10] == 1.0  # keep one-hot
    with pytest.raises(ValueError, match="outside"):
        env.step({env.agents[0]: np.array([top + 1, KEEP])})
    with pytest.raises(ValueError, match="not live"):
        env.step({"adversary_9": np.array([0, KEEP])})


# --- rewards ----------------------------------------------------------------------------------------------------------
def test_reward_signs_on_constructed_events():
    w = RewardWeights()
    row, other = 3, 5
    r0, _ = adversary_reward(row, StepEvents(), 0.0, w)
    assert r0 == 0.0
    r, t = adversary_reward(row, StepEvents(ego_collision=(other, True)), 0.0, w)
    assert r == w.ego_at_fault > 0 and t["ego_at_fault"] > 0
    r, _ = adversary_reward(row, StepEvents(ego_collision=(row, True)), 0.0, w)
    assert r > 0  # the ego hit this adversary, at fault
    r, t = adversary_reward(row, StepEvents(ego_collision=(row, False)), 0.0, w)
    assert r == -w.adversary_at_fault < 0 and t["adversary_at_fault"] < 0
    r, _ = adversary_reward(row, StepEvents(ego_collision=(other, False)), 0.0, w)
    assert r == 0.0  # another vehicle at fault: not this adversary's doing
    r, t = adversary_reward(row, StepEvents(near_miss=True), 0.0, w)
    assert r == w.near_miss > 0 and t["near_miss"] > 0
    r, t = adversary_reward(row, StepEvents(conflict=True), 0.0, w)
    assert r == w.conflict > 0 and t["conflict"] > 0
    r, _ = adversary_reward(row, StepEvents(ego_collision=(other, True), conflict=True), 0.0, w)
    assert r == w.ego_at_fault + w.conflict
    r, _ = adversary_reward(row, StepEvents(background_pairs=((row, other), (1, row))), 0.0, w)
    assert r == -2 * w.background_collision
    r, _ = adversary_reward(row, StepEvents(background_pairs=((other, 7),)), 0.0, w)
    assert r == 0.0
    r, _ = adversary_reward(row, StepEvents(offroad_rows=frozenset({row})), 0.0, w)
    assert r == -w.offroad < 0
    r, t = adversary_reward(row, StepEvents(), 4.0, w)
    assert r == pytest.approx(-4.0 * w.realism) and t["realism"] < 0
    assert adversary_reward(row, StepEvents(ego_gap={row: 1.0}), 0.0, w)[0] == 0.0  # proximity off by default
    shaped = RewardWeights(proximity=0.1)
    near = adversary_reward(row, StepEvents(ego_gap={row: 1.0}), 0.0, shaped)[0]
    far = adversary_reward(row, StepEvents(ego_gap={row: 8.0}), 0.0, shaped)[0]
    assert near > far > 0 and adversary_reward(row, StepEvents(ego_gap={row: 20.0}), 0.0, shaped)[0] == 0.0
    with pytest.raises(ValueError, match="realism"):
        RewardWeights(realism=-1.0)


def test_realism_cost_is_the_negative_log_prior_density():
    prior = np.array([0.9, 0.06, 0.04])
    assert latent_nll(0.0, 0, prior) == pytest.approx(0.5 * math.log(2 * math.pi) - math.log(0.9))
    assert latent_nll(2.0, 1, prior * 10) == pytest.approx(2.0 + 0.5 * math.log(2 * math.pi) - math.log(0.06))
    assert realism_cost(0.0, 0, prior) == pytest.approx(0.0)
    assert realism_cost(-1.0, 0, prior) == pytest.approx(0.5)
    assert realism_cost(0.0, 2, prior) > realism_cost(0.0, 1, prior) > 0
    assert realism_cost(3.0, 0, prior) > realism_cost(1.0, 0, prior)


@pytest.mark.parametrize("ahead, sign", [(4.0, 1), (-4.0, -1)])
def test_forced_ego_collision_rewards(ahead, sign):
    """An adversary overlapping the ego's front (ego rear-ends it, ego at fault) is rewarded; one overlapping its
    back (the adversary rear-ends the ego) is penalised; everyone terminates."""
    env = small_env()
    env.reset(seed=0)
    agent = env.agents[0]
    place(env, env.rows[agent], 0, ahead)
    _, rewards, terms, truncs, infos = env.step(neutral(env))
    summary = env.episode_summary()
    assert summary["ego_collision"] and summary["collision_type"] == "rear-end"
    assert summary["ego_at_fault"] == (sign > 0)
    assert np.sign(rewards[agent]) == sign
    assert infos[agent]["ego"]["crashed"]
    others = [a for a in rewards if a != agent]
    conflict = RewardWeights().conflict if summary["conflict"] else 0.0  # paid once, with the first conflict
    for a in others:
        assert infos[a]["reward_terms"]["conflict"] == conflict
        expected = (RewardWeights().ego_at_fault if sign > 0 else 0.0) + conflict
        assert rewards[a] == pytest.approx(expected)
    assert all(terms.values()) and not any(truncs.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_forced_near_miss_and_conflict_reward_every_adversary_once():
    # reward bookkeeping on a hand-placed scene; v0's frozen traffic keeps the placed vehicle pulling away
    env = small_env(ego="keep-lane", env_id="TAE-Stress-v0")
    env.reset(seed=0)
    agent = env.agents[0]
    place(env, env.rows[agent], 0, 5.3)  # 0.3 m bumper gap, same speed
    env.base.traffic.speed[env.rows[agent]] += 1.0  # pulling away
    _, rewards, _, _, infos = env.step(neutral(env))
    assert env.episode_summary()["near_miss"] and not env.episode_summary()["ego_collision"]
    assert env.episode_summary()["conflict"]  # a 0.3 m gap at highway speed: headway far under 0.5 s
    for a in rewards:
        assert infos[a]["reward_terms"]["near_miss"] == RewardWeights().near_miss
        assert infos[a]["reward_terms"]["conflict"] == RewardWeights().conflict and infos[a]["ego"]["conflict"]
        assert rewards[a] > 0
    _, rewards, _, _, infos = env.step(neutral(env))
    assert all(infos[a]["reward_terms"]["near_miss"] == 0.0 for a in rewards)
    assert all(infos[a]["reward_terms"]["conflict"] == 0.0 for a in rewards)


def test_crashed_agents_are_removed_and_never_come_back():
    env = small_env()
    env.reset(seed=0)
    s = env.base.traffic
    agent = env.agents[0]
    row = env.rows[agent]
    others = [int(r) for r in np.flatnonzero(s.kind == TAE) if int(r) not in env.rows.values()]
    victim = max(others, key=lambda r: abs(s.x[r] - s.x[0]))
    place(env, row, victim, -4.0)  # rear-ends a background vehicle
    _, rewards, terms, _, infos = env.step(neutral(env))
    assert terms[agent] and agent not in env.agents
    assert infos[agent]["reward_terms"]["background_collision"] == -RewardWeights().background_collision
    assert rewards[agent] < 0
    assert env.episode_summary()["adversary_background_collisions"] == 1
    while env.agents:
        obs, rewards, *_ = env.step(neutral(env))
        assert agent not in env.agents and agent not in obs and agent not in rewards


# --- determinism ------------------------------------------------------------------------------------------------------
def _rollout(seed: int, steps: int = 4) -> list:
    env = small_env()
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(7)
    out = [obs]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: np.array([rng.integers(len(env.levels)), rng.integers(3)]) for a in env.agents}
        obs, rewards, *_ = env.step(actions)
        out.append((obs, rewards))
    return out


def _flat(rollout: list) -> np.ndarray:
    parts = []
    for item in rollout:
        obs, rewards = item if isinstance(item, tuple) else (item, {})
        parts += [obs[a] for a in sorted(obs)] + [np.array([rewards[a]]) for a in sorted(rewards)]
    return np.concatenate(parts)


def test_same_seed_and_actions_give_the_same_observations_and_rewards():
    a, b = _flat(_rollout(5)), _flat(_rollout(5))
    assert np.array_equal(a, b)
    c = _flat(_rollout(6))
    assert a.shape != c.shape or not np.array_equal(a, c)


# --- VecEnv conversion ------------------------------------------------------------------------------------------------
def test_vec_env_slots_dead_agents_and_auto_reset():
    from agents.adversary import ParallelVecEnv

    k = 12  # more slots than TAE vehicles: the last ones are dead from the start
    vec = ParallelVecEnv([lambda: parallel_env(k=k, config={"vehicles_count": 10, "duration": 2})])
    vec.seed(0)
    obs = vec.reset()
    assert obs.shape == (k, *vec.observation_space.shape) and vec.num_envs == k
    env = vec.envs[0]
    n_live = len(env.agents)
    assert 0 < n_live < k and not obs[n_live:].any() and obs[:n_live].any()
    actions = np.array([vec.action_space.sample() for _ in range(k)])
    obs, rewards, dones, infos = vec.step(actions)
    assert len(infos) == k and rewards.dtype == np.float32
    assert dones[n_live:].all() and all(infos[i]["dead"] for i in range(n_live, k))
    assert not dones[:n_live].any()
    first_ep = env.base.traffic.x.copy()
    obs, rewards, dones, infos = vec.step(actions)  # 2 s: the episode truncates and auto-resets
    assert dones.all() and vec.episodes == 1 and len(vec.episode_log) == 1
    assert set(vec.totals) >= {"ego_at_fault", "near_miss"}
    for i in range(n_live):
        assert infos[i]["TimeLimit.truncated"] is True
        assert infos[i]["terminal_observation"].shape == vec.observation_space.shape
        assert infos[i]["episode"]["l"] == 2
    assert not np.array_equal(first_ep[: env.base.traffic.n], env.base.traffic.x[: len(first_ep)])
    assert obs[: len(env.agents)].any()  # the new episode's first observations
    assert vec.get_attr("k") == [k] * k and vec.env_is_wrapped(object) == [False] * k
    vec.close()


# --- training ---------------------------------------------------------------------------------------------------------
def test_train_adversary_smoke_saves_reloads_and_benchmarks(tmp_path, capsys):
    from agents.adversary import AdversaryController, load_adversary
    from benchmarks.adversary import main as bench_main
    from tae_env.cli import main

    out = tmp_path / "run"
    argv = ["train-adversary", "--ego", "idm", "--timesteps", "150", "--k", "2", "--seed", "0", "--out", str(out)]
    argv += ["--n-steps", "32", "--log-every", "64", "--env-config", json.dumps(SMALL)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "timesteps 64/150" in text and "ego at fault" in text and "model:" in text
    record = json.loads((out / "adversary_config.json").read_text())
    assert record["config"]["k"] == 2 and record["result"]["num_timesteps"] >= 150
    assert record["reward_weights"]["realism"] == RewardWeights().realism
    model, rec = load_adversary(out)
    assert rec["config"]["ego"] == "idm"
    env = parallel_env(k=2, config=dict(SMALL))
    obs, _ = env.reset(seed=1)
    actions = AdversaryController(model)(obs, env)
    assert set(actions) == set(env.agents) and all(env.action_space(a).contains(actions[a]) for a in actions)
    assert main(argv) == 2  # the run directory already holds a model
    assert "exists" in capsys.readouterr().err

    result_path = tmp_path / "bench.json"
    argv = ["--model", str(out), "--episodes", "2", "--throughput-s", "0.3", "--sweep-offsets", "1.5"]
    assert bench_main([*argv, "--json", str(result_path)]) == 0
    result = json.loads(result_path.read_text())
    assert set(result["modes"]) == {"sample", "sweep +1.5", "scripted", "random", "adversary"}
    assert result["best_sweep"] == "sweep +1.5"
    assert result["comparison"]["adversary"]["realism_reference_mode"] == "sweep +1.5"
    sweep_episodes = result["episodes"]["sweep +1.5"]
    sample_episodes = result["episodes"]["sample"]
    # the sweep's offset is in effect: +1.5 sigma over the encoded scores, against draws from the prior
    sweep_mean = np.mean([e["aggressiveness_mean"] for e in sweep_episodes])
    assert sweep_mean > np.mean([e["aggressiveness_mean"] for e in sample_episodes]) + 0.5
    assert result["settings"]["k"] == 2 and result["command"].startswith("python -m benchmarks.adversary")
    for summary in result["modes"].values():
        assert summary["episodes"] == 2 and summary["steps_per_s"] > 0
    assert result["throughput"]["parallel_random_actions"]["steps_per_s_median"] > 0


def test_aec_version_passes_the_api_test():
    from pettingzoo.test import api_test

    from agents.policies import make_policy
    from tae_env.multi_agent import env as aec_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        api_test(aec_env(ego=make_policy("idm"), k=2, config=dict(SMALL)), num_cycles=6)


def test_adversary_benchmark_picks_the_best_sweep_and_compares():
    from benchmarks.adversary import best_sweep, compare

    def summary(at_fault, risky, cost, conflict=0.1):
        return {
            "ego_at_fault_rate": at_fault,
            "risky_rate": risky,
            "realism_cost_mean_mean": cost,
            "conflict_rate": conflict,
        }

    summaries = {
        "sample": summary(0.02, 0.05, 0.7, conflict=0.05),
        "sweep +0.5": summary(0.04, 0.10, 1.0),
        "sweep +1.5": summary(0.04, 0.10, 3.0),
        "sweep +1": summary(0.01, 0.20, 2.0),
        "adversary": summary(0.12, 0.30, 2.5, conflict=0.4),
    }
    sweeps = {"sweep +0.5": 0.5, "sweep +1": 1.0, "sweep +1.5": 1.5}
    best = best_sweep(summaries, sweeps)
    assert best == "sweep +0.5"  # ties on at-fault, conflict and risky: the lower realism cost wins
    c = compare(summaries, ["adversary"], best, sweeps)["adversary"]
    assert c["at_fault_ratio_vs_sample"] == pytest.approx(6.0)
    assert c["at_fault_ratio_vs_best_sweep"] == pytest.approx(3.0)
    assert c["conflict_ratio_vs_sample"] == pytest.approx(8.0)
    assert c["conflict_ratio_vs_best_sweep"] == pytest.approx(4.0)
    assert c["realism_reference_mode"] == "sweep +1.5" and c["realism_no_worse_than_reference"]
    summaries["sweep +1.5"]["conflict_rate"] = 0.2  # more conflicts now outrank the lower realism cost
    assert best_sweep(summaries, sweeps) == "sweep +1.5"
    summaries["sample"]["ego_at_fault_rate"] = 0.0
    assert compare(summaries, ["adversary"], best, sweeps)["adversary"]["at_fault_ratio_vs_sample"] is None


def test_ego_comes_from_the_caller():
    """tae_env.multi_agent takes a policy object or a factory; a name needs the agents layer's constructor."""
    from agents.policies import KeepLanePolicy
    from tae_env import parallel_env as tae_parallel_env

    policy = KeepLanePolicy()
    assert tae_parallel_env(ego=policy, k=1, config=dict(SMALL)).ego is policy
    assert isinstance(tae_parallel_env(ego=KeepLanePolicy, k=1, config=dict(SMALL)).ego, KeepLanePolicy)
    assert isinstance(parallel_env(ego="keep-lane", k=1, config=dict(SMALL)).ego, KeepLanePolicy)
    with pytest.raises(ValueError, match="agents.adversary_env.parallel_env"):
        tae_parallel_env(ego="idm", k=1, config=dict(SMALL))
