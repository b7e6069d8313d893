"""Rendering: background vehicles coloured by aggressiveness and, optionally, their TAE plans over highway-env's
viewer."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tae_env.traffic import TAE, TrafficState

#: Colour of the IDM background vehicles (RGB).
IDM_COLOUR = (100, 200, 255)


def aggressiveness_colour(score: float) -> tuple[int, int, int]:
    """RGB from defensive (blue, score -2) through neutral (yellow, 0) to aggressive (red, +2)."""
    t = float(np.clip((score + 2.0) / 4.0, 0.0, 1.0))
    if t < 0.5:
        k = t / 0.5
        return int(60 + 195 * k), int(120 + 100 * k), int(230 - 180 * k)
    k = (t - 0.5) / 0.5
    return 255, int(220 - 190 * k), int(50 - 20 * k)


def colour_background(objects: Sequence, rows: np.ndarray, s: TrafficState, u_fixed: np.ndarray) -> None:
    """Colour each background vehicle object (of row ``rows[i]``): TAE by aggressiveness ``-u_fixed``, IDM blue."""
    for obj, r in zip(objects, rows, strict=True):
        obj.color = aggressiveness_colour(-u_fixed[r]) if s.kind[r] == TAE else IDM_COLOUR


def draw_plans(viewer, objects: Sequence, rows: np.ndarray, s: TrafficState) -> None:
    """Draw every third point of each background vehicle's current plan onto the viewer's surface."""
    import pygame

    surface = viewer.sim_surface
    for obj, r in zip(objects, rows, strict=True):
        if not (s.active[r] and s.plan_ok[r]):
            continue
        pts = [surface.vec2pix(p) for p in s.plan[r, ::3]]
        pygame.draw.lines(surface, obj.color or (200, 200, 200), False, pts, 2)
    if not viewer.offscreen:
        viewer.screen.blit(surface, (0, 0))
