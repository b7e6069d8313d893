"""The ``tae-stress`` command line: a thin dispatcher above every layer.

Building the top-level parser imports no subcommand's module: each subcommand's arguments are added by its builder
(``"module:function"`` or a function here) only when that subcommand is parsed or its ``--help`` is asked, so
``tae-stress --help`` loads neither torch nor stable-baselines3. Bad input (:class:`generators.errors.BadInput`) exits
with status 2 and its message; any other exception shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from pathlib import Path

from generators.errors import BadInput, user_input
from generators.labels import INTENTIONS
from tae_env.config import json_dict_arg

Builder = Callable[[argparse.ArgumentParser], object] | str


def resolve(target: Callable | str) -> Callable:
    """``target`` itself, or the function that ``"module:function"`` names (importing the module now)."""
    if isinstance(target, str):
        module, _, function = target.partition(":")
        return getattr(importlib.import_module(module), function)
    return target


class LazyParser(argparse.ArgumentParser):
    """An argument parser whose arguments ``build(parser)`` adds on first use (parsing, usage or help).

    ``build`` is a function or ``"module:function"``, imported then.
    """

    def __init__(self, *args, build: Builder | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._build = build

    def ensure_built(self) -> LazyParser:
        """Add the arguments now if they are not there yet; returns the parser."""
        build, self._build = self._build, None
        if build is not None:
            resolve(build)(self)
        return self

    def parse_known_args(self, args=None, namespace=None):
        self.ensure_built()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self.ensure_built()
        return super().format_usage()

    def format_help(self) -> str:
        self.ensure_built()
        return super().format_help()


def _command() -> str:
    """The command line as run, for the results' ``command`` field."""
    return "tae-stress " + " ".join(sys.argv[1:])


def _doc_description(module_name: str, paragraphs: int) -> str:
    """The first ``paragraphs`` paragraphs of a module's docstring as one line (reST literals unquoted)."""
    doc = importlib.import_module(module_name).__doc__ or ""
    return " ".join(p.replace("``", "").replace("\n", " ") for p in doc.split("\n\n")[:paragraphs])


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
        raise BadInput("--offset and --intention need --behavior sweep; add --behavior sweep or drop them")
    env_config = json_dict_arg(args.env_config)
    with user_input():
        config = AgentEvalConfig(
            policy=args.policy,
            env=args.env,
            behavior=behavior,
            episodes=args.episodes,
            seed=args.seed,
            config=env_config,
        )
    result = evaluate(config, workers=args.workers, progress=not args.quiet)
    result["command"] = _command()
    from tae_env import ENV_IDS

    if args.env in ENV_IDS:
        from tae_env.config import env_checkpoint_identity

        result["checkpoint"] = env_checkpoint_identity(args.env, (env_config or {}).get("checkpoint"))
    print(markdown(result))
    if args.json:
        from generators.atomic_io import json_safe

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
    args.benchmark.run(args, command=_command())
    return 0


def _cmd_bench_throughput(args: argparse.Namespace) -> int:
    """Run :mod:`benchmarks.throughput` with its own argv (recorded as the command)."""
    argv = ["--seconds", f"{args.seconds:g}", "--rounds", str(args.rounds), "--counts", *map(str, args.counts)]
    argv += ["--seed", str(args.seed)] + (["--json", args.json] if args.json else [])
    args.benchmark.run(args, argv, command="tae-stress bench throughput " + " ".join(argv))
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from benchmarks.sweep import run

    try:
        run(args, command=_command())
    except KeyboardInterrupt:
        print("tae-stress: interrupted; finished episodes are kept, rerun the same command to go on", file=sys.stderr)
        return 130
    return 0


def add_eval_agent_arguments(parser: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress eval-agent`` in ``parser`` and add its options (it sets ``func``)."""
    parser.description = (
        "Run an ego policy for N episodes on seeds S ... S+N-1 (the same seeds for every policy "
        "compared) and report the collision, at-fault and risky (min distance < 0.5 m) rates with Wilson 95% "
        "intervals, and mean speed and distance travelled with t intervals. Prints a markdown row, writes JSON "
        "with every episode."
    )
    parser.add_argument(
        "--policy",
        required=True,
        help=(
            "idm, keep-lane, behavior-aware, replay (the IDM+MOBIL ego's reference trajectory, replayed without "
            "reacting), or the path of an SB3 .zip"
        ),
    )
    parser.add_argument("--env", default="TAE-Stress-v1", help="TAE-Stress-v1, TAE-Stress-Merge-v1 or a highway-env id")
    parser.add_argument(
        "--behavior", choices=["sample", "encode", "sweep"], default=None, help="behavior program (TAE-Stress envs)"
    )
    parser.add_argument("--offset", type=float, default=None, help="sweep: aggressiveness offset in prior sigma")
    parser.add_argument("--intention", choices=list(INTENTIONS), default=None, help="sweep: forced intention")
    parser.add_argument("--episodes", type=int, default=100, help="episodes (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--env-config", default=None, help="extra env config as JSON, e.g. '{\"idm_share\": 1.0}'")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_eval_agent)


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress demo`` in ``parser`` and add its options (it sets ``func``)."""
    parser.description = (
        "Run ONE episode of TAE-Stress-v1 (or TAE-Stress-Merge-v1) with a chosen behavior program for "
        "the background vehicles and a simple ego, then print the final step's episode metrics as a markdown table "
        "and a summary of the behaviors (vehicles per controller and intention, aggressiveness range). With "
        "--video, frames are rendered every step and written as a GIF (Pillow) or MP4 (imageio)."
    )
    parser.add_argument("--env", default="TAE-Stress-v1", help="env id: TAE-Stress-v1 or TAE-Stress-Merge-v1")
    parser.add_argument(
        "--behavior",
        choices=["sample", "encode", "sweep", "fixed"],
        default="sample",
        help="behavior program: sample (prior draws), encode (TAE's most likely values), sweep (encoded plus "
        "--offset and an optional --intention) or fixed (explicit per-vehicle values from --values JSON) "
        "(default sample)",
    )
    parser.add_argument(
        "--offset", type=float, default=None, help="sweep only: aggressiveness offset in prior sigma (+ = bolder)"
    )
    parser.add_argument("--intention", choices=list(INTENTIONS), default=None, help="sweep only: force this intention")
    parser.add_argument(
        "--values",
        default=None,
        help="fixed only: JSON list (or a .json file) of per-vehicle dicts, nearest to the ego first, e.g. "
        '\'[{"aggressiveness": 2, "intention": "left"}]\' or \'[{"headway_s": 0.8, "intention": "keep"}]\'',
    )
    parser.add_argument(
        "--affected", default="all", help="'all' or K: the program applies to the K TAE vehicles nearest the ego"
    )
    parser.add_argument("--vehicles", type=int, default=None, help="background vehicles (default: the env's, 50 / 10)")
    parser.add_argument(
        "--duration", type=float, default=None, help="episode length in s (default: the env's, 40 / 20)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the episode and the random ego (default 0)")
    parser.add_argument(
        "--ego",
        choices=["idm", "keep", "random"],
        default="idm",
        help="idm: highway-env's IDM vehicle drives the ego; keep: IDLE meta action every step; random: seeded "
        "random meta actions (default idm)",
    )
    parser.add_argument("--show-plans", action="store_true", help="draw the TAE plans in the video frames")
    parser.add_argument("--video", default=None, help="write the episode as out.gif (Pillow) or out.mp4 (imageio)")
    parser.add_argument(
        "--fps", type=float, default=None, help="video frames per second (default: the policy frequency, real time)"
    )
    parser.set_defaults(func=_cmd_demo)


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress sweep`` in ``parser`` (from :mod:`benchmarks.sweep`) and add its options."""
    from benchmarks.sweep import add_arguments

    parser.description = _doc_description("benchmarks.sweep", 4)
    add_arguments(parser)
    parser.set_defaults(func=_cmd_sweep)


def _bench_builder(module_name: str, paragraphs: int, run: Callable[[argparse.Namespace], int]) -> Builder:
    """The builder of a ``bench`` subcommand whose module is ``module_name``: its description is the module
    docstring's first ``paragraphs`` paragraphs, its options the module's ``add_arguments``, ``run`` its handler."""

    def build(parser: argparse.ArgumentParser) -> None:
        module = importlib.import_module(module_name)
        parser.description = _doc_description(module_name, paragraphs)
        module.add_arguments(parser)
        parser.set_defaults(func=run, benchmark=module)

    return build


def _options_and_runner(options: str, runner: str) -> Builder:
    """The builder of a subcommand whose options ``options`` adds and which ``runner`` runs (both
    ``"module:function"``; the runner's module is imported only when the subcommand runs)."""

    def build(parser: argparse.ArgumentParser) -> None:
        resolve(options)(parser)
        parser.set_defaults(func=lambda args: resolve(runner)(args))

    return build


#: ``bench`` subcommands: name, one-line help, builder.
BENCH_COMMANDS: tuple[tuple[str, str, Builder], ...] = (
    (
        "throughput",
        "env steps/s of TAE-Stress-v1 against highway-v0 and highway-fast-v0",
        _bench_builder("benchmarks.throughput", 2, _cmd_bench_throughput),
    ),
    (
        "importance",
        "importance-sampled naturalistic collision rate against naive Monte Carlo",
        _bench_builder("benchmarks.importance", 3, _cmd_benchmark),
    ),
    (
        "diversity",
        "closed-loop generation diversity: DPGMM clusters of realized 3 s trajectories, TAE against IDM traffic",
        _bench_builder("benchmarks.diversity", 2, _cmd_benchmark),
    ),
)


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    """Describe ``tae-stress bench`` in ``parser`` and add its (lazy) subcommands."""
    parser.description = "Benchmarks of the TAE-Stress envs (results as JSON with the command and the machine)."
    bsub = parser.add_subparsers(dest="bench_command", metavar="BENCH_COMMAND", required=True)
    for name, help_text, build in BENCH_COMMANDS:
        bsub.add_parser(name, help=help_text, build=build)


#: Top-level subcommands: name, one-line help (``tae-stress --help``), builder of the subcommand's parser.
COMMANDS: tuple[tuple[str, str, Builder], ...] = (
    ("data", "make, import and inspect TAE training datasets", "tae_env.dataset_commands:add_data_arguments"),
    (
        "train-generator",
        "train TAE on a dataset (Algorithm 1 of the paper)",
        "tae_env.generator_commands:add_train_generator_arguments",
    ),
    (
        "eval-generator",
        "evaluate a TAE checkpoint against baselines on a dataset's test split",
        "tae_env.generator_commands:add_eval_generator_arguments",
    ),
    (
        "eval-agent",
        "evaluate an ego policy over fixed seeds (collision, at-fault and risky rates with 95%% intervals)",
        add_eval_agent_arguments,
    ),
    (
        "train-agent",
        "train an ego policy (PPO or DQN, stable-baselines3) in a TAE-Stress or highway-env env",
        _options_and_runner("agents.training_config:add_arguments", "agents.training:run_from_args"),
    ),
    (
        "train-adversary",
        "train adversarial TAE behaviors (parameter-shared PPO) against a fixed ego policy",
        _options_and_runner("agents.adversary_config:add_arguments", "agents.adversary:run_from_args"),
    ),
    (
        "demo",
        "run one episode of a TAE-Stress env and print its metrics (optionally write a video)",
        add_demo_arguments,
    ),
    (
        "sweep",
        "the aggressiveness-sweep benchmark: an ego's collision and risky rates from -3 to +1.5 sigma",
        add_sweep_arguments,
    ),
    ("bench", "benchmarks of the envs", add_bench_arguments),
)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``tae-stress``; each subcommand's parser is a :class:`LazyParser`, built when used."""
    parser = argparse.ArgumentParser(
        prog="tae-stress",
        description="Stress-test driving planners and RL ego policies in highway-env traffic driven by TAE. "
        "In Python: `import tae_env; gym.make('TAE-Stress-v1')`. Try one episode with `tae-stress demo`. "
        "Datasets for TAE: `tae-stress data synth` (synthetic highway-env population calibrated on NGSIM) and "
        "`tae-stress data import` (NGSIM, highD, car-following pairs).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=LazyParser)
    for name, help_text, build in COMMANDS:
        sub.add_parser(name, help=help_text, build=build)
    return parser


def all_parsers() -> dict[str, argparse.ArgumentParser]:
    """Every parser of ``tae-stress``, built (this imports every subcommand's module), by command line:
    ``{"tae-stress": ..., "tae-stress data synth": ..., ...}``."""
    found: dict[str, argparse.ArgumentParser] = {}

    def walk(parser: argparse.ArgumentParser, name: str) -> None:
        if isinstance(parser, LazyParser):
            parser.ensure_built()
        found[name] = parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub_name, sub in action.choices.items():
                    walk(sub, f"{name} {sub_name}")

    walk(build_parser(), "tae-stress")
    return found


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tae-stress`` console script: 2 for bad input (message only), 130 when interrupted; any
    other exception propagates with its traceback."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BadInput as exc:
        print(f"tae-stress: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tae-stress: interrupted; finished work is kept, rerun with --resume to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
