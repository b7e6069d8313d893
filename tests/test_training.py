"""Tests of agents.training: SB3 training, checkpoints and resume, evaluation seeds, curriculum, VecEnv conventions."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import tae_env  # noqa: F401  (registers the env ids)
from agents.training import load_policy, run_from_args, train
from agents.training_config import EVAL_SEED_BASE, TrainAgentConfig, add_arguments
from agents.training_envs import CurriculumWrapper, build_eval_env, build_vec_env, curriculum_max_offset

#: Short, cheap episodes: 5 s at 2 Hz = 10 steps, one TAE replan every 2 s.
FAST = {"duration": 5.0, "policy_frequency": 2, "replan_interval": 2.0}


def _config(out: Path, **kw) -> TrainAgentConfig:
    base = dict(out=str(out), vehicles=10, eval_episodes=2, quiet=True, config=dict(FAST))
    base.update(kw)
    return TrainAgentConfig(**base)


def _fixed_observations(n: int = 20) -> np.ndarray:
    """``n`` observations of a seeded TAE-Stress rollout with seeded random actions."""
    env = gym.make("TAE-Stress-v0", config={"vehicles_count": 10, **FAST})
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=123)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(1000)))
    env.close()
    return np.stack(out)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tae-stress")
    sub = parser.add_subparsers(dest="command", required=True).add_parser("train-agent")
    add_arguments(sub).set_defaults(func=run_from_args)
    return parser


def _check_saved_model(result: dict, cls: type) -> None:
    model_path = Path(result["model_path"])
    assert model_path.is_file()
    assert not list(model_path.parent.glob(".*.tmp"))  # the atomic save left no temporary file
    loaded = load_policy(model_path)
    assert isinstance(loaded, cls)
    obs = _fixed_observations()
    a_trained, _ = result["model"].predict(obs, deterministic=True)
    a_loaded, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a_trained, a_loaded)
    assert a_loaded.shape == (20,)


def test_ppo_trains_saves_and_reloads(tmp_path: Path) -> None:
    cfg = _config(tmp_path / "ppo", timesteps=2000, eval_freq=1000, checkpoint_freq=1000)
    result = train(cfg)
    assert result["num_timesteps"] == 2048  # whole rollouts of 256 steps
    assert result["timesteps_per_s"] > 0
    _check_saved_model(result, PPO)
    out = Path(cfg.out)
    assert (out / "best_model.zip").is_file()
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["rl_model_1000_steps.zip", "rl_model_2000_steps.zip", "rl_model_2048_steps.zip"]
    meta = json.loads((out / "train_config.json").read_text())
    assert meta["config"]["algo"] == "ppo" and meta["config"]["config"] == FAST
    assert meta["hyperparameters"]["n_steps"] == 256 and meta["hyperparameters"]["batch_size"] == 64
    assert {"stable-baselines3", "gymnasium", "highway-env", "torch", "tae-stress"} <= set(meta["versions"])
    with np.load(out / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [1000, 2000, 2048]
        final_results = ev["results"][-1].tolist()

    # the evaluation episodes are the fixed held-out seeds: rerunning them gives the final evaluation exactly
    model = load_policy(out / "model.zip")
    eval_env = build_eval_env(cfg)
    rounds = []
    for _ in range(2):
        eval_env.env_method("rewind")
        rewards, _ = evaluate_policy(
            model, eval_env, n_eval_episodes=2, deterministic=True, return_episode_rewards=True
        )
        rounds.append(rewards)
    used = eval_env.get_attr("used")[0]
    eval_env.close()
    assert rounds[0] == rounds[1]
    np.testing.assert_allclose(rounds[0], final_results, rtol=1e-6)
    assert used[:2] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1] and used[3:5] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]


def test_dqn_trains_saves_and_reloads(tmp_path: Path) -> None:
    cfg = _config(tmp_path / "dqn", algo="dqn", timesteps=2000, eval_freq=2000, checkpoint_freq=1000)
    result = train(cfg)
    assert result["num_timesteps"] == 2000
    _check_saved_model(result, DQN)
    names = {p.name for p in (Path(cfg.out) / "checkpoints").iterdir()}
    assert {"rl_model_2000_steps.zip", "rl_model_replay_buffer_2000_steps.pkl"} <= names
    assert result["best_mean_reward"] is not None


def test_subproc_vec_env_with_curriculum(tmp_path: Path) -> None:
    cfg = _config(tmp_path / "sub", n_envs=2, curriculum=True, timesteps=512, eval_freq=0, checkpoint_freq=0)
    result = train(cfg)
    assert isinstance(result["model"].get_env().venv, SubprocVecEnv)
    assert result["num_timesteps"] == 512  # one rollout of 2 x 256
    # the callback's progress reached the worker processes: the curriculum ends at its widest range
    assert result["curriculum_max_offset"] == pytest.approx(1.5)
    assert result["best_mean_reward"] is None and result["evaluations_path"] is None
    assert (Path(cfg.out) / "checkpoints" / "rl_model_512_steps.zip").is_file()  # the final checkpoint


def test_resume_through_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    common = ["train-agent", "--algo", "dqn", "--vehicles", "10", "--out", str(out), "--quiet"]
    common += ["--env-config", json.dumps(FAST), "--eval-freq", "300", "--eval-episodes", "1"]
    parser = _parser()
    args = parser.parse_args([*common, "--timesteps", "600", "--checkpoint-freq", "300"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "600 timesteps" in printed and "timesteps/s" in printed and "best eval mean reward" in printed
    names = {p.name for p in (out / "checkpoints").iterdir()}
    assert {"rl_model_300_steps.zip", "rl_model_600_steps.zip", "rl_model_replay_buffer_600_steps.pkl"} <= names

    # without --resume a non-empty OUT is refused
    args = parser.parse_args([*common, "--timesteps", "900", "--checkpoint-freq", "300"])
    with pytest.raises(ValueError, match=r"is not empty .*--resume"):
        args.func(args)

    args = parser.parse_args([*common, "--timesteps", "900", "--checkpoint-freq", "300", "--resume"])
    assert args.func(args) == 0
    assert "resumed from" in capsys.readouterr().out
    model = load_policy(out / "model.zip")
    assert isinstance(model, DQN) and model.num_timesteps == 900
    assert model.replay_buffer is None or model.replay_buffer.size() == 0  # buffers are not in model.zip
    meta = json.loads((out / "train_config.json").read_text())
    assert [h["start_timesteps"] for h in meta["history"]] == [0, 600]
    assert meta["history"][-1]["end_timesteps"] == 900
    with np.load(out / "evaluations.npz") as ev:
        assert ev["timesteps"].tolist() == [300, 600, 900]

    # a resume with a different run config is refused, naming the field
    args = parser.parse_args([*common, "--timesteps", "1200", "--seed", "1", "--resume"])
    with pytest.raises(ValueError, match=r"different config: seed \(--seed\): stored 0, now 1"):
        args.func(args)
    cfg = _config(out, algo="ppo", timesteps=1200, resume=True, eval_episodes=1)
    with pytest.raises(ValueError, match=r"algo \(--algo\): stored 'dqn', now 'ppo'"):
        train(cfg)


def test_resume_refuses_a_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="no train_config.json"):
        train(_config(tmp_path, timesteps=10, resume=True))
    with pytest.raises(ValueError, match="is not empty"):
        train(_config(tmp_path, timesteps=10))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"algo": "a2c"}, r"algo \(--algo\) = 'a2c' .*\('ppo', 'dqn'\)"),
        ({"env_id": "NoSuchEnv-v0"}, r"env_id \(--env\) = 'NoSuchEnv-v0' .*TAE-Stress-v1.*highway"),
        ({"env_id": "CartPole-v1"}, r"env_id"),
        ({"env_id": "highway-fast-v0", "behavior": "sweep"}, r"behavior .*TAE-Stress only"),
        ({"behavior": "bold"}, r"behavior .*'sample', 'encode', 'sweep', 'fixed'"),
        ({"behavior": "sample", "offset": 1.0}, r"offset .*sweep"),
        ({"behavior": "sweep", "offset": 9.0}, r"offset .*\[-6, 6\]"),
        ({"timesteps": 0}, r"timesteps .*>= 1"),
        ({"n_envs": 1.5}, r"n_envs"),
        ({"config": [1, 2]}, r"config .*dict"),
        ({"config": {"no_such_key": 1}}, r"not a valid TAE-Stress-v1 config: unknown config keys \['no_such_key'\]"),
        ({"config": {"vehicles_count": 5}}, r"vehicles_count"),
        ({"behavior": "encode", "curriculum": True}, r"curriculum .*'encode'"),
        ({"env_id": "highway-fast-v0", "curriculum": True}, r"curriculum .*TAE-Stress only"),
        ({"device": "tpu"}, r"device"),
        ({"behavior": "fixed"}, r"behavior.values"),
        ({"behavior": "sweep", "config": {"behavior": "encode"}}, r"'behavior' dict"),
    ],
)
def test_bad_settings_raise_value_error(tmp_path: Path, kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _config(tmp_path, **kw)


def test_behavior_flag_merges_into_a_config_behavior_dict(tmp_path: Path) -> None:
    values = [{"aggressiveness": 1.0, "intention": "keep"}]
    cfg = _config(tmp_path, behavior="fixed", config={**FAST, "behavior": {"values": values, "affected": 2}})
    spec = cfg.base_behavior()
    assert spec["program"] == "fixed" and spec["affected"] == 2 and spec["values"][0]["aggressiveness"] == 1.0
    cfg = _config(tmp_path, behavior="sweep", offset=1.0)
    assert cfg.env_config()["behavior"] == {"program": "sweep", "offset": 1.0}


def test_highway_env_baseline_builds(tmp_path: Path) -> None:
    cfg = TrainAgentConfig(out=str(tmp_path), env_id="highway-fast-v0", vehicles=10, config={"duration": 3})
    venv = build_vec_env(cfg)
    obs = venv.reset()
    assert obs.shape == (1, 5, 5)
    assert venv.get_attr("config")[0]["vehicles_count"] == 10
    venv.close()


def test_vec_env_conventions(tmp_path: Path) -> None:
    """A truncated step carries ``terminal_observation`` and ``TimeLimit.truncated``; the next obs is a reset."""
    cfg = _config(tmp_path, config={"duration": 3.0, "policy_frequency": 1})
    venv = build_vec_env(cfg)
    assert isinstance(venv.venv, DummyVecEnv)
    obs = venv.reset()
    first = obs.copy()
    for t in range(1, 4):
        obs, rewards, dones, infos = venv.step(np.array([1]))  # IDLE
        assert obs.shape == (1, 5, 5) and rewards.shape == (1,) and dones.dtype == bool
        if t < 3:
            assert not dones[0] and "terminal_observation" not in infos[0]
            assert not infos[0]["crashed"]
    info = infos[0]
    assert dones[0]
    assert info["TimeLimit.truncated"] is True
    assert info["terminal_observation"].shape == (5, 5)
    assert not np.array_equal(info["terminal_observation"], obs[0])  # obs is the next episode's first
    assert info["episode"]["l"] == 3  # VecMonitor
    assert "episode_metrics" in info
    # the same seed replays the same first observation
    venv.seed(cfg.seed)
    np.testing.assert_array_equal(venv.reset(), first)
    venv.close()


def test_curriculum_wrapper_offsets_grow_with_progress() -> None:
    env = gym.make("TAE-Stress-v0", config={"vehicles_count": 10, "duration": 3.0})
    wrapped = CurriculumWrapper(env, seed=[7, 0])
    assert curriculum_max_offset(0.0) == 0.0 and curriculum_max_offset(0.5) == 0.75
    assert curriculum_max_offset(1.0) == 1.5 and curriculum_max_offset(2.0) == 1.5
    maxima = []
    for p in (0.0, 0.25, 0.5, 1.0):
        wrapped.set_progress(p)
        offsets = []
        for i in range(8):
            _, info = wrapped.reset(seed=i)
            offsets.append(info["curriculum_offset"])
            assert {b["program"] for b in info["behaviors"] if b["controller"] == "tae"} == {"sweep"}
        assert all(0.0 <= o <= curriculum_max_offset(p) for o in offsets)
        maxima.append(max(offsets))
    assert maxima[0] == 0.0
    assert maxima == sorted(maxima) and maxima[-1] > 0.75
    # the offset reaches the env: sweep scores are the encoded ones plus the offset
    wrapped.set_progress(1.0)
    _, info = wrapped.reset(seed=3)
    _, encoded = env.reset(seed=3, options={"behavior": "encode"})
    got = [b["aggressiveness"] for b in info["behaviors"] if b["controller"] == "tae"]
    want = [b["aggressiveness"] + info["curriculum_offset"] for b in encoded["behaviors"] if b["controller"] == "tae"]
    np.testing.assert_allclose(got, want, atol=1e-5)
    # an explicit behavior option wins; the same seed draws the same offsets
    _, info = wrapped.reset(options={"behavior": "encode"})
    assert info["curriculum_offset"] is None
    a, b = CurriculumWrapper(env, seed=[1, 2], progress=1.0), CurriculumWrapper(env, seed=[1, 2], progress=1.0)
    assert [a.reset(seed=0)[1]["curriculum_offset"] for _ in range(3)] == [
        b.reset(seed=0)[1]["curriculum_offset"] for _ in range(3)
    ]
    with pytest.raises(ValueError, match="progress"):
        wrapped.set_progress(float("nan"))
    env.close()


def test_curriculum_progress_through_env_method(tmp_path: Path) -> None:
    cfg = _config(tmp_path, curriculum=True, behavior="sweep", offset=0.5)
    venv = build_vec_env(cfg)
    venv.env_method("set_progress", 0.5)
    assert venv.env_method("get_max_offset") == [pytest.approx(0.75)]
    venv.reset()
    assert 0.0 <= venv.venv.reset_infos[0]["curriculum_offset"] <= 0.75  # VecMonitor keeps its own, empty copy
    venv.close()
