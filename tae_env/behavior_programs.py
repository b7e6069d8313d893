"""Behavior programs: each TAE driver's aggressiveness score, desired speed and intention for the episode
(``sample``, ``encode``, ``sweep``, ``fixed``), changes of them during the episode, and the reset's behavior table;
functions over a :class:`tae_env.scene.Scene`."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from tae_env.config import INTENTIONS
from tae_env.lane_changes import start_lane_changes
from tae_env.scene import Scene
from tae_env.spawning import respace_to_commanded
from tae_env.traffic import TAE


def assign_behaviors(scene: Scene, spec: Mapping[str, Any], spawn_u: np.ndarray, spawn_chain: np.ndarray) -> None:
    """Set each TAE vehicle's aggressiveness score, desired speed and intention mode for the episode.

    Intention state per row (``scene.drivers``): ``intention`` -1 = free (the lane-change process decides, see
    :func:`tae_env.lane_changes.lane_change_process`), 0 = keep, 1 / 2 = a lane change left / right, commanded or
    drawn; ``baseline`` is what a row returns to after a lane change (-1 free, or 0 for an explicit keep).

    Args:
        spec: the episode's validated behavior spec; spawn_u: [N moving rows] the scores drawn at spawn;
        spawn_chain: [N moving rows] their lane chains (with ``spawn_spacing="commanded"`` the queues are respaced to
        the commanded headways, :func:`tae_env.spawning.respace_to_commanded`).
    """
    s = scene.traffic
    d = scene.drivers
    n = s.n
    mu, sigma = scene.tae_prior
    tae_rows = np.flatnonzero(s.kind == TAE)
    scene.tracking.reset_context = None
    if not len(tae_rows):
        return
    states, mask = scene.history.ordered()
    sizes = np.stack([s.length, s.width], 1)
    with scene.policy.session():  # one setting of the thread limits for both calls
        ctx = scene.policy.encode(states, mask, sizes, tae_rows)
        enc = scene.policy.decode(ctx, np.full(len(tae_rows), np.nan), np.zeros(len(tae_rows), dtype=np.int64))
    scene.tracking.reset_context = ctx  # the first replan happens at the same instant: reuse it
    u_enc = np.full(n, np.nan)
    u_enc[tae_rows] = enc["u"]
    d.v_desired[tae_rows] = enc["v_desired"]  # the driver's desired speed, kept for the episode (see below)
    d.u_fixed[tae_rows] = u_enc[tae_rows]  # encode: the most likely value, fixed for the episode
    d.change_probs[tae_rows] = enc["window_intention_probs"]
    dist = np.hypot(s.x[tae_rows] - s.x[0], s.y[tae_rows] - s.y[0])
    order = tae_rows[np.argsort(dist, kind="stable")]
    k = len(order) if spec["affected"] == "all" else min(int(spec["affected"]), len(order))
    chosen = order[:k]
    d.program[chosen] = spec["program"]
    prog = spec["program"]
    if prog == "sweep":
        d.u_fixed[chosen] = u_enc[chosen] - spec["offset"]  # score = -u: +offset = more aggressive
        if spec["intention"] is not None:
            d.intention[chosen] = INTENTIONS.index(spec["intention"])
            if spec["intention"] == "keep":
                d.baseline[chosen] = 0
    elif prog == "sample":
        d.u_fixed[chosen] = spawn_u[chosen]
        d.use_prior_rates[chosen] = True
    elif prog == "fixed":
        values = spec["values"]
        for i, r in enumerate(chosen):
            v = values[min(i, len(values) - 1)]
            if "headway_s" in v:
                d.u_fixed[r] = (math.log(v["headway_s"]) - mu) / sigma
            else:
                d.u_fixed[r] = -v["aggressiveness"]
            d.intention[r] = INTENTIONS.index(v["intention"])
            if v["intention"] == "keep":
                d.baseline[r] = 0
    if scene.config["desired_speed_score"] == "commanded":
        with scene.policy.session():
            commanded = scene.policy.decode(ctx, d.u_fixed[tae_rows], np.zeros(len(tae_rows), dtype=np.int64))
        d.v_desired[tae_rows] = commanded["v_desired"]
    if scene.config["spawn_spacing"] == "commanded":
        respace_to_commanded(scene, spawn_chain)
    start_lane_changes(scene, tae_rows[d.intention[tae_rows] > 0], count_infeasible=True)
    d.initial_intention[:] = d.intention


def behavior_table(scene: Scene, rows: np.ndarray) -> list[dict]:
    """The reset info's ``behaviors``: per background row its controller and, for TAE vehicles, program,
    aggressiveness (prior sigma), time headway (s), initial intention and the source of its lane-change rates."""
    s, d = scene.traffic, scene.drivers
    mu, sigma = scene.tae_prior
    out = []
    for r in rows:
        entry: dict[str, Any] = {"id": int(r), "controller": "tae" if s.kind[r] == TAE else "idm"}
        if s.kind[r] == TAE:
            u = float(d.u_fixed[r])
            entry.update(
                {
                    "program": str(d.program[r]),
                    "aggressiveness": -u,
                    "headway_s": float(math.exp(mu + sigma * u)),
                    "intention": "free" if d.initial_intention[r] < 0 else INTENTIONS[d.initial_intention[r]],
                    "lane_change_rates": "data" if d.use_prior_rates[r] else "tae",
                }
            )
        out.append(entry)
    return out


def set_behavior(scene: Scene, rows, aggressiveness, intention) -> tuple[np.ndarray, np.ndarray]:
    """Set the behavior latents of TAE vehicles from now on (see :meth:`tae_env.env.TAEStressEnv.set_behavior`).

    Returns the rows changed [R] (the live ones among ``rows``) and their aggressiveness [R] (prior sigma).
    """
    s, d = scene.traffic, scene.drivers
    rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
    agg = np.broadcast_to(np.asarray(aggressiveness, dtype=float), rows.shape)
    want = np.broadcast_to(np.asarray(intention, dtype=np.int64), rows.shape)
    if len(np.unique(rows)) != len(rows):
        raise ValueError(f"rows {rows.tolist()} must not repeat; pass each row once")
    if ((rows < 0) | (rows >= s.n)).any() or (s.kind[rows] != TAE).any():
        raise ValueError(f"rows {rows.tolist()} must all be TAE background vehicles (kind TAE); see bg_rows")
    if not np.isfinite(agg).all():
        raise ValueError(f"aggressiveness {agg.tolist()} must be finite")
    if ((want < 0) | (want > 2)).any():
        raise ValueError(f"intention {want.tolist()} must be 0 (keep), 1 (left) or 2 (right)")
    live = s.active[rows] & ~s.crashed[rows]
    rows, agg, want = rows[live], agg[live], want[live]
    if not len(rows):
        return rows, agg
    d.u_fixed[rows] = -agg
    d.program[rows] = "set_behavior"
    d.use_prior_rates[rows] = False
    d.baseline[rows] = 0
    starts = (want > 0) & (d.intention[rows] != want)
    keep = rows[want == 0]
    d.intention[keep] = 0
    d.lane_change_active[keep] = False
    d.intention[rows[starts]] = want[starts]
    start_lane_changes(scene, rows[starts], count_infeasible=True)
    return rows, agg
