"""Array view of a highway-env road: lane centrelines as functions of x, and vectorized lane lookup.

Every lane of the roads used here (highway-env's straight roads and its merge road) runs along +x, so each lane is
stored as a centreline y(x) sampled every ``SAMPLE_M`` metres. Locating all vehicles is then one interpolation per
lane, not a call per vehicle.
"""

from __future__ import annotations

import numpy as np

from tae_env.traffic import clip

SAMPLE_M = 2.0


class LaneTable:
    """Centrelines of all lanes of a road network.

    Attributes:
        index: highway-env lane index ``(from, to, id)`` of each lane number.
        x, y, heading: per lane, [S] samples of the centreline (m, m, rad), x increasing.
        x_start, x_end: [L] x range of each lane (m).
        width: [L] lane widths (m).
        successor: [L] lane number continuing each lane (-1 = the lane ends).
        left, right: [L] neighbouring lane numbers on the same road segment (-1 = none).
    """

    def __init__(self, network) -> None:
        self.index: list[tuple] = []
        xs, ys, hs, widths = [], [], [], []
        for _from, tos in network.graph.items():
            for _to, lanes in tos.items():
                for i, lane in enumerate(lanes):
                    n = max(2, int(np.ceil(lane.length / SAMPLE_M)) + 1)
                    s = np.linspace(0.0, lane.length, n)
                    pts = np.array([lane.position(v, 0.0) for v in s])
                    if np.any(np.diff(pts[:, 0]) <= 0):
                        raise ValueError(f"lane {(_from, _to, i)} does not run along +x; TAE-Stress roads must")
                    xs.append(pts[:, 0])
                    ys.append(pts[:, 1])
                    hs.append(np.array([lane.heading_at(v) for v in s]))
                    widths.append(lane.width_at(0.0))
                    self.index.append((_from, _to, i))
        self.x, self.y, self.heading = xs, ys, hs
        self.n_lanes = len(xs)
        self.x_start = np.array([x[0] for x in xs])
        self.x_end = np.array([x[-1] for x in xs])
        self.width = np.array(widths, dtype=float)
        number = {idx: k for k, idx in enumerate(self.index)}
        self.successor = np.full(self.n_lanes, -1, dtype=np.int64)
        self.left = np.full(self.n_lanes, -1, dtype=np.int64)
        self.right = np.full(self.n_lanes, -1, dtype=np.int64)
        for k, (_from, _to, i) in enumerate(self.index):
            for j, (f2, _t2, _i2) in enumerate(self.index):
                if f2 == _to and abs(self.x_start[j] - self.x_end[k]) < 1.0 and abs(ys[j][0] - ys[k][-1]) < 1.0:
                    self.successor[k] = j
            self.left[k] = number.get((_from, _to, i - 1), -1)
            self.right[k] = number.get((_from, _to, i + 1), -1)
        self.road_end_x = float(self.x_end.max())
        # each lane continued through its successors, so that a centreline ahead follows the road
        self.ahead_x, self.ahead_y, self.ahead_h = [], [], []
        for k in range(self.n_lanes):
            chain, j = [k], int(self.successor[k])
            while j >= 0 and j not in chain:
                chain.append(j)
                j = int(self.successor[j])
            self.ahead_x.append(np.concatenate([xs[c] for c in chain]))
            self.ahead_y.append(np.concatenate([ys[c] for c in chain]))
            self.ahead_h.append(np.concatenate([hs[c] for c in chain]))
        self.straight = np.array([np.ptp(h) < 1e-9 and np.ptp(y) < 1e-9 for h, y in zip(hs, ys, strict=True)])
        self.y0 = np.array([y[0] for y in ys])
        self.h0 = np.array([h[0] for h in hs])
        # straight parallel lanes over the same x range, equally spaced in y by their width (highway-env's highway):
        # lane lookup is then a rounding
        order_ok = self.n_lanes > 0 and bool(np.all(np.diff(self.y0) > 0))
        self.parallel_straight = bool(
            order_ok
            and self.straight.all()
            and np.allclose(self.h0, 0.0)
            and np.allclose(self.x_start, self.x_start[0])
            and np.allclose(self.x_end, self.x_end[0])
            and np.allclose(self.width, self.width[0])
            and np.allclose(np.diff(self.y0), self.width[0])
        )
        if self.parallel_straight:  # first centreline y, lane width, x range (m) as floats for locate
            self._grid = (float(self.y0[0]), float(self.width[0]), float(self.x_start[0]), float(self.x_end[0]))

    def centre(self, lane: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centreline y (m) and heading (rad) at ``x`` [N] of lanes ``lane`` [N] continued through their
        successors (beyond the last one, the centreline is extended at its end value)."""
        if self.parallel_straight:
            return self.y0[lane].copy(), self.h0[lane].copy()
        y = np.empty(len(x))
        h = np.empty(len(x))
        for k in np.unique(lane):
            sel = lane == k
            y[sel] = np.interp(x[sel], self.ahead_x[k], self.ahead_y[k])
            h[sel] = np.interp(x[sel], self.ahead_x[k], self.ahead_h[k])
        return y, h

    def locate(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        """Nearest lane of each point.

        Args:
            x, y: [N] positions (m).

        Returns:
            lane [N] (-1 where no lane covers x), signed lateral offset [N] from its centreline (m, + = right),
            on_road [N] (the point lies within a lane's width), the lane's centreline y [N] (m) and heading [N] (rad)
            at x.
        """
        if self.parallel_straight:
            y0, width, x_start, x_end = self._grid
            k = clip(np.rint((y - y0) / width).astype(np.int64), 0, self.n_lanes - 1)
            centre = self.y0[k]
            inside = (x >= x_start) & (x <= x_end)
            lane = np.where(inside, k, -1)
            on_road = inside & (np.abs(y - centre) <= 0.5 * width + 1e-9)
            return lane, y - centre, on_road, centre, np.where(inside, self.h0[k], 0.0)
        best = np.full(len(x), np.inf)
        lane = np.full(len(x), -1, dtype=np.int64)
        centre = y.astype(float).copy()
        heading = np.zeros(len(x))
        for k in range(self.n_lanes):
            inside = (x >= self.x_start[k]) & (x <= self.x_end[k])
            if not inside.any():
                continue
            yc = self.y0[k] if self.straight[k] else np.interp(x, self.x[k], self.y[k])
            d = np.abs(y - yc)
            better = inside & (d < best)
            best = np.where(better, d, best)
            centre = np.where(better, yc, centre)
            lane = np.where(better, k, lane)
            if self.straight[k]:
                heading = np.where(better, self.heading[k][0], heading)
            else:
                heading = np.where(better, np.interp(x, self.x[k], self.heading[k]), heading)
        on_road = (lane >= 0) & (best <= 0.5 * self.width[lane.clip(0)] + 1e-9)
        return lane, y - centre, on_road, centre, heading

    def lane_exists(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """[N] bool: some lane centreline lies within half a lane width of (x, y)."""
        return self.locate(x, y)[2]

    def chains(self) -> list[list[int]]:
        """Maximal successor chains of lanes starting at lanes without a predecessor (the spawn lanes)."""
        has_pre = np.zeros(self.n_lanes, dtype=bool)
        has_pre[self.successor[self.successor >= 0]] = True
        out = []
        for k in np.flatnonzero(~has_pre):
            chain = [int(k)]
            while self.successor[chain[-1]] >= 0 and len(chain) <= self.n_lanes:
                chain.append(int(self.successor[chain[-1]]))
            out.append(chain)
        return out

    def chain_centre(self, chain: list[int], x: np.ndarray) -> np.ndarray:
        """Centreline y (m) of a lane chain at ``x`` [N]."""
        cx = np.concatenate([self.x[k] for k in chain])
        cy = np.concatenate([self.y[k] for k in chain])
        order = np.argsort(cx, kind="stable")
        return np.interp(x, cx[order], cy[order])
