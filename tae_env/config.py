"""Closed, validated configuration of the TAE-Stress envs.

The config is a mapping like highway-env's (``gym.make(id, config={...})``): highway-env's keys where they apply plus
this project's own. Unlike highway-env, it is closed: an unknown key, a wrong type or an out-of-range value raises
:class:`generators.errors.BadInput` (a ``ValueError``) naming the key, the value and what is allowed.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from generators.errors import BadInput
from generators.labels import INTENTIONS

#: Programs that set the behavior latents of the background vehicles each episode.
BEHAVIOR_PROGRAMS = ("sample", "encode", "sweep", "fixed")
#: TAE inference backends (see :mod:`tae_env.tae_policy`); all give the same plans to float32 rounding.
INFERENCE_BACKENDS = ("cpu", "torchscript", "eager")
#: Who decides when a free TAE driver changes lanes: "gap_rule" = TAE's encoded intention rates (the data's class
#: frequencies under ``sample``) and the env's gap acceptance (``gap_acceptance``); "decision" = the checkpoint's
#: score-conditioned lane-change decision (:mod:`generators.lane_change_decision`) at the driver's score and the
#: gaps of the neighbouring lanes, nothing else.
LANE_CHANGE_MODELS = ("gap_rule", "decision")
#: The score each TAE driver's desired speed (kept for the episode) is decoded with at reset: the one TAE encodes
#: from its history, or the one its behavior program commands (a swept driver cruises as its offset score does).
DESIRED_SPEED_SCORES = ("encoded", "commanded")
#: Where the background vehicles start in their lane queues: front-to-front gaps at the time headway of the score
#: each drew at spawn ("prior"), or at the one its behavior program then commands ("commanded": a swept driver starts
#: at its offset headway, so the traffic needs no warm-up to open or close its gaps; see
#: :func:`tae_env.spawning.respace_to_commanded`).
SPAWN_SPACINGS = ("prior", "commanded")
#: Safety test of the lane changes the decision starts or continues (``lane_change_model="decision"``): "none", or
#: "population", the test the synthetic population's drivers pass before every change (MOBIL's safety criterion with
#: the ACC model and the smallest accepted gaps at the driver's score, :func:`tae_env.lane_changes.population_safe`);
#: each change it stops counts in ``episode_metrics["decision_safety_rejections"]``.
LANE_CHANGE_SAFETY = ("none", "population")
#: Observation features the fast Kinematics builder supports.
KINEMATIC_FEATURES = ("presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h")

#: Lane-change gap acceptance: share of the driver's time headway, smallest bumper gap (m), reaction (s), the braking
#: (m/s^2) a median driver imposes at most and its exponent in tau_median / tau (see the env docstring).
DEFAULT_GAP_ACCEPTANCE: dict[str, float] = {
    "fraction": 0.3,
    "min_gap_m": 4.0,
    "horizon_s": 1.0,
    "imposed_decel_mps2": 1.0,
    "decel_exponent": 4.0,
}

DEFAULT_BEHAVIOR: dict[str, Any] = {
    "program": "sample",
    "offset": 0.0,
    "intention": None,
    "values": None,
    "affected": "all",
    "shift": 0.0,
    "shift_vehicles": "all",
    "defensive": 0.0,
}


#: Env versions and the defaults each changes from v0's (the checkpoint each bundles:
#: :data:`generators.model_store.BUNDLED_CHECKPOINTS`).
ENV_VERSIONS: dict[str, dict[str, Any]] = {
    "v0": {},
    "v1": {
        "lane_change_model": "decision",
        "desired_speed_score": "commanded",
        "spawn_spacing": "commanded",
        "lane_change_safety": "population",
    },
}


def env_version(env_id: str) -> str:
    """The version (``"v0"``, ``"v1"``) of a TAE-Stress env id such as ``TAE-Stress-Merge-v1``."""
    version = env_id.rsplit("-", 1)[-1]
    if version not in ENV_VERSIONS:
        raise BadInput(f"env id {env_id!r} names no TAE-Stress version; use one ending in {list(ENV_VERSIONS)}")
    return version


def env_checkpoint_identity(env_id: str, checkpoint: str | None = None) -> dict[str, str]:
    """``{"path", "sha256"}`` of the TAE checkpoint env ``env_id`` drives with: ``checkpoint`` if given, else the
    bundled one of the id's version (the current version's for ids that are not TAE-Stress ones)."""
    from generators.model_store import DEFAULT_VERSION, checkpoint_identity, default_checkpoint_path

    if checkpoint:
        return checkpoint_identity(checkpoint)
    tae_stress = env_id.startswith("TAE-Stress") and env_id.rsplit("-", 1)[-1] in ENV_VERSIONS
    return checkpoint_identity(default_checkpoint_path(env_version(env_id) if tae_stress else DEFAULT_VERSION))


def default_config(scenario: str, version: str = "v0") -> dict[str, Any]:
    """The default config of the ``highway`` or ``merge`` scenario of env ``version`` (a fresh copy)."""
    cfg: dict[str, Any] = {
        # --- highway-env keys ---
        "observation": {"type": "Kinematics"},
        "action": {"type": "DiscreteMetaAction"},
        "simulation_frequency": 10,  # Hz; a multiple of 10 keeps the 10 Hz history exact
        "policy_frequency": 1,  # Hz
        "duration": 40.0,  # s
        "lanes_count": 4,
        "vehicles_count": 50,
        "vehicles_density": 1.0,
        "initial_lane_id": None,
        "collision_reward": -1.0,
        "right_lane_reward": 0.1,
        "high_speed_reward": 0.4,
        "lane_change_reward": 0.0,
        "reward_speed_range": [20.0, 30.0],
        "normalize_reward": True,
        "offroad_terminal": True,
        "screen_width": 600,
        "screen_height": 150,
        "centering_position": [0.3, 0.5],
        "scaling": 5.5,
        "show_trajectories": False,
        "render_agent": True,
        "real_time_rendering": False,
        # --- this project's keys ---
        "behavior": copy.deepcopy(DEFAULT_BEHAVIOR),
        "checkpoint": None,  # path of a TAE checkpoint; None = the bundled default
        "replan_interval": 0.5,  # s between two batched TAE replans
        "idm_share": 0.0,  # share of background vehicles driven by array IDM instead of TAE
        "ego_vehicle_type": None,  # None = the action type's vehicle; or a highway-env vehicle class path
        "ego_spawn_fraction": 0.3,  # where the ego starts in its lane's queue: 0 = behind all traffic, 1 = ahead
        "collision_penalty": 1.0,  # subtracted from the reward on the step the ego crashes
        "risky_distance": 0.5,  # m, outline distance under which the ego's situation counts as risky
        "gap_acceptance": dict(DEFAULT_GAP_ACCEPTANCE),  # lane-change gaps: max(min_gap_m, fraction*tau*v)
        "lane_change_model": "gap_rule",  # who decides free TAE drivers' lane changes, see LANE_CHANGE_MODELS
        "desired_speed_score": "encoded",  # the score desired speeds are decoded with, see DESIRED_SPEED_SCORES
        "spawn_spacing": "prior",  # the headways vehicles start at, see SPAWN_SPACINGS
        "lane_change_safety": "none",  # safety test of the decision's lane changes, see LANE_CHANGE_SAFETY
        "reaction_time_s": 0.0,  # s a TAE driver takes from a danger to emergency braking (0 = at once)
        "show_plans": False,  # draw the TAE plans in rgb_array frames
        "torch_threads": 1,  # torch/BLAS threads inside TAE inference only, restored after; None = process setting
        "inference_backend": "cpu",  # TAE inference: "cpu" (compiled numpy), "torchscript" or "eager" (torch)
    }
    if scenario == "merge":
        cfg.update(
            {
                "vehicles_count": 10,
                "lanes_count": 2,
                "high_speed_reward": 0.2,
                "merging_speed_reward": -0.5,
                "lane_change_reward": -0.05,
                "duration": 20.0,
            }
        )
    if version not in ENV_VERSIONS:
        raise BadInput(f"env version {version!r} is not one of {list(ENV_VERSIONS)}")
    cfg.update(copy.deepcopy(ENV_VERSIONS[version]))
    return cfg


def json_dict_arg(text: str | None, flag: str = "--env-config", files: bool = False) -> dict[str, Any]:
    """The JSON object of a command-line option (None = ``{}``); with ``files``, text that does not start with
    ``{`` is the path of a .json file. Bad input raises :class:`generators.errors.BadInput` naming ``flag``."""
    if text is None or text == "":
        return {}
    source = text
    if files and not text.lstrip().startswith("{"):
        path = Path(text)
        if not path.is_file():
            raise BadInput(f"{flag} {text!r} is neither a JSON dict nor a .json file")
        source = path.read_text()
    try:
        value = json.loads(source)
    except json.JSONDecodeError as exc:
        example = " e.g. '{\"vehicles_count\": 20}'" if flag == "--env-config" else ""
        raise BadInput(f"{flag} is not valid JSON ({exc});{example}") from exc
    if not isinstance(value, dict):
        raise BadInput(f"{flag} must be a JSON dict, got {type(value).__name__}")
    return value


def _fail(key: str, value: Any, allowed: str) -> BadInput:
    return BadInput(f"config[{key!r}] = {value!r} is not allowed; expected {allowed}")


def _number(key: str, value: Any, lo: float, hi: float, *, integer: bool = False, lo_open: bool = False) -> float:
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or not math.isfinite(value):
        kind = "an integer" if integer else "a finite number"
        raise _fail(key, value, f"{kind} in {'(' if lo_open else '['}{lo}, {hi}]")
    if (value <= lo if lo_open else value < lo) or value > hi:
        raise _fail(key, value, f"a value in {'(' if lo_open else '['}{lo}, {hi}]")
    return value


def validate_behavior(spec: Any, vehicles_count: int, key: str = "behavior") -> dict[str, Any]:
    """Check a behavior spec (a program name or a dict, see the env docstring); returns the full dict."""
    if isinstance(spec, str):
        spec = {"program": spec}
    if not isinstance(spec, Mapping):
        raise _fail(key, spec, f"a program name {BEHAVIOR_PROGRAMS} or a dict with keys {sorted(DEFAULT_BEHAVIOR)}")
    unknown = sorted(set(spec) - set(DEFAULT_BEHAVIOR))
    if unknown:
        raise BadInput(f"unknown {key} keys {unknown}; allowed: {sorted(DEFAULT_BEHAVIOR)}")
    out = {**DEFAULT_BEHAVIOR, **spec}
    if out["program"] not in BEHAVIOR_PROGRAMS:
        raise _fail(f"{key}.program", out["program"], f"one of {BEHAVIOR_PROGRAMS}")
    out["offset"] = float(_number(f"{key}.offset", out["offset"], -6.0, 6.0))
    if out["intention"] is not None and out["intention"] not in INTENTIONS:
        raise _fail(f"{key}.intention", out["intention"], f"None or one of {INTENTIONS}")
    affected = out["affected"]
    if affected != "all":
        if isinstance(affected, bool) or not isinstance(affected, int) or affected < 0:
            raise _fail(f"{key}.affected", affected, '"all" or an integer k >= 0 (the k vehicles nearest the ego)')
    if out["program"] == "fixed":
        values = out["values"]
        if not isinstance(values, (list, tuple)) or not values:
            raise _fail(
                f"{key}.values",
                values,
                'a non-empty list of per-vehicle dicts {"headway_s" or "aggressiveness", "intention"} '
                "(nearest to the ego first; the last entry repeats for the rest)",
            )
        clean = []
        for i, item in enumerate(values):
            name = f"{key}.values[{i}]"
            if not isinstance(item, Mapping) or set(item) - {"headway_s", "aggressiveness", "intention"}:
                raise _fail(name, item, 'a dict with "headway_s" (s) or "aggressiveness" (sigma), and "intention"')
            if ("headway_s" in item) == ("aggressiveness" in item):
                raise _fail(name, item, 'exactly one of "headway_s" and "aggressiveness"')
            entry: dict[str, Any] = {"intention": item.get("intention", "keep")}
            if entry["intention"] not in INTENTIONS:
                raise _fail(f"{name}.intention", entry["intention"], f"one of {INTENTIONS}")
            if "headway_s" in item:
                entry["headway_s"] = float(_number(f"{name}.headway_s", item["headway_s"], 0.0, 20.0, lo_open=True))
            else:
                entry["aggressiveness"] = float(_number(f"{name}.aggressiveness", item["aggressiveness"], -6.0, 6.0))
            clean.append(entry)
        out["values"] = clean
    elif out["values"] is not None:
        raise _fail(f"{key}.values", out["values"], 'None unless program is "fixed"')
    if out["program"] != "sweep" and out["offset"] != 0.0:
        raise _fail(f"{key}.offset", out["offset"], '0 unless program is "sweep"')
    out["shift"] = float(_number(f"{key}.shift", out["shift"], -4.0, 4.0))
    k = out["shift_vehicles"]
    if k != "all" and (isinstance(k, bool) or not isinstance(k, int) or k < 0):
        raise _fail(f"{key}.shift_vehicles", k, '"all" or an integer k >= 0 (the k background vehicles tilted)')
    if out["program"] != "sample" and out["shift"] != 0.0:
        raise _fail(f"{key}.shift", out["shift"], '0 unless program is "sample"')
    out["defensive"] = float(_number(f"{key}.defensive", out["defensive"], 0.0, 1.0))
    if out["defensive"] >= 1.0 or (out["defensive"] > 0.0 and out["shift"] == 0.0):
        raise _fail(
            f"{key}.defensive", out["defensive"], "a share in [0, 1) of untilted draws, above 0 only with a shift"
        )
    if out["program"] not in ("sweep",) and out["intention"] is not None:
        raise _fail(f"{key}.intention", out["intention"], 'None unless program is "sweep"')
    return out


def validate_config(config: Mapping[str, Any] | None, scenario: str, version: str = "v0") -> dict[str, Any]:
    """Merge ``config`` over the defaults of the scenario and env ``version`` and validate every key; returns the
    full config."""
    defaults = default_config(scenario, version)
    config = dict(config or {})
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise BadInput(f"unknown config keys {unknown} for TAE-Stress ({scenario}); allowed: {sorted(defaults)}")
    cfg = {**defaults, **config}
    sim = _number("simulation_frequency", cfg["simulation_frequency"], 10, 100, integer=True)
    if sim % 10:
        raise _fail("simulation_frequency", sim, "a multiple of 10 Hz (10, 20, ...): TAE's history is sampled at 10 Hz")
    pol = _number("policy_frequency", cfg["policy_frequency"], 0, sim, lo_open=True)
    if abs(sim / pol - round(sim / pol)) > 1e-9:
        raise _fail("policy_frequency", pol, f"a divisor of simulation_frequency ({sim} Hz)")
    _number("duration", cfg["duration"], 0.0, 3600.0, lo_open=True)
    if scenario == "highway":
        _number("lanes_count", cfg["lanes_count"], 1, 8, integer=True)
    elif cfg["lanes_count"] != 2:
        raise _fail("lanes_count", cfg["lanes_count"], "2 (the merge road has two main lanes)")
    _number("vehicles_count", cfg["vehicles_count"], 0, 500, integer=True)
    _number("vehicles_density", cfg["vehicles_density"], 0.0, 5.0, lo_open=True)
    lane = cfg["initial_lane_id"]
    if lane is not None:
        _number("initial_lane_id", lane, 0, cfg["lanes_count"] - 1, integer=True)
    for key in ("collision_reward", "right_lane_reward", "high_speed_reward", "lane_change_reward"):
        _number(key, cfg[key], -100.0, 100.0)
    if scenario == "merge":
        _number("merging_speed_reward", cfg["merging_speed_reward"], -100.0, 100.0)
    rng = cfg["reward_speed_range"]
    if not (isinstance(rng, (list, tuple)) and len(rng) == 2 and all(isinstance(v, (int, float)) for v in rng)):
        raise _fail("reward_speed_range", rng, "[low, high] in m/s")
    if not rng[0] < rng[1]:
        raise _fail("reward_speed_range", rng, "[low, high] with low < high (m/s)")
    for key in ("normalize_reward", "offroad_terminal", "show_trajectories", "render_agent", "real_time_rendering"):
        if not isinstance(cfg[key], bool):
            raise _fail(key, cfg[key], "True or False")
    if not isinstance(cfg["show_plans"], bool):
        raise _fail("show_plans", cfg["show_plans"], "True or False")
    _number("screen_width", cfg["screen_width"], 16, 8192, integer=True)
    _number("screen_height", cfg["screen_height"], 16, 8192, integer=True)
    _number("scaling", cfg["scaling"], 0.0, 100.0, lo_open=True)
    cp = cfg["centering_position"]
    if not (isinstance(cp, (list, tuple)) and len(cp) == 2):
        raise _fail("centering_position", cp, "[fx, fy] screen fractions")
    cfg["behavior"] = validate_behavior(cfg["behavior"], cfg["vehicles_count"])
    if cfg["checkpoint"] is not None and not isinstance(cfg["checkpoint"], str):
        raise _fail("checkpoint", cfg["checkpoint"], "None (the bundled TAE) or a path string")
    interval = _number("replan_interval", cfg["replan_interval"], 0.0, 3.0, lo_open=True)
    frames = interval * sim
    if abs(frames - round(frames)) > 1e-9:
        raise _fail("replan_interval", interval, f"a multiple of the simulation step 1/{sim} s, at most 3 s")
    _number("idm_share", cfg["idm_share"], 0.0, 1.0)
    _number("reaction_time_s", cfg["reaction_time_s"], 0.0, 3.0)
    if cfg["ego_vehicle_type"] is not None and not isinstance(cfg["ego_vehicle_type"], str):
        raise _fail(
            "ego_vehicle_type",
            cfg["ego_vehicle_type"],
            "None or a class path such as 'highway_env.vehicle.behavior.IDMVehicle'",
        )
    _number("ego_spawn_fraction", cfg["ego_spawn_fraction"], 0.0, 1.0)
    _number("collision_penalty", cfg["collision_penalty"], 0.0, 100.0)
    _number("risky_distance", cfg["risky_distance"], 0.0, 10.0)
    ga = cfg["gap_acceptance"]
    if not isinstance(ga, Mapping) or set(ga) - set(DEFAULT_GAP_ACCEPTANCE):
        raise _fail("gap_acceptance", ga, f"a dict with keys among {sorted(DEFAULT_GAP_ACCEPTANCE)}")
    ga = {**DEFAULT_GAP_ACCEPTANCE, **ga}
    _number("gap_acceptance.fraction", ga["fraction"], 0.0, 5.0)
    _number("gap_acceptance.min_gap_m", ga["min_gap_m"], 0.0, 100.0)
    _number("gap_acceptance.horizon_s", ga["horizon_s"], 0.0, 10.0)
    _number("gap_acceptance.imposed_decel_mps2", ga["imposed_decel_mps2"], 0.0, 20.0)
    _number("gap_acceptance.decel_exponent", ga["decel_exponent"], 0.0, 10.0)
    cfg["gap_acceptance"] = {k: float(v) for k, v in ga.items()}
    if cfg["lane_change_model"] not in LANE_CHANGE_MODELS:
        raise _fail("lane_change_model", cfg["lane_change_model"], f"one of {list(LANE_CHANGE_MODELS)}")
    if cfg["desired_speed_score"] not in DESIRED_SPEED_SCORES:
        raise _fail("desired_speed_score", cfg["desired_speed_score"], f"one of {list(DESIRED_SPEED_SCORES)}")
    if cfg["spawn_spacing"] not in SPAWN_SPACINGS:
        raise _fail("spawn_spacing", cfg["spawn_spacing"], f"one of {list(SPAWN_SPACINGS)}")
    if cfg["lane_change_safety"] not in LANE_CHANGE_SAFETY:
        raise _fail("lane_change_safety", cfg["lane_change_safety"], f"one of {list(LANE_CHANGE_SAFETY)}")
    threads = cfg["torch_threads"]
    if threads is not None:
        _number("torch_threads", threads, 1, 256, integer=True)
    if cfg["inference_backend"] not in INFERENCE_BACKENDS:
        raise _fail("inference_backend", cfg["inference_backend"], f"one of {list(INFERENCE_BACKENDS)}")
    obs = cfg["observation"]
    if not isinstance(obs, Mapping) or "type" not in obs:
        raise _fail("observation", obs, 'a dict with a "type" key, e.g. {"type": "Kinematics"}')
    act = cfg["action"]
    if not isinstance(act, Mapping) or act.get("type") not in ("DiscreteMetaAction", "ContinuousAction"):
        raise _fail("action", act, 'a dict with "type" DiscreteMetaAction or ContinuousAction')
    return cfg
