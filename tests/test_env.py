"""Conformance, determinism, pickling, config errors and behavior programs of every registered TAE-Stress id."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import tae_env
from tae_env import surrogate_safety
from tae_env.lane_changes import gaps_accepted
from tae_env.tracking import step_background, update_lanes
from tae_env.traffic import IDM, TAE

IDS = sorted(tae_env.ENV_IDS)
SMALL = {"vehicles_count": 10, "duration": 20.0}


def make(env_id: str, **config):
    return gym.make(env_id, config={**SMALL, **config}).unwrapped


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env_with_warnings_as_errors(env_id):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*is out of date.*")  # gymnasium's note on the frozen v0 ids
        env = make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id):
    with warnings.catch_warnings():
        # SB3 advises flattening 2-D observations; highway-env's Kinematics layout is 2-D by design
        warnings.filterwarnings("ignore", message=".*unconventional shape.*")
        sb3_check_env(make(env_id))


def test_registration_forms():
    env = gym.make("tae_env:TAE-Stress-v0", config=SMALL)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert "behaviors" in info and len(info["behaviors"]) == 10


def _rollout(env_id: str, steps: int, seed: int) -> tuple[list, list, list]:
    env = make(env_id)
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], [repr(info)]
    for t in range(steps):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
        observations.append(obs)
        rewards.append(reward)
        infos.append(repr(info))
        if terminated or truncated:
            obs, info = env.reset(seed=seed + 1 + t)
            observations.append(obs)
            infos.append(repr(info))
    return observations, rewards, infos


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_rollout_for_200_steps(env_id):
    a = _rollout(env_id, 200, seed=3)
    b = _rollout(env_id, 200, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0], strict=True))
    assert a[1] == b[1]
    assert a[2] == b[2]
    c = _rollout(env_id, 20, seed=4)
    assert not all(np.array_equal(x, y) for x, y in zip(a[0][:21], c[0][:21], strict=False))


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_round_trip_continues_identically(env_id):
    env = make(env_id)
    env.reset(seed=5)
    env.step(1)
    clone = pickle.loads(pickle.dumps(env))
    for action in (3, 1, 4):
        a, b = env.step(action), clone.step(action)
        assert np.array_equal(a[0], b[0])
        assert a[1:4] == b[1:4]
        assert repr(a[4]) == repr(b[4])


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ({"vehicle_count": 5}, "unknown config keys"),
        ({"vehicles_count": -1}, "vehicles_count"),
        ({"vehicles_count": 2.5}, "vehicles_count"),
        ({"simulation_frequency": 15}, "multiple of 10"),
        ({"policy_frequency": 3}, "divisor"),
        ({"idm_share": 1.5}, "idm_share"),
        ({"behavior": "random"}, "behavior.program"),
        ({"behavior": {"program": "sweep", "offset": float("nan")}}, "behavior.offset"),
        ({"behavior": {"program": "sample", "offset": 1.0}}, "behavior.offset"),
        ({"behavior": {"program": "fixed"}}, "behavior.values"),
        ({"behavior": {"program": "sweep", "intention": "up"}}, "behavior.intention"),
        ({"behavior": {"program": "sweep", "affected": -2}}, "behavior.affected"),
        ({"action": {"type": "MultiAgentAction"}}, "action"),
        ({"gap_acceptance": {"fraction": -1.0}}, "gap_acceptance.fraction"),
        ({"gap_acceptance": {"min_gap": 2.0}}, "gap_acceptance"),
    ],
)
def test_bad_config_names_key_and_allowed_values(config, match):
    with pytest.raises(ValueError, match=match):
        gym.make("TAE-Stress-v0", config=config)


def test_bad_reset_options():
    env = make("TAE-Stress-v0")
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"behaviour": "sample"})
    with pytest.raises(ValueError, match="options.behavior"):
        env.reset(seed=0, options={"behavior": {"program": "sweep", "offset": 99}})


def test_step_and_episode_info_names():
    env = make("TAE-Stress-v0", duration=3.0)
    env.reset(seed=0)
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(1)
        done = terminated or truncated
        for key in ("crashed", "risky", "min_distance", "min_ttc", *surrogate_safety.STEP_KEYS):
            assert key in info
        assert -1.0 - 1e-9 <= reward <= 1.0 + 1e-9
    m = info["episode_metrics"]
    for key in (
        "collision",
        "at_fault",
        "collision_type",
        "risky",
        "min_distance",
        "min_ttc",
        "background_collisions",
        "offroad_steps",
        "tae_control_share",
        "mean_time_headway",
        "behaviors",
        "fallbacks",
        "overrides",
        "tae_slow_share",
        *surrogate_safety.EPISODE_KEYS,
    ):
        assert key in m
    assert truncated and m["frames"] == 30
    speeds = m["tae_mean_speed_by_second"]  # 30 frames at 10 Hz: seconds 0, 1, 2
    assert len(speeds) == 3 and all(5.0 < v < 40.0 for v in speeds) and 0.0 <= m["tae_slow_share"] <= 1.0


def test_behavior_programs_set_the_latents():
    env = make("TAE-Stress-v0", vehicles_count=12)
    _, info = env.reset(seed=1, options={"behavior": "encode"})
    encoded = {b["id"]: b["aggressiveness"] for b in info["behaviors"]}
    _, info = env.reset(seed=1, options={"behavior": {"program": "sweep", "offset": 1.5, "intention": "left"}})
    for b in info["behaviors"]:
        assert b["aggressiveness"] == pytest.approx(encoded[b["id"]] + 1.5)
        assert b["intention"] in ("left", "keep")  # keep where no lane exists on the left
    values = [{"headway_s": 1.0, "intention": "keep"}, {"aggressiveness": -2.0, "intention": "right"}]
    _, info = env.reset(seed=1, options={"behavior": {"program": "fixed", "values": values, "affected": 3}})
    s = env.traffic
    order = np.argsort(np.hypot(s.x[1:] - s.x[0], s.y[1:] - s.y[0]), kind="stable") + 1
    by_id = {b["id"]: b for b in info["behaviors"]}
    assert by_id[int(order[0])]["headway_s"] == pytest.approx(1.0)
    assert by_id[int(order[1])]["aggressiveness"] == pytest.approx(-2.0)
    assert by_id[int(order[2])]["aggressiveness"] == pytest.approx(-2.0)
    assert all(by_id[int(r)]["program"] == "encode" for r in order[3:])
    _, info = env.reset(seed=1, options={"behavior": "sample"})
    assert {b["program"] for b in info["behaviors"]} == {"sample"}


def test_the_env_changes_to_tae_plans_are_counted_by_kind(monkeypatch):
    """Commanded lane changes timed by the env's gap rule, and keep-lane plans the lane centring moves by more than
    ``LATERAL_OVERRIDE_M`` (here moved 0.5 m further), count as overrides of their kind; a frame with an override
    or a fallback is not TAE control."""
    from tae_env import replanning

    env = make("TAE-Stress-v0", vehicles_count=12)
    env.reset(seed=1, options={"behavior": {"program": "sweep", "offset": 0.0, "intention": "left"}})
    for _ in range(4):
        env.step(1)
    assert env.metrics.overrides["gap_rule"] > 0
    env.reset(seed=1, options={"behavior": {"program": "sweep", "offset": 0.0, "intention": "keep"}})
    env.step(1)
    assert not env.metrics.overrides["gap_rule"]
    centring = replanning.lane_anchored_lateral
    monkeypatch.setattr(replanning, "lane_anchored_lateral", lambda *a: centring(*a) + 0.5)
    before = env.metrics.overrides["lane_centring"]
    env.step(1)
    m = env.metrics
    assert m.overrides["lane_centring"] - before >= 0.5 * len(env.bg_rows) * 10
    off_control = sum(m.fallbacks.values()) + max(m.overrides.values())
    assert m.tae_steps <= m.tae_designated_steps - off_control


def test_idm_share_gives_idm_vehicles_that_change_lanes():
    env = make("TAE-Stress-v0", vehicles_count=20, idm_share=0.5)
    _, info = env.reset(seed=0)
    kinds = env.traffic.kind[1:21]
    assert (kinds == IDM).any() and (kinds == TAE).any()
    assert {b["controller"] for b in info["behaviors"]} == {"tae", "idm"}
    env = make("TAE-Stress-v0", vehicles_count=30, idm_share=1.0, duration=15.0)
    env.reset(seed=1)
    s, changes = env.traffic, 0
    start = env.lane_context.centre_y.copy()
    done = False
    while not done:
        *_, terminated, truncated, info = env.step(1)
        done = terminated or truncated
    changes = int((np.abs(env.lane_context.centre_y - start)[s.kind == IDM] > 2.0).sum())
    assert changes > 0  # MOBIL moved some of them
    assert info["episode_metrics"]["background_collisions"] == 0


def test_headway_knob_acts_in_closed_loop():
    """All vehicles told to keep 1.0 s follow closer than all vehicles told to keep 3.0 s (same seed)."""
    means = []
    for headway in (1.0, 3.0):
        env = make("TAE-Stress-v0", vehicles_count=30, duration=15.0, lanes_count=2, vehicles_density=1.5)
        beh = {"program": "fixed", "values": [{"headway_s": headway, "intention": "keep"}]}
        env.reset(seed=2, options={"behavior": beh})
        done = False
        while not done:
            *_, terminated, truncated, info = env.step(1)
            done = terminated or truncated
        means.append(info["episode_metrics"]["mean_time_headway"])
    assert means[0] < means[1] - 0.5


def test_non_finite_plans_fall_back_to_idm_and_never_reach_observations(monkeypatch):
    env = make("TAE-Stress-v0")
    env.reset(seed=0)
    original = env.tae_policy.decode

    def broken(*args, **kwargs):
        out = original(*args, **kwargs)
        out["plan"][::2] = np.nan
        out["finite"] = np.isfinite(out["plan"]).all(axis=(1, 2))
        return out

    monkeypatch.setattr(env.tae_policy, "decode", broken)
    for _ in range(3):
        obs, *_ = env.step(1)
        assert np.isfinite(obs).all()
    assert np.isfinite(env.traffic.x).all() and np.isfinite(env.traffic.y).all()
    m = env.episode_metrics()
    assert m["fallbacks"]["non_finite_plan"] > 0
    assert m["tae_control_share"] < 1.0


def test_ego_collision_is_detected_typed_and_penalized():
    env = make("TAE-Stress-v0")
    env.reset(seed=0)
    s = env.traffic
    # put a background vehicle just ahead of the ego in its lane, stopped: a rear-end collision by the ego
    s.x[1], s.y[1], s.speed[1], s.heading[1] = s.x[0] + 6.0, s.y[0], 0.0, 0.0
    env.lane_context.centre_y[1] = env.lane_context.centre_y[0]  # placed, not a lane change
    _, reward, terminated, _, info = env.step(1)
    assert info["crashed"] and terminated
    m = info["episode_metrics"]
    assert m["collision"] and m["collision_type"] == "rear-end" and m["at_fault"]
    assert m["collision_partner"] == 1
    assert reward < 0.0
    assert info["risky"] and info["min_distance"] == 0.0


def test_rgb_array_render_shows_the_road():
    env = gym.make("TAE-Stress-v0", config={**SMALL, "show_plans": True}, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(1)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 5.0  # not a blank frame


def test_continuous_action_ego_passes_check_env():
    env = make("TAE-Stress-v0", action={"type": "ContinuousAction"})
    assert isinstance(env.action_space, gym.spaces.Box) and env.action_space.is_bounded()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([0.5, 0.0], dtype=np.float32))
    assert env.observation_space.contains(obs)


def test_idm_ego_drives_itself_and_ignores_actions():
    a = make("TAE-Stress-v0", ego_vehicle_type="highway_env.vehicle.behavior.IDMVehicle")
    b = make("TAE-Stress-v0", ego_vehicle_type="highway_env.vehicle.behavior.IDMVehicle")
    a.reset(seed=0)
    b.reset(seed=0)
    for action in (0, 2, 3):
        assert np.array_equal(a.step(action)[0], b.step(4)[0])
    with pytest.raises(ValueError, match="ego_vehicle_type"):
        make("TAE-Stress-v0", ego_vehicle_type="highway_env.vehicle.NoSuchVehicle")


@pytest.mark.parametrize("refiner", [False, True])
def test_every_backend_computes_the_same_plans(refiner):
    """The compiled CPU twin, the traced and the eager torch module agree on a replan with mixed behavior latents
    (encoded and fixed aggressiveness, encoded and forced intentions, decoded and given desired speeds); also for a
    model with the refiner (the bundled weights and a random refiner)."""
    import dataclasses

    import torch

    from generators.tae import TAE as TAEModel
    from tae_env.tae_policy import BACKENDS, TAEPolicy

    env = make("TAE-Stress-v0", vehicles_count=20)
    env.reset(seed=0)
    env.step(1)
    model = env.model
    if refiner:
        torch.manual_seed(0)
        model = TAEModel(dataclasses.replace(env.model.cfg, refiner=True)).eval()
        missing = model.load_state_dict(env.model.state_dict(), strict=False).missing_keys
        assert missing and all(k.startswith("refiner.") for k in missing)
    s = env.traffic
    states, mask = env.history.ordered()
    rows = np.flatnonzero(s.kind == TAE)
    sizes = np.stack([s.length, s.width], 1)
    k = np.arange(len(rows))
    u_fixed = np.where(k % 2 == 0, np.nan, 1.5 - (k % 3))
    intention = k % 4 - 1  # -1 encoded, 0 keep, 1 left, 2 right
    v_desired = np.where(k % 3 == 0, np.nan, 28.0)
    policies = {b: TAEPolicy(model, env.road.network, backend=b) for b in BACKENDS}
    out = {b: p.plan(states, mask, sizes, rows, u_fixed, intention, v_desired) for b, p in policies.items()}
    ref = out["eager"]
    assert ref["finite"].all()
    for b in ("cpu", "torchscript"):
        np.testing.assert_allclose(out[b]["u"], ref["u"], atol=1e-5)
        np.testing.assert_allclose(out[b]["intention_probs"], ref["intention_probs"], atol=1e-5)
        np.testing.assert_allclose(out[b]["plan"], ref["plan"], atol=1e-3)
        np.testing.assert_allclose(out[b]["v_desired"], ref["v_desired"], atol=1e-4)
    # a sub-context decodes as the whole one did for its rows (the behavior-aware planner's path)
    for b, p in policies.items():
        ctx = p.encode(states, mask, sizes, rows)
        keep = k % 2 == 1
        sub = p.decode(p.select_context(ctx, keep), u_fixed[keep], intention[keep], v_desired[keep])
        np.testing.assert_allclose(sub["plan"], out[b]["plan"][keep], atol=1e-4)
    with pytest.raises(ValueError, match="backend"):
        TAEPolicy(env.model, env.road.network, backend="onnx")
    with pytest.raises(ValueError, match="inference_backend"):
        make("TAE-Stress-v0", inference_backend="gpu")


def test_backends_drive_the_same_episode():
    """Same seed, cpu against torchscript backend: the first steps give the same observations to 1e-4."""
    a = make("TAE-Stress-v0", inference_backend="cpu")
    b = make("TAE-Stress-v0", inference_backend="torchscript")
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    np.testing.assert_array_equal(oa, ob)
    for _ in range(3):
        oa, *_ = a.step(1)
        ob, *_ = b.step(1)
        np.testing.assert_allclose(oa, ob, atol=1e-4)


def test_emergency_braking_sees_a_braking_leader():
    """A follower at the leader's speed needs no braking while the leader cruises, but does when it brakes hard."""
    from tae_env.traffic import TrafficState, required_deceleration

    s = TrafficState(2)
    s.speed[:] = 25.0
    lead, gap = np.array([1, -1]), np.array([15.0, np.inf])
    assert required_deceleration(s, lead, gap)[0] == 0.0
    braking = np.array([0.0, -8.0])
    need = required_deceleration(s, lead, gap, lead_accel=braking)[0]
    # stop behind a leader stopping from 25 m/s at 8 m/s^2, 2 m short of it: 625 / (2 (13 + 39.06)) = 6.0 m/s^2
    assert need == pytest.approx(625.0 / (2.0 * (13.0 + 625.0 / 16.0)))


def test_gap_acceptance_is_bolder_for_aggressive_drivers():
    """The same closing gap is taken by an aggressive driver and refused by a median one (and by the projected
    rule, which ignores the driver)."""
    env = make("TAE-Stress-v0", vehicles_count=3, lanes_count=2, idm_share=0.0)
    env.reset(seed=0)
    base = env.unwrapped
    s = base.traffic
    rows = base.bg_rows[:2]
    changer, rear = int(rows[0]), int(rows[1])
    s.x[0], s.y[0] = 5.0, 0.0  # the ego, far behind in the left lane
    s.x[changer], s.y[changer], s.speed[changer] = 400.0, 0.0, 20.0
    s.x[rear], s.y[rear], s.speed[rear] = 400.0 - s.length[changer] - 12.0, 4.0, 26.0  # 12 m behind, 6 m/s faster
    for r in base.bg_rows[2:]:
        s.x[r] = 900.0
    base.drivers.intention_start_y[changer], base.drivers.intention_dir_y[changer] = 0.0, 1.0
    cases = {}
    for name, u in (("aggressive", -3.0), ("median", 0.0)):
        base.drivers.u_fixed[changer] = u
        cases[name] = bool(gaps_accepted(base.scene, np.array([changer]))[0])
    assert cases == {"aggressive": True, "median": False}
    base.config["gap_acceptance"] = {**base.config["gap_acceptance"], "imposed_decel_mps2": 0.0, "horizon_s": 3.0}
    base.drivers.u_fixed[changer] = -3.0
    assert not gaps_accepted(base.scene, np.array([changer]))[0]


@pytest.mark.parametrize("env_id", IDS)
def test_array_road_neighbours_match_highway_env(env_id):
    """ArrayRoad's neighbour search (array prefilter) gives highway-env's answer, also for vehicles at the edge of
    its 1 m lane margin and on the merge road's sine lane."""
    from highway_env.road.road import Road

    env = make(env_id, vehicles_count=20, ego_vehicle_type="highway_env.vehicle.behavior.IDMVehicle")
    rng = np.random.default_rng(0)
    checked = 0
    for seed in range(3):
        env.reset(seed=seed)
        s, road = env.traffic, env.road
        lanes = list(env.lane_table.index)
        lane_y = np.array([road.network.get_lane(index).start[1] for index in lanes])
        for _ in range(5):
            s.y[1:] += rng.normal(0.0, 0.8, s.n - 1)
            edge = rng.integers(1, s.n, 4)
            s.y[edge] = rng.choice(lane_y, 4) + rng.choice([-3.0, 3.0, -3.0 + 1e-12, 3.0 - 1e-12], 4)
            for vehicle in [env.vehicle, *env.bg_objects[:3]]:
                for index in [*lanes, None]:
                    ours = road.neighbour_vehicles(vehicle, index)
                    theirs = Road.neighbour_vehicles(road, vehicle, index)
                    assert ours[0] is theirs[0] and ours[1] is theirs[1]
                    checked += 1
    assert checked > 100


@pytest.mark.parametrize("reaction", [0.0, 0.5])
def test_emergency_braking_waits_for_the_reaction_time(reaction, monkeypatch):
    """A TAE driver closing fast on a slow leader brakes at once, or ``reaction_time_s`` after the danger began
    (its plan commands no braking, so every engagement cuts its command and is counted)."""
    from tae_env import traffic

    monkeypatch.setattr(traffic, "track_plans", lambda s, rows, t, profiles: (np.zeros(len(rows)), np.zeros(len(rows))))
    env = make("TAE-Stress-v0", vehicles_count=3, lanes_count=2, reaction_time_s=reaction)
    env.reset(seed=0)
    base = env.unwrapped
    s = base.traffic
    follower, leader, other = (int(r) for r in base.bg_rows[:3])
    s.x[0], s.y[0] = 5.0, 0.0
    s.x[leader], s.y[leader], s.speed[leader] = 400.0, 4.0, 10.0
    s.x[follower], s.y[follower], s.speed[follower] = (
        400.0 - 0.5 * (s.length[leader] + s.length[follower]) - 20.0,
        4.0,
        25.0,
    )
    s.heading[[leader, follower]] = 0.0
    s.x[other] = 900.0
    first = None
    for frame in range(8):
        update_lanes(base.scene)
        before = base.metrics.fallbacks["emergency_braking"]
        step_background(base.scene, 0.1)
        base.scene.frame += 1
        if first is None and base.metrics.fallbacks["emergency_braking"] > before:
            first = frame
    assert first == round(reaction / 0.1)


def test_crowded_lane_windows_fall_back_to_the_nearest_nodes(monkeypatch):
    """When a target's x window holds more lane nodes than the model takes, the cpu backend picks the nearest ones
    by distance; on an uncrowded road that is the same set, so the plans do not change."""
    from tae_env import tae_policy

    env = make("TAE-Stress-v0", vehicles_count=20)
    env.reset(seed=1)
    env.step(1)
    s, policy = env.traffic, env.tae_policy
    states, mask = env.history.ordered()
    rows = np.flatnonzero(s.kind == TAE)
    sizes = np.stack([s.length, s.width], 1)
    n = len(rows)
    normal = policy.plan(states, mask, sizes, rows, np.full(n, np.nan), np.full(n, -1))
    crop = tae_policy.crop_and_windows

    def crowded(*args):
        *out, _ = crop(*args)
        return (*out, True)

    monkeypatch.setattr(tae_policy, "crop_and_windows", crowded)
    fallback = policy.plan(states, mask, sizes, rows, np.full(n, np.nan), np.full(n, -1))
    np.testing.assert_allclose(fallback["plan"], normal["plan"], atol=1e-4)
    np.testing.assert_allclose(fallback["u"], normal["u"], atol=1e-6)


def test_desired_speed_can_be_decoded_with_the_commanded_score():
    """With ``desired_speed_score`` "commanded" the desired speeds kept for the episode are those TAE decodes at
    each swept driver's offset score; "encoded" keeps those of the encoded score whatever the offset."""
    speeds = {}
    for mode in ("encoded", "commanded"):
        for offset in (0.0, 2.0):
            env = make("TAE-Stress-v0", vehicles_count=12, desired_speed_score=mode)
            env.reset(seed=3, options={"behavior": {"program": "sweep", "offset": offset}})
            rows = env.bg_rows
            speeds[mode, offset] = env.scene.drivers.v_desired[rows].copy()
            if mode == "commanded":
                d = env.scene.drivers
                states, mask = env.history.ordered()
                sizes = np.stack([env.traffic.length, env.traffic.width], 1)
                ctx = env.tae_policy.encode(states, mask, sizes, rows)
                want = env.tae_policy.decode(ctx, d.u_fixed[rows], np.zeros(len(rows), dtype=np.int64))
                np.testing.assert_allclose(speeds[mode, offset], want["v_desired"], rtol=1e-6)
    np.testing.assert_array_equal(speeds["encoded", 0.0], speeds["encoded", 2.0])
    np.testing.assert_array_equal(speeds["encoded", 0.0], speeds["commanded", 0.0])
    assert np.abs(speeds["commanded", 2.0] - speeds["commanded", 0.0]).max() > 1e-3
    with pytest.raises(ValueError, match="desired_speed_score"):
        make("TAE-Stress-v0", desired_speed_score="prior")


def test_v1_drives_with_its_own_checkpoint_and_the_latent_governed_defaults():
    """v1 defaults to TAE's lane-change decision under the population's safety test and desired speeds at the
    commanded score, with the v1 checkpoint; v0 keeps the gap rule, encoded desired speeds and its own checkpoint."""
    from generators.model_store import default_checkpoint_path
    from tae_env.tae_policy import load_model

    v1, v0 = make("TAE-Stress-v1"), make("TAE-Stress-v0")
    keys = ("lane_change_model", "desired_speed_score", "spawn_spacing", "lane_change_safety")
    assert tuple(v1.config[k] for k in keys) == ("decision", "commanded", "commanded", "population")
    assert tuple(v0.config[k] for k in keys) == ("gap_rule", "encoded", "prior", "none")
    assert v1.model is load_model(default_checkpoint_path("v1"))[0]
    assert v0.model is load_model(default_checkpoint_path("v0"))[0] and v0.model is not v1.model
    assert v1.model.cfg.kinematic_sampling and v1.model_metadata["lane_change_decision"]


@pytest.mark.parametrize("offset", [-2.0, 1.5])
def test_commanded_spawn_spacing_starts_each_driver_at_its_commanded_headway(offset):
    """With ``spawn_spacing`` "commanded" every TAE vehicle ahead of the ego's place starts at the front-to-front gap
    of its swept headway to the next vehicle of its lane queue (``max(tau v, 12 m)``; behind it the road's start may
    shrink the gaps); the ego starts where it does under ``sample`` on the same seed. With "prior" the gaps are
    those of the spawn's own draws, whatever the offset."""
    ref = make("TAE-Stress-v1", vehicles_count=20)
    ref.reset(seed=5, options={"behavior": {"program": "sample"}})
    env = make("TAE-Stress-v1", vehicles_count=20)
    env.reset(seed=5, options={"behavior": {"program": "sweep", "offset": offset}})
    s, d = env.traffic, env.scene.drivers
    mu, sigma = env.scene.tae_prior
    checked = 0
    moving = np.arange(s.n) < len(env.bg_rows) + 1
    for lane in np.unique(s.lane[env.bg_rows]):
        rows = np.flatnonzero(s.active & (s.lane == lane) & moving)
        rows = rows[np.argsort(s.x[rows])]
        for back, front in zip(rows[:-1], rows[1:], strict=True):
            if s.kind[back] == TAE and s.x[back] >= s.x[0]:
                want = max(np.exp(mu + sigma * d.u_fixed[back]) * s.speed[back], 12.0)
                assert s.x[front] - s.x[back] == pytest.approx(want, rel=1e-9)
                checked += 1
    assert checked >= 5
    ego = env.unwrapped.controlled_vehicles[0]
    np.testing.assert_allclose(ego.position, [s.x[0], s.y[0]])
    np.testing.assert_array_equal(ego.position, ref.unwrapped.controlled_vehicles[0].position)
    assert s.on_road[moving].all()
    states, _ = env.history.ordered()
    np.testing.assert_allclose(states[env.bg_rows, -1, 0], s.x[env.bg_rows])
    prior = make("TAE-Stress-v1", vehicles_count=20, spawn_spacing="prior")
    prior.reset(seed=5, options={"behavior": {"program": "sweep", "offset": offset}})
    same = make("TAE-Stress-v1", vehicles_count=20, spawn_spacing="prior")
    same.reset(seed=5, options={"behavior": {"program": "sweep", "offset": 0.0}})
    np.testing.assert_array_equal(prior.traffic.x, same.traffic.x)
