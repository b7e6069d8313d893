"""The tae-stress command line."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tae_env.cli import main


def test_help_lists_subcommands():
    out = subprocess.run([sys.executable, "-m", "tae_env.cli", "data", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for name in ("synth", "import", "stats", "fit-headway"):
        assert name in out.stdout


def test_synth_then_stats(tmp_path, capsys):
    out = tmp_path / "d"
    assert main(["data", "synth", "--out", str(out), "--scenes", "1", "--duration", "6", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "time headway (steady following)" in text and "log-normal" in text
    assert main(["data", "stats", str(out)]) == 0
    assert "intention" in capsys.readouterr().out


def test_errors_are_reported_without_traceback(tmp_path, capsys):
    assert main(["data", "synth", "--out", str(tmp_path / "x"), "--scenes", "0", "--quiet"]) == 2
    assert "scenes must be an integer >= 1" in capsys.readouterr().err
    assert main(["data", "stats", str(tmp_path)]) == 2
    assert "manifest.json is missing" in capsys.readouterr().err


def test_fit_headway_writes_json_and_plot(tmp_path, capsys):
    import json

    import numpy as np

    rng = np.random.default_rng(0)
    table = tmp_path / "h.csv"
    table.write_text("time_headway\n" + "\n".join(f"{v:.3f}" for v in np.exp(rng.normal(0.8, 0.3, 500))) + "\n")
    out, png = tmp_path / "prior.json", tmp_path / "fits.png"
    assert main(["data", "fit-headway", str(table), "--out", str(out), "--plot", str(png)]) == 0
    fit = json.loads(out.read_text())
    assert fit["best"] in ("lognormal", "gamma") and fit["n"] == 500
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "command",
    [
        [],
        ["data"],
        ["data", "synth"],
        ["train-generator"],
        ["eval-generator"],
        ["eval-agent"],
        ["train-agent"],
        ["train-adversary"],
        ["demo"],
        ["sweep"],
        ["bench", "throughput"],
        ["bench", "importance"],
        ["bench", "diversity"],
    ],
)
def test_every_help_page_renders(command, capsys):
    from tae_env.cli import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: tae-stress" in capsys.readouterr().out


def _train_tiny(tmp_path, tiny_dataset, *flags):
    """Train on 64 windows of the tiny dataset with ``flags``; returns (model, metadata) of the checkpoint."""
    from generators.checkpoint import load_checkpoint

    root, _ = tiny_dataset
    out = tmp_path / "tae.safetensors"
    args = ["train-generator", "--data", str(root), "--out", str(out), "--max-train-windows", "64"]
    assert main([*args, "--threads", "1", "--quiet", *flags]) == 0
    return load_checkpoint(out)


@pytest.mark.parametrize("flag", ["--decoder-headway-input", "--no-decoder-headway-input"])
def test_train_generator_picks_the_decoder(tmp_path, tiny_dataset, flag):
    model, meta = _train_tiny(tmp_path, tiny_dataset, "--epochs", "1", "--diversity-epochs", "0", flag)
    assert model.cfg.decoder_headway_input is (flag == "--decoder-headway-input")
    assert meta["config"]["decoder_headway_input"] is model.cfg.decoder_headway_input


def test_train_generator_records_the_margin_teacher_forcing_and_polish(tmp_path, tiny_dataset):
    schedule = ["--epochs", "2", "--diversity-epochs", "1", "--polish-epochs", "1"]
    model, meta = _train_tiny(
        tmp_path,
        tiny_dataset,
        *schedule,
        "--desired-speed-margin",
        "2.5",
        "--teacher-forcing",
        "0.5",
        "--braking-relax",
        "0.9",
        "--braking-urgency",
        "2",
    )
    assert model.cfg.desired_speed_margin == 2.5 == meta["config"]["desired_speed_margin"]
    assert model.cfg.braking_relax_s == 0.9 == meta["config"]["braking_relax_s"]
    assert model.cfg.braking_urgency_power == 2.0 == meta["config"]["braking_urgency_power"]
    assert meta["train_config"]["teacher_forcing"] == 0.5 and meta["train_config"]["polish_epochs"] == 1


def test_train_generator_records_where_the_diversity_loss_acts(tmp_path, tiny_dataset):
    flags = ["--epochs", "1", "--diversity-epochs", "1", "--diversity-agents", "leader", "--diversity-decoder-only"]
    _, meta = _train_tiny(tmp_path, tiny_dataset, *flags)
    assert meta["train_config"]["diversity_agents"] == "leader" and meta["train_config"]["diversity_decoder_only"]


def test_top_level_help_loads_neither_torch_nor_sb3():
    """Building the parser and printing ``tae-stress --help`` import no subcommand's module."""
    code = (
        "import contextlib, io, sys\n"
        "from tae_env.cli import build_parser, main\n"
        "build_parser()\n"
        "with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        "    main(['--help'])\n"
        "assert 'train-generator' in out.getvalue()\n"
        "print(sorted(m for m in ('torch', 'stable_baselines3', 'agents.training', 'benchmarks.sweep') "
        "if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_subcommand_parser_is_built_when_used():
    from tae_env.cli import LazyParser, build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["eval-agent"]
    assert isinstance(sub, LazyParser)
    args = parser.parse_args(["eval-agent", "--policy", "idm", "--episodes", "3"])
    assert args.policy == "idm" and args.episodes == 3 and args.func.__name__ == "_cmd_eval_agent"


def test_train_generator_options_come_from_the_config_fields():
    from generators.field_options import option_values
    from generators.tae import TAEConfig
    from generators.training import TrainConfig
    from tae_env.cli import build_parser

    args = build_parser().parse_args(["train-generator", "--data", "d", "--out", "o", "--braking-urgency", "2"])
    assert TrainConfig(**option_values(args, TrainConfig)) == TrainConfig()
    model = option_values(args, TAEConfig)
    assert model == {**{k: getattr(TAEConfig(), k) for k in model}, "braking_urgency_power": 2.0}
    assert set(model) == {
        "variant",
        "actor_channels",
        "lane_dim",
        "decoder_headway_input",
        "desired_speed_margin",
        "braking_relax_s",
        "braking_urgency_power",
        "velocity_difference",
        "intention_headway_input",
        "lane_kinematics_input",
        "relax_headway_ratio",
        "approach_speed_mps",
        "kinematic_sampling",
        "refiner",
        "cut_in_braking_mps2",
    }


def test_bad_flag_value_exits_2_and_internal_error_keeps_its_traceback(tmp_path, capsys, monkeypatch):
    assert main(["data", "synth", "--out", str(tmp_path / "d"), "--duration", "1", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tae-stress: error: ") and "duration_s must be within [5, 3600] s, got 1.0" in err
    assert not (tmp_path / "d").exists()

    import generators.dataset

    def broken(root):
        raise ValueError("an internal bug")

    monkeypatch.setattr(generators.dataset, "load_manifest", broken)
    with pytest.raises(ValueError, match="an internal bug"):
        main(["data", "stats", str(tmp_path)])


def test_internal_error_prints_a_traceback(tmp_path):
    code = (
        "import sys, generators.dataset\n"
        "from tae_env.cli import main\n"
        "def broken(root):\n"
        "    raise ValueError('an internal bug')\n"
        "generators.dataset.load_manifest = broken\n"
        f"sys.exit(main(['data', 'stats', {str(tmp_path)!r}]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 1 and "Traceback" in out.stderr and "an internal bug" in out.stderr


#: A bad flag value of a subcommand and (a part of) the message it exits 2 with, before any work is done.
BAD_FLAGS = {
    "sweep": (["sweep", "--switch-affected", "some"], "--switch-affected must be 'all' or an integer K >= 1"),
    "eval-agent": (["eval-agent", "--policy", "idm", "--episodes", "1", "--workers", "0"], "workers must be"),
    "data import": (["data", "import", "--format", "ngsim", "{tmp}/missing.csv", "--out", "{tmp}/d"], "does not exist"),
    "demo": (["demo", "--affected", "some"], "--affected 'some': expected 'all' or an integer k >= 0"),
    "bench throughput": (["bench", "throughput", "--rounds", "0"], "--rounds 0: expected an integer >= 1"),
    "train-adversary": (
        ["train-adversary", "--out", "{tmp}/adv", "--reward-weights", '{"bravery": 1}'],
        "unknown reward weights ['bravery']",
    ),
    "train-agent": (["train-agent", "--out", "{tmp}/file.txt", "--timesteps", "8"], "is a file; give a directory"),
}


@pytest.mark.parametrize("command", sorted(BAD_FLAGS))
def test_a_bad_flag_value_exits_2_with_its_message(command, tmp_path, capsys):
    argv, message = BAD_FLAGS[command]
    (tmp_path / "file.txt").write_text("not a run directory")
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tae-stress: error: ") and message in err
    assert "Traceback" not in err


#: A subcommand, its (valid) arguments and the module function it calls, which is made to fail with a bug.
INTERNAL_ERRORS = {
    "sweep": (["sweep", "--out", "{tmp}/sweep"], "benchmarks.sweep", "run_sweep"),
    "eval-agent": (["eval-agent", "--policy", "idm", "--episodes", "1"], "agents.evaluation", "evaluate"),
    "data import": (
        ["data", "import", "--format", "ngsim", "{tmp}/missing.csv", "--out", "{tmp}/d"],
        "generators.real_data",
        "import_dataset",
    ),
    "demo": (["demo"], "tae_env.demo", "run_demo"),
    "bench throughput": (["bench", "throughput", "--rounds", "1"], "benchmarks.throughput", "measure_throughput"),
}


@pytest.mark.parametrize("command", sorted(INTERNAL_ERRORS))
def test_an_internal_value_error_propagates(command, tmp_path, monkeypatch):
    import importlib

    argv, module, function = INTERNAL_ERRORS[command]

    def broken(*args, **kwargs):
        raise ValueError("an internal bug")

    monkeypatch.setattr(importlib.import_module(module), function, broken)
    with pytest.raises(ValueError, match="an internal bug"):
        main([a.replace("{tmp}", str(tmp_path)) for a in argv])
