"""Options declared on config fields parse to the same configs as the configs built by hand."""

from __future__ import annotations

import argparse

import pytest

from generators.errors import BadInput


def _parse(add_arguments, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(argv)


def test_sweep_options_parse_to_the_config_built_by_hand():
    from benchmarks.sweep import SweepConfig, add_arguments, config_from_args

    argv = '--policy keep-lane --env TAE-Stress-Merge-v0 --env-config {"duration":5} --episodes 7 --seed 3'
    argv += " --offsets 1 -1 --no-intention-switch --switch-intention right --switch-affected 2 --out o --quiet"
    config = config_from_args(_parse(add_arguments, argv.split()))
    assert config == SweepConfig(
        policy="keep-lane",
        env="TAE-Stress-Merge-v0",
        env_config={"duration": 5},
        episodes=7,
        seed=3,
        offsets=(-1.0, 1.0),
        intention_switch=False,
        switch_intention="right",
        switch_affected=2,
    )
    assert config_from_args(_parse(add_arguments, [])) == SweepConfig()


def test_sweep_switch_affected_rejects_text_naming_the_flag():
    from benchmarks.sweep import add_arguments, config_from_args

    with pytest.raises(BadInput, match="--switch-affected must be 'all' or an integer"):
        config_from_args(_parse(add_arguments, ["--switch-affected", "some"]))


def test_train_agent_options_parse_to_the_config_built_by_hand(tmp_path):
    from agents.training_config import FLAGS, TrainAgentConfig, add_arguments, config_from_args

    env_config = tmp_path / "env.json"
    env_config.write_text('{"duration": 20}')
    argv = [
        *("--algo", "dqn", "--env", "TAE-Stress-Merge-v0", "--behavior", "sweep", "--offset", "0.5"),
        *("--vehicles", "12", "--timesteps", "500", "--n-envs", "2", "--seed", "4", "--out", str(tmp_path / "run")),
        *("--eval-freq", "100", "--eval-episodes", "3", "--checkpoint-freq", "0", "--curriculum"),
        *("--env-config", str(env_config), "--device", "auto", "--resume", "--quiet"),
    ]
    assert config_from_args(_parse(add_arguments, argv)) == TrainAgentConfig(
        out=str(tmp_path / "run"),
        algo="dqn",
        env_id="TAE-Stress-Merge-v0",
        behavior="sweep",
        offset=0.5,
        vehicles=12,
        timesteps=500,
        n_envs=2,
        seed=4,
        eval_freq=100,
        eval_episodes=3,
        checkpoint_freq=0,
        curriculum=True,
        resume=True,
        quiet=True,
        device="auto",
        config={"duration": 20},
    )
    assert config_from_args(_parse(add_arguments, ["--out", "r"])) == TrainAgentConfig(out="r")
    assert (FLAGS["env_id"], FLAGS["config"], FLAGS["n_envs"]) == ("--env", "--env-config", "--n-envs")


def test_train_agent_requires_out():
    from agents.training_config import add_arguments

    with pytest.raises(SystemExit):
        _parse(add_arguments, [])


def test_train_adversary_options_parse_to_the_config_built_by_hand():
    from agents.adversary_config import AdversaryTrainConfig, add_arguments, config_from_args
    from tae_env.multi_agent import RewardWeights

    argv = [
        *("--ego", "keep-lane", "--timesteps", "64", "--k", "2", "--seed", "5", "--out", "adv", "--n-envs", "3"),
        *("--n-steps", "16", "--env", "TAE-Stress-Merge-v0", "--env-config", '{"vehicles_count": 20}'),
        *("--realism-weight", "0.25", "--reward-weights", '{"proximity": 0.05}', "--log-every", "0", "--quiet"),
    ]
    assert config_from_args(_parse(add_arguments, argv)) == AdversaryTrainConfig(
        out="adv",
        ego="keep-lane",
        timesteps=64,
        k=2,
        seed=5,
        n_envs=3,
        n_steps=16,
        env_id="TAE-Stress-Merge-v0",
        config={"vehicles_count": 20},
        reward_weights={"proximity": 0.05, "realism": 0.25},
        log_every=0,
        quiet=True,
    )
    defaults = config_from_args(_parse(add_arguments, ["--out", "adv"]))
    assert defaults == AdversaryTrainConfig(out="adv", reward_weights={"realism": RewardWeights().realism})


def test_train_adversary_reward_weights_error_names_the_flag():
    from agents.adversary_config import add_arguments, config_from_args

    with pytest.raises(BadInput, match="--reward-weights must be a JSON dict"):
        config_from_args(_parse(add_arguments, ["--out", "adv", "--reward-weights", "[1]"]))
