"""Intention authority of TAE's decoder, and the cue-free decoding that trains it.

**Authority** (:func:`intention_authority`): the windows of a split are encoded, then decoded three times with the
intention latent forced to keep, left and right (one-hot ``z_int``; the encoded score u and Gaussian latent kept).
A decoded trajectory *crosses* left (right) when its displacement at the last future step, along the leftward
normal of the target's nearest lane segment, exceeds (falls below minus) half that segment's width, the rule of
:func:`generators.lane_change_decision.future_crossing`. Per window class, per forced intention: the share crossing
left, the share crossing right and the mean leftward displacement (m) at the horizon. Classes:

- ``still_keep``: intention label keep and a mean lateral speed over the last second of history below
  ``STILL_LATERAL_MPS`` (a window with no lateral cue: what a behavior program turns into a lane change);
- ``crossing_left`` / ``crossing_right``: windows whose true future crosses left / right.

A decoder that executes its intention crosses in the forced direction on still-keep windows as often as on the
crossing ones, and keeps its lane on the crossing ones when forced to keep.

**Cue-free decoding** (:func:`lateral_cue_free`, used by training's ``intention_cue_dropout``): in the population
every lane change has an approach phase, so a lane-change window always carries its lateral drift in the history
(and in the lane kinematics of the context feature); the decoder can then fit the crossing from the drift alone and
learn nothing from ``z_int``. A cue-free window is the same window with the target's history moved onto the line
through its present position along its nearest lane segment (lateral offsets and lateral velocities removed, heading
set to the segment's direction); its present position, its neighbours, the lane graph and its true future are
unchanged. Decoded with its label, such a lane-change window can only find the crossing in ``z_int``.
"""

from __future__ import annotations

import torch
from torch.nn import functional as fnn

from generators.intention_metrics import leftward_velocity, target_lane_frame
from generators.labels import INTENTIONS
from generators.lane_change_decision import future_crossing
from generators.tae import N_INTENTIONS, TAE
from generators.tae_features import leader_state, model_inputs

#: Largest mean lateral speed (m/s) over the last second of history of a "still" keep window.
STILL_LATERAL_MPS = 0.1
WINDOW_CLASSES = ("still_keep", "crossing_left", "crossing_right")


def lateral_cue_free(inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A copy of model ``inputs`` whose ``target_hist`` [B, H, 5] has no lateral motion: every position projected onto
    the line through the present position along the nearest lane segment's direction, the velocities' components
    along its leftward normal removed and the heading set to the segment's (see the module docstring)."""
    frame = target_lane_frame(inputs)
    left = frame["left"].unsqueeze(1)  # [B, 1, 2]
    hist = inputs["target_hist"]
    pos, vel = hist[..., :2], hist[..., 2:4]
    present = pos[:, -1:]
    pos = pos - ((pos - present) * left).sum(-1, keepdim=True) * left
    vel = vel - (vel * left).sum(-1, keepdim=True) * left
    direction = frame["direction"]
    heading = torch.atan2(direction[:, 1], direction[:, 0]).unsqueeze(1).expand(-1, hist.shape[1]).unsqueeze(-1)
    return {**inputs, "target_hist": torch.cat([pos, vel, heading.to(hist.dtype)], dim=-1)}


@torch.no_grad()
def intention_authority(
    model: TAE, data: dict[str, torch.Tensor], max_windows: int | None = None, batch_size: int = 1024
) -> dict:
    """Crossing shares and mean leftward displacement at the horizon per window class and forced intention over
    the first ``max_windows`` windows of ``data`` (all by default; see the module docstring)."""
    model.eval()
    n = data["target_fut"].shape[0] if max_windows is None else min(max_windows, data["target_fut"].shape[0])
    label = data["intention_label"][:n].long()
    v_left = torch.from_numpy(leftward_velocity({k: v[:n] for k, v in data.items()}))
    still = (label == 0) & (v_left.abs() < STILL_LATERAL_MPS)
    lateral = {k: [] for k in INTENTIONS}
    side = {k: [] for k in INTENTIONS}
    true_side = []
    for s in range(0, n, batch_size):
        batch = {k: v[s : min(s + batch_size, n)] for k, v in data.items()}
        out = model(model_inputs(batch), rollout="numba", decode=False)
        frame = target_lane_frame(batch)
        true_side.append(torch.from_numpy(future_crossing(batch)))
        rows = out["u"].shape[0]
        for k, name in enumerate(INTENTIONS):
            z_int = fnn.one_hot(torch.full((rows,), k), N_INTENTIONS).float()
            latents = {"z_int": z_int, "u": out["u"], "z_gauss": out["z_gauss"]}
            traj = model.decode(latents, out["x"], out["lead"], rollout="numba")
            lateral[name].append((traj[:, -1] * frame["left"]).sum(-1))
            side[name].append(torch.from_numpy(future_crossing({**batch, "target_fut": traj})))
    true_side = torch.cat(true_side)
    masks = {"still_keep": still, "crossing_left": true_side == 1, "crossing_right": true_side == 2}
    report: dict = {"windows": n, "still_lateral_mps": STILL_LATERAL_MPS}
    for cls, mask in masks.items():
        entry: dict = {"windows": int(mask.sum())}
        for name in INTENTIONS:
            lat, crossed = torch.cat(lateral[name])[mask], torch.cat(side[name])[mask]
            entry[f"forced_{name}"] = {
                "share_crossing_left": float((crossed == 1).float().mean()) if mask.any() else None,
                "share_crossing_right": float((crossed == 2).float().mean()) if mask.any() else None,
                "mean_leftward_m": float(lat.mean()) if mask.any() else None,
            }
        report[cls] = entry
    return report


def cue_free_decoding(
    model: TAE,
    inputs: dict[str, torch.Tensor],
    intention: torch.Tensor,
    score: torch.Tensor,
    has_score: torch.Tensor,
) -> torch.Tensor:
    """Future [R, F, 2] (m) of R windows' :func:`lateral_cue_free` inputs, decoded with ``intention`` [R] (class
    index) as a one-hot ``z_int``, the standard score ``score`` [R] where ``has_score`` [R] (else the encoded one)
    and the encoded Gaussian latent, all encoded from the cue-free inputs (differentiable: for training)."""
    cue_free = lateral_cue_free(inputs)
    lead = leader_state(cue_free)
    x = model.features(cue_free, lead)
    z = model.encode_features(x, lead)
    latents = {
        "z_int": fnn.one_hot(intention, N_INTENTIONS).to(x.dtype),
        "u": torch.where(has_score.unsqueeze(-1), score.unsqueeze(-1), z["u"]),
        "z_gauss": z["z_gauss"],
    }
    return model.decode(latents, x, lead)
