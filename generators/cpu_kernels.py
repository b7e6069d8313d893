"""The compiled loops of :class:`generators.cpu_inference.CpuTAE`: TAE's closed-loop encoder and decoder for many
agents of one scene, and each target's lane-node window.

Everything between the matrix products (the history features, each convolution's im2col, group norm and ReLU, the
neighbour search, both attentions, the decoder's last layers and the car-following rollout) runs as loops compiled
by numba that read and write each value once; the products go to BLAS.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.linalg.cython_blas  # noqa: F401 - the BLAS numba's products call, loaded now so thread limits see it

from generators.car_following import DT_S, MIN_GAP_M, follow_leader, sample_position, sample_times
from generators.tae_features import LEADER_LATERAL_M, NO_LEADER_GAP_M, POS_SCALE_M, SPEED_SCALE_MPS

GROUP_NORM_EPS = 1e-5

#: Compiled with IEEE semantics for NaN and inf (the kernels use both) but free to reorder sums, so that loops
#: over channels vectorize. The kernels hold the GIL: a model's scratch buffers are shared by its calls, so two
#: threads must not run one model at once.
FASTMATH_FLAGS = {"reassoc", "contract", "nsz", "arcp"}
_jit = numba.njit(cache=True, fastmath=FASTMATH_FLAGS)
#: The car-following kernel and its sampling grid, compiled from the source of
#: :func:`generators.car_following.follow_leader` (one implementation of the law for inference) with the flags
#: above, for the decoder below, whose numbers they keep. Not cached: numba's cache key ignores the fastmath flags,
#: so a cached copy would be mistaken for the IEEE one. They are inlined into the decoder at numba's IR level: called
#: as separate functions, the decoder compiled in a process gave other last bits than the same decoder loaded from
#: numba's cache (a user's first process after an install differed from later ones). The decoder's own cache holds
#: them, and numba invalidates it when this file changes, not when car_following.py does: after editing the law
#: there, delete generators/__pycache__/cpu_kernels*.nbi (or touch this file).
_jit_fast_uncached = numba.njit(cache=False, fastmath=FASTMATH_FLAGS, inline="always")
_follow_leader = _jit_fast_uncached(follow_leader.py_func)
_sample_times = _jit_fast_uncached(sample_times.py_func)
_sample_position = _jit_fast_uncached(sample_position.py_func)


# --- compiled kernels -----------------------------------------------------------------------------------------
@_jit
def _put_row(cols, v, t, width, dil, row):  # pragma: no cover - compiled
    """Write frame t's channels ``row`` [width] into the im2col [V, H, 3 * width + 1] of a kernel-3 convolution of
    dilation ``dil``: ``cols[v, t', k * width + c]`` holds channel c of frame ``t' + (k - 1) * dil``. The rows out of
    the history (zero padding) and the last column (ones, for the bias) are never written: the buffers are made
    with them (:meth:`generators.cpu_inference.CpuTAE._cnn`)."""
    h = cols.shape[1]
    for c in range(width):
        cols[v, t, width + c] = row[c]
    if t + dil < h:
        for c in range(width):
            cols[v, t + dil, c] = row[c]
    if t >= dil:
        for c in range(width):
            cols[v, t - dil, 2 * width + c] = row[c]


@_jit
def _input_cols(states, mask, pos_scale, speed_scale, cols):  # pragma: no cover - compiled
    """The history CNN's input of every vehicle (x, y relative to the present position / pos_scale, vx, vy /
    speed_scale, cos and sin of heading, all masked, then the mask) into the first layer's im2col [V, H, 22]."""
    v_count, h = mask.shape
    row = np.empty(7, np.float32)
    for v in range(v_count):
        x0 = states[v, h - 1, 0]
        y0 = states[v, h - 1, 1]
        for t in range(h):
            m = np.float32(1.0) if mask[v, t] else np.float32(0.0)
            row[0] = (states[v, t, 0] - x0) * pos_scale * m
            row[1] = (states[v, t, 1] - y0) * pos_scale * m
            row[2] = states[v, t, 2] * speed_scale * m
            row[3] = states[v, t, 3] * speed_scale * m
            row[4] = np.cos(states[v, t, 4]) * m
            row[5] = np.sin(states[v, t, 4]) * m
            row[6] = m
            _put_row(cols, v, t, 7, 1, row)


@_jit
def _norm_affine(y, gamma, beta, v, scale, shift):  # pragma: no cover - compiled
    """GroupNorm (one group) of ``y[v]`` [H, C] (bias included) as a per-channel affine map y * scale + shift."""
    flat = y[v].ravel()
    n = flat.shape[0]
    s = 0.0
    q = 0.0
    for i in range(n):
        val = np.float64(flat[i])
        s += val
        q += val * val
    mean = s / n
    inv = 1.0 / np.sqrt(max(q / n - mean * mean, 0.0) + GROUP_NORM_EPS)
    for k in range(scale.shape[0]):
        scale[k] = inv * gamma[k]
        shift[k] = beta[k] - mean * inv * gamma[k]


@_jit
def _norm_relu_cols(y, gamma, beta, dil, cols):  # pragma: no cover - compiled
    """Group norm and ReLU of a convolution's output y [V, H, C], written as the next layer's im2col."""
    v_count, h, c = y.shape
    scale = np.empty(c, np.float32)
    shift = np.empty(c, np.float32)
    row = np.empty(c, np.float32)
    for v in range(v_count):
        _norm_affine(y, gamma, beta, v, scale, shift)
        for t in range(h):
            for k in range(c):
                row[k] = max(y[v, t, k] * scale[k] + shift[k], np.float32(0.0))
            _put_row(cols, v, t, c, dil, row)


@_jit
def _norm_relu_pool(y, gamma, beta, pooled):  # pragma: no cover - compiled
    """Group norm and ReLU of the last convolution, pooled as [last frame, mean over frames] [V, 2C]."""
    v_count, h, c = y.shape
    scale = np.empty(c, np.float32)
    shift = np.empty(c, np.float32)
    acc = np.empty(c, np.float32)
    for v in range(v_count):
        _norm_affine(y, gamma, beta, v, scale, shift)
        acc[:] = 0.0
        for t in range(h):
            for k in range(c):
                acc[k] += max(y[v, t, k] * scale[k] + shift[k], np.float32(0.0))
        for k in range(c):
            pooled[v, k] = max(y[v, h - 1, k] * scale[k] + shift[k], np.float32(0.0))
            pooled[v, c + k] = acc[k] / h


@_jit
def _attend(queries, qrow, keys, values, att, base, key_rows, n, rel_x, rel_y, ok, logits, out):  # pragma: no cover
    """One query's attention: ``queries[qrow]`` [D] (scaled) over the null key and the valid ``keys[key_rows[i]]``
    (i < n) shifted by the relative-position weights times (rel_x[i], rel_y[i]); ``att`` rows ``base`` + 0-1 are
    the keys' relative-position weights, + 2-3 the values', + 4 the null key. The result [D] goes to ``out``;
    ``logits`` is scratch space of at least n."""
    d = queries.shape[1]
    qx = np.float32(0.0)
    qy = np.float32(0.0)
    top = np.float32(0.0)
    for j in range(d):
        q = queries[qrow, j]
        qx += q * att[base, j]
        qy += q * att[base + 1, j]
        top += q * att[base + 4, j]
    null_logit = top
    for i in range(n):
        if not ok[i]:
            continue
        row = key_rows[i]
        s = np.float32(qx * rel_x[i] + qy * rel_y[i])
        for j in range(d):
            s += queries[qrow, j] * keys[row, j]
        logits[i] = s
        top = max(top, s)
    w_null = np.exp(null_logit - top)
    total = w_null
    mx = np.float32(0.0)
    my = np.float32(0.0)
    for j in range(d):
        out[j] = w_null * att[base + 4, j]
    for i in range(n):
        if not ok[i]:
            continue
        w = np.exp(logits[i] - top)
        total += w
        mx += w * rel_x[i]
        my += w * rel_y[i]
        row = key_rows[i]
        for j in range(d):
            out[j] += w * values[row, j]
    inv = np.float32(1.0) / total
    for j in range(d):
        out[j] = (out[j] + mx * att[base + 2, j] + my * att[base + 3, j]) * inv


@_jit
def _context(
    states,
    present,
    sizes,
    targets,
    actor,
    q_map,
    q_nbr,
    k_nbr,
    v_nbr,
    lane_xy,
    lane_k,
    lane_v,
    lane_idx,
    lane_ok,
    att,
    max_neighbours,
    radius_m,
    fused,
    lead,
):  # pragma: no cover - compiled
    """Per target: neighbours, leader, actor-map and actor-actor attention; writes the fusion layer's input
    ``fused`` [B, 3C + 3] and the leader state ``lead`` [B, 5] (gap m, speed m/s, has, vx, vy m/s).

    ``q_map`` [V, D]: every vehicle's actor-map query; ``q_nbr``, ``k_nbr``, ``v_nbr`` [V, D]: its actor-actor
    query, key and value (biases and scales included); ``att`` [10, D]: the relative-position rows of the actor-map
    keys (0-1) and values (2-3) and its null key (4), then the same for actor-actor (5-9)."""
    b_count = targets.shape[0]
    v_count, h = states.shape[0], states.shape[1]
    c = actor.shape[1]
    d = q_map.shape[1]
    ctx = np.empty(d, np.float32)
    nbr = np.empty(max_neighbours, np.int64)
    nbr_d2 = np.empty(max_neighbours)
    rel_x = np.empty(max_neighbours, np.float32)
    rel_y = np.empty(max_neighbours, np.float32)
    nbr_ok = np.ones(max_neighbours, np.bool_)
    m = lane_idx.shape[1]
    lane_rx = np.empty(m, np.float32)
    lane_ry = np.empty(m, np.float32)
    lane_rows = np.empty(m, np.int64)
    lane_valid = np.empty(m, np.bool_)
    logits = np.empty(max(m, max_neighbours), np.float32)
    r2 = radius_m * radius_m
    inv_scale = np.float32(1.0 / POS_SCALE_M)
    px = np.empty(v_count, np.float32)  # present positions, contiguous for the neighbour scans
    py = np.empty(v_count, np.float32)
    for v in range(v_count):
        px[v] = states[v, h - 1, 0]
        py[v] = states[v, h - 1, 1]
    for b in range(b_count):
        tv = targets[b]
        tx = px[tv]
        ty = py[tv]
        # the nearest present vehicles within the radius (insertion into a sorted list of at most K)
        count = 0
        for v in range(v_count):
            if v == tv or not present[v]:
                continue
            dx = px[v] - tx
            dy = py[v] - ty
            d2 = dx * dx + dy * dy
            if d2 > r2:
                continue
            if count == max_neighbours and d2 >= nbr_d2[count - 1]:
                continue
            i = count if count < max_neighbours else max_neighbours - 1
            while i > 0 and nbr_d2[i - 1] > d2:
                if i < max_neighbours:
                    nbr_d2[i] = nbr_d2[i - 1]
                    nbr[i] = nbr[i - 1]
                i -= 1
            nbr_d2[i] = d2
            nbr[i] = v
            if count < max_neighbours:
                count += 1
        # the leader: the nearest neighbour ahead within LEADER_LATERAL_M
        best = -1
        best_dx = np.inf
        for i in range(count):
            dx = px[nbr[i]] - tx
            dy = py[nbr[i]] - ty
            rel_x[i] = dx * inv_scale
            rel_y[i] = dy * inv_scale
            if dx > 0 and abs(dy) < LEADER_LATERAL_M and dx < best_dx:
                best_dx = dx
                best = nbr[i]
        vx0 = states[tv, h - 1, 2]
        lead[b, 3] = vx0
        lead[b, 4] = states[tv, h - 1, 3]
        vx = max(vx0, np.float32(0.5))
        if best >= 0:
            gap = np.float32(best_dx + 0.5 * (sizes[best, 0] - sizes[tv, 0]))
            speed = states[best, h - 1, 2]
            lead[b, 0] = gap
            lead[b, 1] = speed
            lead[b, 2] = 1.0
            fused[b, 3 * c] = 1.0
            fused[b, 3 * c + 1] = min(gap / vx, np.float32(10.0)) / np.float32(10.0)
            fused[b, 3 * c + 2] = (vx0 - speed) / np.float32(10.0)
        else:
            lead[b, 0] = NO_LEADER_GAP_M
            lead[b, 1] = 0.0
            lead[b, 2] = 0.0
            fused[b, 3 * c] = 0.0
            fused[b, 3 * c + 1] = 1.0
            fused[b, 3 * c + 2] = 0.0
        for j in range(c):
            fused[b, j] = actor[tv, j]
        # actor-map attention over the target's lane segments, actor-actor over its neighbours
        for i in range(m):
            row = lane_idx[b, i]
            lane_rows[i] = row
            lane_valid[i] = lane_ok[b, i]
            lane_rx[i] = (lane_xy[row, 0] - tx) * inv_scale
            lane_ry[i] = (lane_xy[row, 1] - ty) * inv_scale
        _attend(q_map, tv, lane_k, lane_v, att, 0, lane_rows, m, lane_rx, lane_ry, lane_valid, logits, ctx)
        for j in range(d):
            fused[b, c + j] = ctx[j]
        _attend(q_nbr, tv, k_nbr, v_nbr, att, 5, nbr, count, rel_x, rel_y, nbr_ok, logits, ctx)
        for j in range(d):
            fused[b, c + d + j] = ctx[j]


@_jit
def history_cnn(states, mask, convs, gammas, betas, cols0, cols1, cols2, out_w, out_b):  # pragma: no cover - compiled
    """The history CNN of every vehicle -> [V, C]: input features, three (im2col product with the bias as a last
    row of the weights, group norm, ReLU) layers of dilations 1, 2, 4, then the output layer on [last frame, mean
    over frames]."""
    v, h = mask.shape
    _input_cols(states, mask, np.float32(1.0 / POS_SCALE_M), np.float32(1.0 / SPEED_SCALE_MPS), cols0)
    y = np.dot(cols0.reshape((v * h, cols0.shape[2])), convs[0]).reshape((v, h, convs[0].shape[1]))
    _norm_relu_cols(y, gammas[0], betas[0], 2, cols1)
    y = np.dot(cols1.reshape((v * h, cols1.shape[2])), convs[1]).reshape((v, h, convs[1].shape[1]))
    _norm_relu_cols(y, gammas[1], betas[1], 4, cols2)
    y = np.dot(cols2.reshape((v * h, cols2.shape[2])), convs[2]).reshape((v, h, convs[2].shape[1]))
    pooled = np.empty((v, 2 * y.shape[2]), np.float32)
    _norm_relu_pool(y, gammas[2], betas[2], pooled)
    return np.dot(pooled, out_w) + out_b


@_jit
def _linear_relu(x, w, b):  # pragma: no cover - compiled
    y = np.dot(x, w) + b
    return np.maximum(y, np.float32(0.0))


@_jit
def encode_scene(
    states,
    mask,
    sizes,
    targets,
    lane_xy,
    lane_k,
    lane_v,
    lane_idx,
    lane_ok,
    max_neighbours,
    radius_m,
    cnn,
    mats,
    vecs,
    att,
    mu,
    sigma,
    int_u,
    int_sees_u,
    lane_kin,
):  # pragma: no cover - compiled
    """The whole encoder (see :meth:`generators.cpu_inference.CpuTAE.encode`); ``cnn`` holds the history CNN's
    arrays, ``mats`` / ``vecs`` the dense layers' weights and biases in the order of ``CpuTAE.mats``; ``int_u`` [3]
    the intention head's weights of the score u, read if ``int_sees_u``; ``lane_kin`` [B, K] the lane kinematics
    appended to the fusion layer's input (K = 0 for a model that does not read them). Also returns the refiner's
    first layer on the context x (the columns of ``mats[2]`` after the decoder context's; none without one)."""
    convs, gammas, betas, cols0, cols1, cols2, out_w, out_b = cnn
    actor = history_cnn(states, mask, convs, gammas, betas, cols0, cols1, cols2, out_w, out_b)
    proj = np.dot(actor, mats[0]) + vecs[0]
    d = proj.shape[1] // 4
    q_nbr = np.ascontiguousarray(proj[:, :d])
    k_nbr = np.ascontiguousarray(proj[:, d : 2 * d])
    v_nbr = np.ascontiguousarray(proj[:, 2 * d : 3 * d])
    q_map = np.ascontiguousarray(proj[:, 3 * d :])
    b = targets.shape[0]
    c = actor.shape[1]
    extra = lane_kin.shape[1]
    fused = np.empty((b, 3 * c + 3 + extra), np.float32)
    lead = np.empty((b, 5), np.float32)
    present = mask[:, mask.shape[1] - 1].copy()
    _context(
        states, present, sizes, targets, actor, q_map, q_nbr, k_nbr, v_nbr, lane_xy, lane_k, lane_v, lane_idx,
        lane_ok, att, max_neighbours, radius_m, fused, lead,
    )  # fmt: skip
    for i in range(b):
        for j in range(extra):
            fused[i, 3 * c + 3 + j] = lane_kin[i, j]
    g = _linear_relu(fused, mats[1], vecs[1])
    # the context x = g W + b only enters linear maps: the encoder trunk's first layer and the decoder's context
    # projection, which are applied to g with the products folded (columns [trunk | decoder context])
    xt = np.dot(g, mats[2]) + vecs[2]
    width = mats[3].shape[0]
    hidden = np.maximum(xt[:, :width], np.float32(0.0))
    hidden = _linear_relu(hidden, mats[3], vecs[3])
    heads = np.dot(hidden, mats[4]) + vecs[4]  # [B, 3 + 1 + G]: intention logits, score, z_gauss
    # the decoder's first layer on z_gauss and the context (its z_int and u terms are added in decode_plans)
    dec_base = np.dot(np.ascontiguousarray(heads[:, 4:]), mats[5]) + vecs[5]
    ctx_end = width + mats[6].shape[0]
    if ctx_end > width:
        dec_base += np.dot(np.ascontiguousarray(xt[:, width:ctx_end]), mats[6])
    z_int = np.empty((b, 3), np.float32)
    u = np.empty(b, np.float32)
    int_base = heads[:, :3].copy()
    logits = int_base.copy()
    for i in range(b):
        u[i] = heads[i, 3]
        if lead[i, 2] > 0:
            headway = min(max(lead[i, 0] / max(lead[i, 3], np.float32(0.5)), np.float32(0.3)), np.float32(20.0))
            u[i] += (np.log(headway) - np.float32(mu)) / np.float32(sigma)
        if int_sees_u:
            for k in range(3):
                logits[i, k] += u[i] * int_u[k]
        top = max(logits[i, 0], logits[i, 1], logits[i, 2])
        e0 = np.exp(logits[i, 0] - top)
        e1 = np.exp(logits[i, 1] - top)
        e2 = np.exp(logits[i, 2] - top)
        total = e0 + e1 + e2
        z_int[i, 0] = e0 / total
        z_int[i, 1] = e1 / total
        z_int[i, 2] = e2 / total
    return lead, int_base, logits, z_int, u, heads[:, 4:].copy(), dec_base, np.ascontiguousarray(xt[:, ctx_end:])


@_jit
def decode_plans(
    dec_base,
    z_enc,
    u_enc,
    u_fixed,
    intention,
    v_given,
    origin,
    w_int,
    w_u,
    w2,
    b2,
    w3,
    b3,
    lead,
    mu,
    sigma,
    res_scale,
    n_sub,
    speed_margin,
    braking_relax,
    urgency_power,
    velocity_difference,
    relax_ratio,
    approach_speed,
    kinematic,
    cut_in_braking,
):  # pragma: no cover - compiled
    """Behavior latents, decoder layers and the car-following rollout -> (plans [B, F, 2] in the frame of
    ``origin`` [B, 2] (m), desired speeds [B] (m/s), finite [B] bool); see
    :meth:`generators.cpu_inference.CpuTAE.decode`."""
    b_count, width = dec_base.shape
    h1 = np.empty((b_count, width), np.float32)
    u = np.empty(b_count, np.float32)
    for b in range(b_count):
        u[b] = u_enc[b] if np.isnan(u_fixed[b]) else np.float32(u_fixed[b])
        for j in range(width):
            h1[b, j] = dec_base[b, j] + u[b] * w_u[j]
        for k in range(3):
            zk = z_enc[b, k] if intention[b] < 0 else (np.float32(1.0) if intention[b] == k else np.float32(0.0))
            for j in range(width):
                h1[b, j] += zk * w_int[k, j]
        for j in range(width):
            h1[b, j] = max(h1[b, j], np.float32(0.0))
    raw = np.dot(_linear_relu(h1, w2, b2), w3) + b3
    f = (raw.shape[1] - 2) // 2
    out = np.empty((b_count, f, 2))
    v_desired = np.empty(b_count, np.float32)
    finite = np.ones(b_count, np.bool_)
    h = f * DT_S / n_sub
    coarse = np.empty(n_sub + 1)
    coarse_v = np.empty(n_sub + 1)
    lo, frac = _sample_times(f, n_sub, h)
    for b in range(b_count):
        decoded = np.float32(lead[b, 3] + np.float32(speed_margin) + np.float32(5.0) * np.tanh(raw[b, 2 * f]))
        vd = decoded if np.isnan(v_given[b]) else np.float32(v_given[b])
        v_desired[b] = vd
        relax = np.float32(0.5) + np.float32(4.5) / (np.float32(1.0) + np.exp(-raw[b, 2 * f + 1]))
        relax = max(np.float64(relax), h)
        brake_relax = min(relax, braking_relax) if braking_relax > 0 else relax
        tau = np.float64(np.exp(np.float32(mu) + np.float32(sigma) * u[b]))
        _follow_leader(
            np.float64(lead[b, 3]), np.float64(lead[b, 0]), np.float64(lead[b, 1]), tau, np.float64(vd), relax,
            brake_relax, n_sub, h, MIN_GAP_M, urgency_power, velocity_difference, relax_ratio, approach_speed,
            cut_in_braking, coarse, coarse_v,
        )  # fmt: skip
        ox = origin[b, 0]
        oy = origin[b, 1]
        for j in range(f):
            px = _sample_position(coarse, coarse_v, lo[j], frac[j], h, kinematic) + raw[b, 2 * j] * res_scale + ox
            py = lead[b, 4] * np.float32((j + 1) * DT_S) + raw[b, 2 * j + 1] * res_scale + oy
            out[b, j, 0] = px
            out[b, j, 1] = py
            if not (np.isfinite(px) and np.isfinite(py)):
                finite[b] = False
        if not np.isfinite(u_enc[b]):
            finite[b] = False
    return out, v_desired, finite


@_jit
def lane_windows(lane_x, lane_y, pos, lo, hi, radius_m, max_nodes):  # pragma: no cover - compiled
    """Each target's lane nodes within ``radius_m`` among the x-sorted nodes ``lane_x``, ``lane_y`` [L] of the
    crop [lo, hi): indices into the crop [B, max_nodes] (int64), validity [B, max_nodes] and whether some target
    has more nodes in its x window than ``max_nodes`` (then the windows are incomplete: pick by distance instead).
    ``pos`` [B, 2] are the targets' positions (m)."""
    b_count = pos.shape[0]
    xs = lane_x[lo:hi]
    idx = np.empty((b_count, max_nodes), np.int64)
    ok = np.empty((b_count, max_nodes), np.bool_)
    overflow = False
    last = max(hi - lo - 1, 0)
    for b in range(b_count):
        start = np.searchsorted(xs, pos[b, 0] - radius_m, side="left")
        stop = np.searchsorted(xs, pos[b, 0] + radius_m, side="right")
        if stop - start > max_nodes:
            overflow = True
        for j in range(max_nodes):
            i = min(start + j, last)
            idx[b, j] = i
            dx = lane_x[lo + i] - pos[b, 0]
            dy = lane_y[lo + i] - pos[b, 1]
            ok[b, j] = start + j < stop and np.sqrt(dx * dx + dy * dy) <= radius_m
    return idx, ok, overflow


@_jit
def crop_and_windows(lane_x, lane_y, states, targets, crop_m, radius_m, max_nodes):  # pragma: no cover - compiled
    """The lane crop [lo, hi) of x-sorted nodes ``lane_x``, ``lane_y`` [L] within ``crop_m`` beyond the targets'
    x range (at least one node), the targets' present positions ``pos`` [B, 2] (m) from ``states`` [V, H, >= 2],
    and :func:`lane_windows` in that crop -> (lo, hi, pos, idx, ok, overflow)."""
    b_count = targets.shape[0]
    h = states.shape[1]
    pos = np.empty((b_count, 2))
    x_min = np.inf
    x_max = -np.inf
    for b in range(b_count):
        pos[b, 0] = states[targets[b], h - 1, 0]
        pos[b, 1] = states[targets[b], h - 1, 1]
        x_min = min(x_min, pos[b, 0])
        x_max = max(x_max, pos[b, 0])
    lo = np.searchsorted(lane_x, x_min - crop_m, side="left")
    hi = np.searchsorted(lane_x, x_max + crop_m, side="right")
    if hi <= lo:  # no lane node near the targets: a one-node crop whose node is out of reach
        lo = min(lo, lane_x.shape[0] - 1)
        hi = lo + 1
    idx, ok, overflow = lane_windows(lane_x, lane_y, pos, lo, hi, radius_m, max_nodes)
    return lo, hi, pos, idx, ok, overflow
