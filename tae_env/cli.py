"""The ``tae-stress`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from tae_env.config import json_dict_arg


def _print_stats(manifest: dict) -> None:
    """Print a dataset's statistics as a short markdown summary."""
    st = manifest["stats"]
    print(f"\nDataset: {manifest['source']}  (schema v{manifest['schema_version']}, {manifest['frequency_hz']} Hz)")
    print(f"windows: {st['windows']}  per split: {st['per_split_windows']}")
    print("\n| label | labelled windows |\n|---|---|")
    print(f"| time headway (steady following) | {st['headway_label_rate']:.1%} |")
    print(f"| intention (clear over 5 s) | {st['intention_label_rate']:.1%} |")
    bal = st["intention_balance"]
    counts = st["intention_counts"]
    print("\n| intention | windows | share of labelled |\n|---|---|---|")
    for name in ("keep", "left", "right"):
        print(f"| {name} | {counts[name]} | {bal[name]:.1%} |")
    if "headway_s" in st:
        h = st["headway_s"]
        print(
            f"\ntime headway labels (s): median {h['median']:.2f}, mean {h['mean']:.2f}, std {h['std']:.2f}, "
            f"5-95% [{h['p05']:.2f}, {h['p95']:.2f}], log-normal mu {h['lognormal_mu']:.3f} "
            f"sigma {h['lognormal_sigma']:.3f}"
        )
    prior = manifest.get("headway_prior")
    if prior:
        ln, ga, no = prior["lognormal"], prior["gamma"], prior["normal"]
        print(f"\nDesired-headway prior ({prior.get('source', '')}):")
        print("| fit | parameters | KL | SSE |\n|---|---|---|---|")
        print(f"| log-normal | mu {ln['mu']:.3f}, sigma {ln['sigma']:.3f} | {ln['kl']:.4f} | {ln['sse']:.4f} |")
        print(f"| gamma | shape {ga['shape']:.2f}, scale {ga['scale']:.3f} | {ga['kl']:.4f} | {ga['sse']:.4f} |")
        print(f"| normal | mean {no['mean']:.2f}, std {no['std']:.2f} | {no['kl']:.4f} | {no['sse']:.4f} |")


def _cmd_synth(args: argparse.Namespace) -> int:
    from generators.synth import SynthConfig, synthesize

    config = SynthConfig(
        scenes=args.scenes, seed=args.seed, scenario=args.scenario, duration_s=args.duration, stride_steps=args.stride
    )
    manifest = synthesize(
        args.out,
        config,
        workers=args.workers,
        resume=args.resume,
        progress=not args.quiet,
        prior_path=args.headway_prior,
    )
    _print_stats(manifest)
    print(f"\nwrote {args.out}/manifest.json")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from generators.real_data import import_dataset

    manifest = import_dataset(args.format, args.path, args.out, seed=args.seed, progress=not args.quiet)
    _print_stats(manifest)
    print(f"\nwrote {args.out}/manifest.json")
    return 0


def _cmd_stats(args: argparse.Namespace) -> int:
    from generators.dataset import load_manifest

    _print_stats(load_manifest(Path(args.dir)))
    return 0


def _cmd_fit_headway(args: argparse.Namespace) -> int:
    from generators.atomic_io import atomic_write_json
    from generators.headway_fit import fit_headways, plot_fits, read_headway_column

    headways = read_headway_column(args.path)
    fit = fit_headways(headways)
    fit["source"] = args.source or str(args.path)
    if args.out:
        atomic_write_json(Path(args.out), fit)
    if args.plot:
        print(f"wrote {plot_fits(headways, fit, args.plot)}", file=sys.stderr)
    print(json.dumps(fit, indent=2, sort_keys=True))
    return 0


def _cmd_train_generator(args: argparse.Namespace) -> int:
    import torch

    from generators.training import TrainConfig, train_generator

    torch.set_num_threads(args.threads)
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        seed=args.seed,
        diversity_epochs=min(args.diversity_epochs, args.epochs),
        polish_epochs=args.polish_epochs,
        teacher_forcing=args.teacher_forcing,
        diversity_weight=args.diversity_weight,
        diversity_remaining=args.diversity_remaining,
        diversity_agents=args.diversity_agents,
        diversity_decoder_only=args.diversity_decoder_only,
        lr_decay_epochs=min(args.lr_decay_epochs, args.epochs),
    )
    overrides = {
        "actor_channels": args.actor_channels,
        "lane_dim": args.lane_dim,
        "variant": args.variant,
        "decoder_headway_input": args.decoder_headway_input,
        "desired_speed_margin": args.desired_speed_margin,
        "braking_relax_s": args.braking_relax,
        "braking_urgency_power": args.braking_urgency,
    }
    meta = train_generator(
        args.data,
        args.out,
        config,
        overrides,
        resume=args.resume,
        progress=not args.quiet,
        max_train_windows=args.max_train_windows,
    )
    print(json.dumps({"checkpoint": str(args.out), "metrics": meta["metrics"]}, indent=2))
    return 0


def _cmd_eval_generator(args: argparse.Namespace) -> int:
    import tempfile

    import torch

    from generators import dataset as ds
    from generators.atomic_io import atomic_write_json
    from generators.checkpoint import load_checkpoint
    from generators.evaluation import evaluate, evaluate_real_pairs, markdown_table
    from generators.model_store import default_checkpoint_path

    torch.set_num_threads(args.threads)
    ckpt = args.ckpt or str(default_checkpoint_path())
    models = {"tae": load_checkpoint(ckpt)[0]}
    for name, path in (("tae_no_diversity", args.no_diversity), ("vanilla_aae", args.vanilla)):
        if path:
            models[name] = load_checkpoint(path)[0]
    arrays = ds.load_split(args.data, args.split)
    result = {
        "command": "tae-stress " + " ".join(sys.argv[1:]),
        "checkpoint": ckpt,
        "data": args.data,
        "split": args.split,
        **evaluate(models, arrays, seed=args.seed, max_windows=args.max_windows, dpgmm_repeats=args.dpgmm_repeats),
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


def _cmd_eval_agent(args: argparse.Namespace) -> int:
    from agents.evaluation import AgentEvalConfig, evaluate, markdown
    from generators.atomic_io import atomic_write_json

    behavior = None
    if args.behavior is not None:
        behavior = {"program": args.behavior}
        if args.offset is not None:
            behavior["offset"] = args.offset
        if args.intention is not None:
            behavior["intention"] = args.intention
    elif args.offset is not None or args.intention is not None:
        raise ValueError("--offset and --intention need --behavior sweep")
    env_config = json_dict_arg(args.env_config)
    config = AgentEvalConfig(
        policy=args.policy, env=args.env, behavior=behavior, episodes=args.episodes, seed=args.seed, config=env_config
    )
    result = evaluate(config, workers=args.workers, progress=not args.quiet)
    result["command"] = "tae-stress " + " ".join(sys.argv[1:])
    from tae_env import ENV_IDS

    if args.env in ENV_IDS:
        from generators.model_store import checkpoint_identity

        result["checkpoint"] = checkpoint_identity((env_config or {}).get("checkpoint"))
    print(markdown(result))
    if args.json:
        from generators.evaluation import json_safe

        atomic_write_json(Path(args.json), json_safe(result))  # a t interval of one episode is NaN -> null
        print(f"wrote {args.json}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from tae_env.demo import behavior_spec, demo_report, parse_values, run_demo

    behavior = behavior_spec(args.behavior, args.offset, args.intention, args.affected, parse_values(args.values))
    result = run_demo(
        env_id=args.env,
        behavior=behavior,
        ego=args.ego,
        vehicles=args.vehicles,
        duration=args.duration,
        seed=args.seed,
        show_plans=args.show_plans,
        video=args.video,
        fps=args.fps,
    )
    print(demo_report(result))
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    """Run the ``benchmarks`` module a ``bench`` subcommand was registered with (its ``run(args, command=...)``)."""
    args.benchmark.run(args, command="tae-stress " + " ".join(sys.argv[1:]))
    return 0


def _cmd_bench_throughput(args: argparse.Namespace) -> int:
    from benchmarks.throughput import run

    argv = ["--seconds", f"{args.seconds:g}", "--rounds", str(args.rounds), "--counts", *map(str, args.counts)]
    argv += ["--seed", str(args.seed)] + (["--json", args.json] if args.json else [])
    run(args, argv, command="tae-stress bench throughput " + " ".join(argv))
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from benchmarks.sweep import run

    try:
        run(args, command="tae-stress " + " ".join(sys.argv[1:]))
    except KeyboardInterrupt:
        print("tae-stress: interrupted; finished episodes are kept, rerun the same command to go on", file=sys.stderr)
        return 130
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``tae-stress`` (subcommands below)."""
    parser = argparse.ArgumentParser(
        prog="tae-stress",
        description="Stress-test driving planners and RL ego policies in highway-env traffic driven by TAE. "
        "In Python: `import tae_env; gym.make('TAE-Stress-v0')`. Try one episode with `tae-stress demo`. "
        "Datasets for TAE: `tae-stress data synth` (synthetic highway-env population calibrated on NGSIM) and "
        "`tae-stress data import` (NGSIM, highD, car-following pairs).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    data = sub.add_parser(
        "data",
        help="make, import and inspect TAE training datasets",
        description="Make, import and inspect TAE training datasets (one versioned format).",
    )
    dsub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    synth = dsub.add_parser(
        "synth",
        help="generate a synthetic naturalistic dataset with highway-env",
        description="Roll out highway-env scenes with a heterogeneous driver population (desired time headways "
        "from a log-normal fitted to NGSIM I-80), record every vehicle at 10 Hz and cut labelled windows "
        "(2 s history, 3 s future, 8 neighbours, lane graph). Prints label rates and headway statistics.",
    )
    synth.add_argument(
        "--out", required=True, help="output dataset directory (empty, or an interrupted job with --resume)"
    )
    synth.add_argument("--scenes", type=int, default=20, help="number of scenes, 60 s each (default 20)")
    synth.add_argument("--seed", type=int, default=0, help="root seed; same seed, same bytes (default 0)")
    synth.add_argument(
        "--scenario",
        choices=["highway", "merge", "mixed"],
        default="highway",
        help="road layout: highway, merge (on-ramp), or mixed (alternating) (default highway)",
    )
    synth.add_argument("--duration", type=float, default=60.0, help="recorded seconds per scene (default 60)")
    synth.add_argument(
        "--stride", type=int, default=5, help="frames between windows of one vehicle (default 5 = 0.5 s)"
    )
    synth.add_argument(
        "--workers", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default: min(2, CPUs))"
    )
    synth.add_argument("--resume", action="store_true", help="finish an interrupted job in --out")
    synth.add_argument(
        "--headway-prior",
        default=None,
        help="headway-prior JSON from `data fit-headway` (default: the bundled NGSIM I-80 fit)",
    )
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.set_defaults(func=_cmd_synth)

    imp = dsub.add_parser(
        "import",
        help="import real trajectories (NGSIM, highD, car-following pairs) into the dataset format",
        description="Convert real trajectory files into the dataset format: NGSIM 18- and 25-column layouts "
        "(feet to metres, 10 Hz, smoothing), highD recordings (tracks, tracksMeta, recordingMeta), and "
        "car-following pair CSVs or the tidy NGSIM pair table.",
    )
    imp.add_argument("--format", required=True, choices=["ngsim", "highd", "cf-pairs"], help="input layout")
    imp.add_argument("path", help="input file or directory")
    imp.add_argument("--out", required=True, help="output dataset directory")
    imp.add_argument("--seed", type=int, default=0, help="seed of the scene-to-split assignment (default 0)")
    imp.add_argument("--quiet", action="store_true", help="no progress bar")
    imp.set_defaults(func=_cmd_import)

    stats = dsub.add_parser("stats", help="print a dataset's label rates and headway statistics")
    stats.add_argument("dir", help="dataset directory")
    stats.set_defaults(func=_cmd_stats)

    fit = dsub.add_parser(
        "fit-headway",
        help="fit log-normal, gamma and normal distributions to observed time headways",
        description="Fit the desired-headway prior of the synthetic population from a table with a time_headway "
        "column (csv, csv.gz or parquet), reporting KL divergence and SSE of each fit against the histogram.",
    )
    fit.add_argument("path", help="table with a time_headway column (s)")
    fit.add_argument("--out", help="write the fit as JSON here")
    fit.add_argument("--source", help="description of the data, stored in the JSON")
    fit.add_argument("--plot", help="also draw the histogram and the three fits to this PNG")
    fit.set_defaults(func=_cmd_fit_headway)

    tg = sub.add_parser(
        "train-generator",
        help="train TAE on a dataset (Algorithm 1 of the paper)",
        description="Train TAE: adversarial, discrimination, semi-supervised and prediction phases per mini-batch "
        "with the paper's learning rates, then a diversity stage. Writes a safetensors checkpoint with JSON "
        "metadata; the training state is saved every epoch so --resume continues an interrupted run exactly. "
        "The bundled checkpoint's recipe: --epochs 8 --diversity-epochs 2 --lr-decay-epochs 2 --seed 0 --threads 1 "
        "--decoder-headway-input --desired-speed-margin 5 --teacher-forcing 0.5 --braking-urgency 1 "
        "--diversity-weight 0.03 --diversity-agents labelled (on `data synth --scenes 40 --seed 0 --scenario mixed`).",
    )
    tg.add_argument("--data", required=True, help="dataset directory (from `tae-stress data synth` or `data import`)")
    tg.add_argument("--out", required=True, help="checkpoint file to write (.safetensors)")
    tg.add_argument("--epochs", type=int, default=30, help="epochs (default 30, as the paper)")
    tg.add_argument("--diversity-epochs", type=int, default=5, help="final epochs with the diversity loss (default 5)")
    tg.add_argument(
        "--polish-epochs",
        type=int,
        default=0,
        help="final epochs after the diversity stage with the diversity loss off again (default 0)",
    )
    tg.add_argument("--batch-size", type=int, default=32, help="mini-batch size (default 32, as the paper)")
    tg.add_argument("--diversity-weight", type=float, default=1.0, help="weight of the diversity loss (default 1)")
    tg.add_argument(
        "--diversity-remaining",
        choices=["encoded", "prior"],
        default="encoded",
        help="remaining latent of the five edited behaviors in the diversity loss: the encoded one (prediction "
        "modes) or prior samples (as generation draws them); default encoded",
    )
    tg.add_argument(
        "--diversity-agents",
        choices=["all", "leader", "labelled"],
        default="all",
        help="windows whose six behaviors the diversity loss spreads: all, those with a leader (where a headway "
        "edit can act) or those with a headway label (steady following); default all",
    )
    tg.add_argument(
        "--diversity-decoder-only",
        action="store_true",
        help="the diversity loss moves only the decoder, not the feature extractor and encoder (default: all)",
    )
    tg.add_argument(
        "--lr-decay-epochs",
        type=int,
        default=0,
        help="final epochs over which all learning rates decay to zero on a cosine (default 0: constant)",
    )
    tg.add_argument(
        "--teacher-forcing",
        type=float,
        default=1.0,
        help="share of labelled windows decoded with their labels instead of the encoder's behavior latents "
        "(default 1; the rest teach the decoder to predict from what the encoder infers)",
    )
    tg.add_argument("--seed", type=int, default=0, help="seed of initialization, shuffling and prior samples")
    tg.add_argument(
        "--variant",
        choices=["tae", "vanilla"],
        default="tae",
        help="tae, or vanilla (the baseline AAE: one Gaussian latent, no semi-supervision)",
    )
    tg.add_argument("--actor-channels", type=int, default=32, help="channels of the history CNN (default 32)")
    tg.add_argument("--lane-dim", type=int, default=32, help="lane-node feature size (default 32)")
    tg.add_argument(
        "--decoder-headway-input",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="let the decoder's layers also see the aggressiveness score, not only the rollout's headway (default "
        "off; the bundled checkpoint's recipe turns it on, see the README)",
    )
    tg.add_argument(
        "--desired-speed-margin",
        type=float,
        default=0.0,
        help="centre of the decoded desired speed above the present speed, m/s (default 0; the decoder moves it by "
        "up to +-5)",
    )
    tg.add_argument(
        "--braking-relax",
        type=float,
        default=0.0,
        help="longest relaxation time of the car-following rollout when slowing down, s (default 0: the decoded "
        "one either way; else 0.3 to 5)",
    )
    tg.add_argument(
        "--braking-urgency",
        type=float,
        default=0.0,
        metavar="P",
        help="slowing down, the rollout's relaxation time is multiplied by (target speed / speed)^P: gentle when a "
        "little too fast, prompt when far too fast for the gap (default 0: off; else up to 4)",
    )
    tg.add_argument("--max-train-windows", type=int, default=None, help="use only the first N training windows")
    tg.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="torch CPU threads")
    tg.add_argument("--resume", action="store_true", help="continue an interrupted run with the same settings")
    tg.add_argument("--quiet", action="store_true", help="no progress output")
    tg.set_defaults(func=_cmd_train_generator)

    ev = sub.add_parser(
        "eval-generator",
        help="evaluate a TAE checkpoint against baselines on a dataset's test split",
        description="Prediction (ADE/FDE, minADE/minFDE over 6 modes), behavior prediction (intention accuracy, "
        "aggressiveness MSE), DPGMM generation diversity, controllability, against constant velocity and, if "
        "given, a vanilla AAE and TAE without the diversity loss. Prints a markdown table and writes JSON.",
    )
    ev.add_argument("--data", required=True, help="dataset directory")
    ev.add_argument("--ckpt", help="TAE checkpoint (default: the bundled one)")
    ev.add_argument("--vanilla", help="vanilla AAE checkpoint (train-generator --variant vanilla)")
    ev.add_argument("--no-diversity", help="TAE checkpoint trained with --diversity-epochs 0")
    ev.add_argument("--split", default="test", choices=["train", "val", "test"], help="split (default test)")
    ev.add_argument("--ngsim-pairs", help="folder of NGSIM car-following pairs (with test/) for the real-data check")
    ev.add_argument("--max-windows", type=int, default=None, help="evaluate only the first N windows")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument(
        "--dpgmm-repeats",
        type=int,
        default=1,
        help="also fit each model's DPGMM with this many seeds (seed, seed + 1, ...) to show the spread (default 1)",
    )
    ev.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1), help="torch CPU threads")
    ev.add_argument("--json", help="write the results here")
    ev.set_defaults(func=_cmd_eval_generator)

    ea = sub.add_parser(
        "eval-agent",
        help="evaluate an ego policy over fixed seeds (collision, at-fault and risky rates with 95%% intervals)",
        description="Run an ego policy for N episodes on seeds S ... S+N-1 (the same seeds for every policy "
        "compared) and report the collision, at-fault and risky (min distance < 0.5 m) rates with Wilson 95% "
        "intervals, and mean speed and distance travelled with t intervals. Prints a markdown row, writes JSON "
        "with every episode.",
    )
    ea.add_argument("--policy", required=True, help="idm, keep-lane, behavior-aware, or the path of an SB3 .zip")
    ea.add_argument("--env", default="TAE-Stress-v0", help="TAE-Stress-v0, TAE-Stress-Merge-v0 or a highway-env id")
    ea.add_argument(
        "--behavior", choices=["sample", "encode", "sweep"], default=None, help="behavior program (TAE-Stress envs)"
    )
    ea.add_argument("--offset", type=float, default=None, help="sweep: aggressiveness offset in prior sigma")
    ea.add_argument("--intention", choices=["keep", "left", "right"], default=None, help="sweep: forced intention")
    ea.add_argument("--episodes", type=int, default=100, help="episodes (default 100)")
    ea.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    ea.add_argument("--env-config", default=None, help="extra env config as JSON, e.g. '{\"idm_share\": 1.0}'")
    ea.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ea.add_argument("--json", help="write the results here")
    ea.add_argument("--quiet", action="store_true", help="no progress bar")
    ea.set_defaults(func=_cmd_eval_agent)

    from agents.training import add_parser as add_train_agent

    add_train_agent(sub)

    from agents.adversary import add_parser as add_train_adversary

    add_train_adversary(sub)

    demo = sub.add_parser(
        "demo",
        help="run one episode of a TAE-Stress env and print its metrics (optionally write a video)",
        description="Run ONE episode of TAE-Stress-v0 (or TAE-Stress-Merge-v0) with a chosen behavior program for "
        "the background vehicles and a simple ego, then print the final step's episode metrics as a markdown table "
        "and a summary of the behaviors (vehicles per controller and intention, aggressiveness range). With "
        "--video, frames are rendered every step and written as a GIF (Pillow) or MP4 (imageio).",
    )
    demo.add_argument("--env", default="TAE-Stress-v0", help="env id: TAE-Stress-v0 or TAE-Stress-Merge-v0")
    demo.add_argument(
        "--behavior",
        choices=["sample", "encode", "sweep", "fixed"],
        default="sample",
        help="behavior program: sample (prior draws), encode (TAE's most likely values), sweep (encoded plus "
        "--offset and an optional --intention) or fixed (explicit per-vehicle values from --values JSON) "
        "(default sample)",
    )
    demo.add_argument(
        "--offset", type=float, default=None, help="sweep only: aggressiveness offset in prior sigma (+ = bolder)"
    )
    demo.add_argument(
        "--intention", choices=["keep", "left", "right"], default=None, help="sweep only: force this intention"
    )
    demo.add_argument(
        "--values",
        default=None,
        help="fixed only: JSON list (or a .json file) of per-vehicle dicts, nearest to the ego first, e.g. "
        '\'[{"aggressiveness": 2, "intention": "left"}]\' or \'[{"headway_s": 0.8, "intention": "keep"}]\'',
    )
    demo.add_argument(
        "--affected", default="all", help="'all' or K: the program applies to the K TAE vehicles nearest the ego"
    )
    demo.add_argument("--vehicles", type=int, default=None, help="background vehicles (default: the env's, 50 / 10)")
    demo.add_argument("--duration", type=float, default=None, help="episode length in s (default: the env's, 40 / 20)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the episode and the random ego (default 0)")
    demo.add_argument(
        "--ego",
        choices=["idm", "keep", "random"],
        default="idm",
        help="idm: highway-env's IDM vehicle drives the ego; keep: IDLE meta action every step; random: seeded "
        "random meta actions (default idm)",
    )
    demo.add_argument("--show-plans", action="store_true", help="draw the TAE plans in the video frames")
    demo.add_argument("--video", default=None, help="write the episode as out.gif (Pillow) or out.mp4 (imageio)")
    demo.add_argument(
        "--fps", type=float, default=None, help="video frames per second (default: the policy frequency, real time)"
    )
    demo.set_defaults(func=_cmd_demo)

    from benchmarks.sweep import __doc__ as sweep_doc
    from benchmarks.sweep import add_arguments as add_sweep_arguments

    sw = sub.add_parser(
        "sweep",
        help="the aggressiveness-sweep benchmark: an ego's collision and risky rates from -3 to +1.5 sigma",
        description=" ".join(p.replace("``", "").replace("\n", " ") for p in sweep_doc.split("\n\n")[:4]),
    )
    add_sweep_arguments(sw)
    sw.set_defaults(func=_cmd_sweep)

    bench = sub.add_parser(
        "bench",
        help="benchmarks of the envs",
        description="Benchmarks of the TAE-Stress envs (results as JSON with the command and the machine).",
    )
    bsub = bench.add_subparsers(dest="bench_command", metavar="BENCH_COMMAND", required=True)
    from benchmarks.throughput import __doc__ as throughput_doc
    from benchmarks.throughput import add_arguments as add_throughput_arguments

    tp = bsub.add_parser(
        "throughput",
        help="env steps/s of TAE-Stress-v0 against highway-v0 and highway-fast-v0",
        description=throughput_doc.replace("``", "").split("\n\n")[0].replace("\n", " ")
        + " "
        + throughput_doc.replace("``", "").split("\n\n")[1].replace("\n", " "),
    )
    add_throughput_arguments(tp)
    tp.set_defaults(func=_cmd_bench_throughput)

    import benchmarks.diversity
    import benchmarks.importance

    for name, module, help_text, paragraphs in (
        (
            "importance",
            benchmarks.importance,
            "importance-sampled naturalistic collision rate against naive Monte Carlo",
            3,
        ),
        (
            "diversity",
            benchmarks.diversity,
            "closed-loop generation diversity: DPGMM clusters of realized 3 s trajectories, TAE against IDM traffic",
            2,
        ),
    ):
        doc = module.__doc__.split("\n\n")[:paragraphs]
        bp = bsub.add_parser(
            name, help=help_text, description=" ".join(p.replace("``", "").replace("\n", " ") for p in doc)
        )
        module.add_arguments(bp)
        bp.set_defaults(func=_cmd_benchmark, benchmark=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tae-stress`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"tae-stress: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tae-stress: interrupted; finished work is kept, rerun with --resume to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
