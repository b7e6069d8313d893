"""Spawning: the ego and the background vehicles queued in lanes with time headways drawn from TAE's prior."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.vehicle.kinematics import Vehicle

from generators.errors import BadInput
from tae_env import traffic
from tae_env.metrics import EpisodeMetrics
from tae_env.road_geometry import LaneTable
from tae_env.scene import OBSTACLE, DriverState, EpisodeKinds, LaneContext, Scene
from tae_env.tae_policy import TAEPolicy
from tae_env.traffic import EGO, IDM, TAE, HistoryBuffer, TrafficState


@dataclass
class SpawnDraws:
    """The random draws of a spawn that the episode reports.

    Attributes:
        spawn_u: [rows spawned] score u of each spawned row's spawn headway (row 0 = the ego's spacing).
        spawn_draws: [1 + vehicles_count] the scores drawn at spawn (0 = the ego's spacing), spawned or not.
        proposal_tilted: ids into ``spawn_draws`` drawn from the importance-sampling proposal.
        log_likelihood_ratio: ln p/q of the episode's draws (0 without a proposal).
        spawned_count: background vehicles that fit on the road.
        spawn_chain: [rows spawned] the lane chain (index into ``LaneTable.chains()``) each row is queued in.
    """

    spawn_u: np.ndarray
    spawn_draws: np.ndarray
    proposal_tilted: np.ndarray
    log_likelihood_ratio: float
    spawned_count: int
    spawn_chain: np.ndarray


#: Smallest front-to-front spawn gap (m) at density 1.
MIN_SPAWN_GAP_M = 12.0


def queue_gap(tau_s: np.ndarray | float, speed_mps: np.ndarray | float, density: float) -> np.ndarray:
    """Front-to-front spawn gap (m) behind a vehicle of time headway ``tau_s`` at ``speed_mps`` (arrays broadcast):
    ``max(tau v, MIN_SPAWN_GAP_M) / density``."""
    return np.maximum(np.asarray(tau_s) * np.asarray(speed_mps), MIN_SPAWN_GAP_M) / density


def queue_members(chain_of: np.ndarray, ego_chain: int, c: int, ego_spawn_fraction: float) -> list[int]:
    """Vehicle ids (0 = ego, background i + 1) of chain ``c``'s spawn queue, from the back."""
    members = list(np.flatnonzero(chain_of == c) + 1)
    if c == ego_chain:
        members.insert(int(round(ego_spawn_fraction * len(members))), 0)
    return members


def nearest_in_queue(
    lanes: LaneTable,
    mu: float,
    cfg: Mapping[str, Any],
    chains: list,
    chain_of: np.ndarray,
    ego_chain: int,
    jitter: np.ndarray,
    k: int | str,
) -> np.ndarray:
    """Ids of the ``k`` background vehicles ("all" = every one) nearest the ego's place in the spawn queues, by
    nominal positions (every gap at the prior's median headway ``exp(mu)`` s and 25 m/s, plus 5 m per chain apart),
    so that the choice does not depend on the aggressiveness draws."""
    if k == "all":
        return np.arange(1, len(chain_of) + 1)
    gap = float(queue_gap(math.exp(mu), 25.0, cfg["vehicles_density"]))
    nominal = np.zeros(len(chain_of) + 1)
    lane_apart = np.zeros(len(chain_of) + 1)
    for c, chain in enumerate(chains):
        members = queue_members(chain_of, ego_chain, c, cfg["ego_spawn_fraction"])
        nominal[members] = lanes.x_start[chain[0]] + jitter[c] + gap * np.arange(len(members))
        lane_apart[members] = abs(c - ego_chain)
    dist = np.abs(nominal[1:] - nominal[0]) + 5.0 * lane_apart[1:]
    return np.argsort(dist, kind="stable")[: int(k)] + 1


def spawn_scene(
    rng: np.random.Generator,
    cfg: Mapping[str, Any],
    scenario: str,
    lanes: LaneTable,
    policy: TAEPolicy,
    spec: Mapping[str, Any],
    obstacles: list,
) -> tuple[Scene, SpawnDraws]:
    """Place the ego and the background vehicles in lane queues with prior-drawn time headways.

    Args:
        rng: the env's generator (draw order: ego lane, chains, speeds, scores, IDM share, queue jitter, then the
            defensive mixture's choices).
        cfg: the env's validated config; scenario: "highway" or "merge"; lanes: the road's lane table.
        policy: TAE (its prior mu, sigma); spec: the episode's behavior spec; obstacles: highway-env obstacles.

    Returns:
        The new scene (drivers free, history backfilled at constant velocity) and the spawn's draws.
    """
    mu, sigma = policy.mu, policy.sigma
    lt = lanes
    chains = lt.chains()
    if scenario == "merge":
        ego_chain = next(i for i, c in enumerate(chains) if lt.index[c[0]] == ("a", "b", 1))
    else:
        lane_id = cfg["initial_lane_id"]
        ego_chain = int(lane_id) if lane_id is not None else int(rng.integers(len(chains)))
    n_bg = int(cfg["vehicles_count"])
    chain_of = rng.integers(len(chains), size=n_bg)
    speeds = rng.uniform(Vehicle.DEFAULT_INITIAL_SPEEDS[0], Vehicle.DEFAULT_INITIAL_SPEEDS[1], size=n_bg)
    u_spawn = rng.standard_normal(n_bg + 1)
    idm = rng.random(n_bg) < cfg["idm_share"]
    jitter = rng.uniform(0.0, 20.0, size=len(chains))
    # an importance-sampling proposal: the tilted background draws come from N(-shift, 1), not N(0, 1) (with
    # ``defensive`` alpha from the mixture alpha N(0, 1) + (1 - alpha) N(-shift, 1))
    shift = spec["shift"] if spec["program"] == "sample" else 0.0
    tilted = np.zeros(n_bg + 1, dtype=bool)
    if shift != 0.0:
        tilted[nearest_in_queue(lt, mu, cfg, chains, chain_of, ego_chain, jitter, spec["shift_vehicles"])] = True
    alpha = spec["defensive"] if shift != 0.0 else 0.0
    if alpha > 0.0:  # a defensive mixture: each tilted draw is an untilted one with probability alpha
        shifted = np.flatnonzero(tilted)[rng.random(int(tilted.sum())) >= alpha]
        u_spawn[shifted] -= shift
    else:
        u_spawn[tilted] -= shift
    proposal_tilted = np.flatnonzero(tilted)
    spawn_draws = u_spawn.copy()
    # ln p/q per tilted draw: q/p = alpha + (1 - alpha) exp(-shift u - shift^2 / 2), the N(-shift, 1) part's ratio
    ln_q_over_p = -shift * u_spawn[tilted] - 0.5 * shift * shift
    if alpha > 0.0:
        ln_q_over_p = np.logaddexp(math.log(alpha), math.log1p(-alpha) + ln_q_over_p)
    log_likelihood_ratio = float(np.sum(-ln_q_over_p))
    tau = np.exp(mu + sigma * u_spawn)
    # queue per chain, from the back: (vehicle, is_ego); the ego sits at ego_spawn_fraction of its queue
    speed_all = np.concatenate([[25.0], speeds])
    gap = queue_gap(tau, speed_all, cfg["vehicles_density"])
    xs = np.full(n_bg + 1, np.nan)
    for c, chain in enumerate(chains):
        members = queue_members(chain_of, ego_chain, c, cfg["ego_spawn_fraction"])
        x = lt.x_start[chain[0]] + 10.0 + jitter[c]
        end = lt.x_end[chain[-1]] - 80.0
        for m in members:
            if x > end and m != 0:
                continue  # the lane is full: this vehicle is not spawned
            xs[m] = x
            x += gap[m]
    spawned = np.isfinite(xs)
    if not spawned[0]:
        raise BadInput("the ego does not fit on the road; lower vehicles_count or vehicles_density")
    if scenario == "highway":
        xs -= np.nanmin(xs) - 10.0
    rows = np.concatenate([[0], np.flatnonzero(spawned[1:]) + 1])
    n = len(rows) + len(obstacles)
    s = TrafficState(n)
    chain_all = np.concatenate([[ego_chain], chain_of])
    s.x[: len(rows)] = xs[rows]
    for c, chain in enumerate(chains):
        on = chain_all[rows] == c
        s.y[: len(rows)][on] = lt.chain_centre(chain, xs[rows][on])
    s.speed[: len(rows)] = speed_all[rows]
    s.active[: len(rows)] = True
    s.kind[0] = EGO
    s.kind[1 : len(rows)] = np.where(idm[rows[1:] - 1], IDM, TAE)
    s.target_speed[: len(rows)] = speed_all[rows]
    lane, off, on_road, centre, lane_heading = lt.locate(s.x, s.y)
    s.heading[: len(rows)] = lane_heading[: len(rows)]
    for k, ob in enumerate(obstacles):
        r = len(rows) + k
        s.x[r], s.y[r] = ob.position
        s.heading[r] = ob.heading
        s.length[r], s.width[r] = ob.LENGTH, ob.WIDTH
        s.active[r] = True
        s.kind[r] = OBSTACLE
    s.lane, s.lane_offset, s.on_road = lane, off, on_road
    # kinds and sizes are fixed for the episode: masks and the leader reach are computed once
    kinds = EpisodeKinds.of(s)
    lead, lead_gap = traffic.leaders(s, kinds.leader_reach)
    history = HistoryBuffer(n)
    history.backfill(s)
    scene = Scene(
        traffic=s,
        drivers=DriverState.empty(n),
        history=history,
        lane_context=LaneContext(centre_y=centre, heading=lane_heading, lead=lead, lead_gap=lead_gap),
        kinds=kinds,
        lanes=lt,
        policy=policy,
        metrics=EpisodeMetrics(cfg["risky_distance"]),
        config=cfg,
    )
    draws = SpawnDraws(
        spawn_u=u_spawn[rows],
        spawn_draws=spawn_draws,
        proposal_tilted=proposal_tilted,
        log_likelihood_ratio=log_likelihood_ratio,
        spawned_count=len(rows) - 1,
        spawn_chain=chain_all[rows],
    )
    return scene, draws


def respace_to_commanded(scene: Scene, spawn_chain: np.ndarray) -> None:
    """Move every spawned vehicle along its lane chain so that each TAE vehicle starts at the front-to-front gap of
    its commanded time headway (``scene.drivers.u_fixed``, after the behavior program): ``max(tau v, 12 m) /
    vehicles_density``, as :func:`spawn_scene` spaces the prior's draws; the gaps behind the ego and IDM vehicles
    are unchanged. The ego never moves (every setting of a seed starts it at the same place, as the replay ego
    needs): in each queue the vehicle nearest the ego's x stays, those ahead and behind are respaced from it, and a
    part that would run past its chain's end less 80 m, or before its start plus 10 m, has its gaps shrunk by a
    common factor. Order, lanes and speeds are kept. The history is backfilled anew at constant velocity, and the
    next replan encodes the new layout.

    Args:
        scene: a scene just spawned and with behaviors assigned (before the first replan).
        spawn_chain: [moving rows] each row's chain (:attr:`SpawnDraws.spawn_chain`).
    """
    s, lt = scene.traffic, scene.lanes
    mu, sigma = scene.tae_prior
    density = scene.config["vehicles_density"]
    n_moving = len(spawn_chain)
    x_ego = s.x[0]
    for c, chain in enumerate(lt.chains()):
        rows = np.flatnonzero(spawn_chain == c)
        if len(rows) < 2:
            continue
        rows = rows[np.argsort(s.x[rows], kind="stable")]  # from the back
        gaps = np.diff(s.x[rows])  # gaps[k]: from rows[k] to rows[k + 1]
        tae = s.kind[rows[:-1]] == TAE
        tau = np.exp(mu + sigma * scene.drivers.u_fixed[rows[:-1]])
        gaps[tae] = queue_gap(tau[tae], s.speed[rows[:-1]][tae], density)
        k = int(np.argmin(np.abs(s.x[rows] - x_ego)))  # the anchor (the ego itself in its own queue)
        x0 = s.x[rows[k]]
        ahead, behind = gaps[k:], gaps[:k][::-1]
        room_ahead = lt.x_end[chain[-1]] - 80.0 - x0
        room_behind = x0 - (lt.x_start[chain[0]] + 10.0)
        if ahead.sum() > room_ahead:
            ahead = ahead * max(room_ahead, 0.0) / ahead.sum()
        if behind.sum() > room_behind:
            behind = behind * max(room_behind, 0.0) / behind.sum()
        s.x[rows[k + 1 :]] = x0 + np.cumsum(ahead)
        s.x[rows[:k][::-1]] = x0 - np.cumsum(behind)
        s.y[rows] = lt.chain_centre(chain, s.x[rows])
    lane, off, on_road, centre, lane_heading = lt.locate(s.x, s.y)
    moving = np.arange(n_moving)
    s.heading[moving] = lane_heading[moving]
    s.lane, s.lane_offset, s.on_road = lane, off, on_road
    ctx = scene.lane_context
    ctx.centre_y, ctx.heading = centre, lane_heading
    ctx.lead, ctx.lead_gap = traffic.leaders(s, scene.kinds.leader_reach)
    scene.history.backfill(s)
    scene.tracking.reset_context = None


def make_ego(action_type, road, s: TrafficState, ego_vehicle_type: str | None):
    """The ego as a highway-env vehicle at row 0 of ``s`` (of the action type's class, or ``ego_vehicle_type``)."""
    from highway_env.vehicle.graphics import VehicleGraphics

    ego_cls = action_type.vehicle_class
    ego = ego_cls(road, np.array([s.x[0], s.y[0]]), float(s.heading[0]), float(s.speed[0]))
    if ego_vehicle_type is not None:
        try:
            ego = utils.class_from_path(ego_vehicle_type).create_from(ego)
        except (ImportError, AttributeError, ValueError) as exc:
            raise BadInput(
                f"config['ego_vehicle_type'] = {ego_vehicle_type!r} is not a highway-env vehicle class "
                f"path ({exc}); e.g. 'highway_env.vehicle.behavior.IDMVehicle'"
            ) from exc
    ego.color = VehicleGraphics.EGO_COLOR  # also for IDM egos, which highway-env would draw like IDM traffic
    return ego
