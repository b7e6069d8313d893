"""The ``tae-stress train-generator`` and ``eval-generator`` subcommands.

train-generator's options that set :class:`generators.training.TrainConfig` and :class:`generators.tae_config.TAEConfig`
are declared once, on those dataclasses' fields (:mod:`generators.field_options`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from generators.errors import BadInput, user_input
from generators.field_options import add_options, option_values

#: train-generator's TrainConfig options in the order ``--help`` lists them (TAEConfig's follow in field order).
TRAIN_OPTION_ORDER = (
    "epochs",
    "diversity_epochs",
    "polish_epochs",
    "batch_size",
    "diversity_weight",
    "diversity_remaining",
    "diversity_agents",
    "diversity_decoder_only",
    "lr_decay_epochs",
    "teacher_forcing",
    "intention_cue_dropout",
    "lane_change_pred_weight",
    "intention_weights",
    "lr_semi",
    "seed",
    "lane_change_decision",
    "select",
)


def _cmd_train_generator(args: argparse.Namespace) -> int:
    import torch

    from generators.tae import TAEConfig
    from generators.training import TrainConfig, train_generator

    torch.set_num_threads(args.threads)
    values = option_values(args, TrainConfig)
    for name in ("diversity_epochs", "lr_decay_epochs"):  # at most every epoch
        values[name] = min(values[name], values["epochs"])
    overrides = option_values(args, TAEConfig)
    with user_input():
        config = TrainConfig(**values)
        TAEConfig(**overrides)  # checks the model options before any work
    meta = train_generator(
        args.data,
        args.out,
        config,
        overrides,
        resume=args.resume,
        progress=not args.quiet,
        max_train_windows=args.max_train_windows,
    )
    print(
        json.dumps({"checkpoint": str(args.out), "selection": meta["selection"], "metrics": meta["metrics"]}, indent=2)
    )
    return 0


def _cmd_eval_generator(args: argparse.Namespace) -> int:
    import tempfile

    import torch

    from generators import dataset as ds
    from generators.atomic_io import atomic_write_json
    from generators.checkpoint import load_checkpoint
    from generators.evaluation import evaluate, evaluate_real_pairs, markdown_table
    from generators.lane_change_decision import decision_of
    from generators.model_store import default_checkpoint_path

    torch.set_num_threads(args.threads)
    ckpt = args.ckpt or str(default_checkpoint_path())
    tae_model, tae_meta = load_checkpoint(ckpt)
    models = {"tae": tae_model}
    for name, path in (("tae_no_diversity", args.no_diversity), ("vanilla_aae", args.vanilla)):
        if path:
            models[name] = load_checkpoint(path)[0]
    if args.baseline_split == args.split:
        raise BadInput(
            f"--baseline-split {args.baseline_split} is the reported split; the lateral-velocity baseline's "
            "threshold must be chosen on another one: pass --baseline-split train or val"
        )
    arrays = ds.load_split(args.data, args.split)
    fit = ds.load_split(args.data, args.baseline_split)
    result = {
        "command": "tae-stress " + " ".join(sys.argv[1:]),
        "checkpoint": ckpt,
        "data": args.data,
        "split": args.split,
        **evaluate(
            models,
            arrays,
            seed=args.seed,
            max_windows=args.max_windows,
            dpgmm_repeats=args.dpgmm_repeats,
            baseline_fit=fit,
            baseline_fit_split=args.baseline_split,
            maneuvers=ds.load_manifest(Path(args.data)).get("maneuvers"),
            decisions={"tae": decision_of(tae_meta)},
        ),
    }
    if args.ngsim_pairs:
        with tempfile.TemporaryDirectory() as tmp:
            result["real_data"] = evaluate_real_pairs(models["tae"], args.ngsim_pairs, f"{tmp}/pairs")
    print(markdown_table(result))
    if "real_data" in result:
        r = result["real_data"]
        print(
            f"\nNGSIM I-80 pairs, test split ({r['windows']} windows, longitudinal): TAE ADE {r['tae']['ade_m']:.2f} "
            f"FDE {r['tae']['fde_m']:.2f} m; constant velocity ADE {r['constant_velocity']['ade_m']:.2f} "
            f"FDE {r['constant_velocity']['fde_m']:.2f} m"
        )
    if args.json:
        atomic_write_json(Path(args.json), result)
        print(f"\nwrote {args.json}")
    return 0


def add_train_generator_arguments(parser: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress train-generator`` in ``parser`` and add its options (it sets ``func``)."""
    from generators.tae import TAEConfig
    from generators.training import TrainConfig

    parser.description = (
        "Train TAE: adversarial, discrimination, semi-supervised and prediction phases per mini-batch "
        "with the paper's learning rates, then a diversity stage. Writes a safetensors checkpoint with JSON "
        "metadata; the training state is saved every epoch so --resume continues an interrupted run exactly. "
        "The bundled checkpoint's recipe: --epochs 8 --diversity-epochs 2 --lr-decay-epochs 2 --seed 0 --threads 1 "
        "--decoder-headway-input --desired-speed-margin 5 --teacher-forcing 0.5 --braking-urgency 1 "
        "--diversity-weight 0.03 --diversity-agents labelled (on `data synth --scenes 40 --seed 0 --scenario mixed`)."
    )
    parser.add_argument(
        "--data", required=True, help="dataset directory (from `tae-stress data synth` or `data import`)"
    )
    parser.add_argument("--out", required=True, help="checkpoint file to write (.safetensors)")
    add_options(parser, TrainConfig, TRAIN_OPTION_ORDER)
    add_options(parser, TAEConfig)
    parser.add_argument("--max-train-windows", type=int, default=None, help="use only the first N training windows")
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="torch CPU threads")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run with the same settings")
    parser.add_argument("--quiet", action="store_true", help="no progress output")
    parser.set_defaults(func=_cmd_train_generator)


def add_eval_generator_arguments(parser: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress eval-generator`` in ``parser`` and add its options (it sets ``func``)."""
    parser.description = (
        "Prediction (ADE/FDE, minADE/minFDE over 6 modes), behavior prediction (intention accuracy, balanced "
        "accuracy, per-class recall/precision, confusion matrix; aggressiveness MSE), DPGMM generation diversity, "
        "controllability and the knob's open-loop authority per offset (commanded vs realized 3 s headway, "
        "lane-change probability, accepted gaps), against constant velocity, majority-class and lateral-velocity "
        "intention baselines and, if given, a vanilla AAE and TAE without the diversity loss. Prints markdown "
        "tables and writes JSON. Compare and choose models on the val split (the default); the test split is for "
        "the chosen model, reported once (--split test)."
    )
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument("--ckpt", help="TAE checkpoint (default: the bundled one)")
    parser.add_argument("--vanilla", help="vanilla AAE checkpoint (train-generator --variant vanilla)")
    parser.add_argument("--no-diversity", help="TAE checkpoint trained with --diversity-epochs 0")
    parser.add_argument(
        "--split",
        default="val",
        choices=["train", "val", "test"],
        help="split to report (default val, for choosing models and settings); the test split is for the chosen "
        "model, reported once: pass --split test explicitly",
    )
    parser.add_argument(
        "--baseline-split",
        default="train",
        choices=["train", "val"],
        help="split on which the lateral-velocity intention baseline's threshold is chosen; must differ from "
        "--split (default train)",
    )
    parser.add_argument(
        "--ngsim-pairs", help="folder of NGSIM car-following pairs (with test/) for the real-data check"
    )
    parser.add_argument("--max-windows", type=int, default=None, help="evaluate only the first N windows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--dpgmm-repeats",
        type=int,
        default=1,
        help="also fit each model's DPGMM with this many seeds (seed, seed + 1, ...) to show the spread (default 1)",
    )
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="torch CPU threads")
    parser.add_argument("--json", help="write the results here")
    parser.set_defaults(func=_cmd_eval_generator)
