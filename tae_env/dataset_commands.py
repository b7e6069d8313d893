"""The ``tae-stress data`` subcommands: make, import and inspect TAE training datasets."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from generators.labels import INTENTIONS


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
    for name in INTENTIONS:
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


def add_data_arguments(data: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress data`` in ``data`` and add its subcommands (each sets ``func``)."""
    data.description = "Make, import and inspect TAE training datasets (one versioned format)."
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
