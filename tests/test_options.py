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
