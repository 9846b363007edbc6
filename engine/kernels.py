"""The compiled kernels of a novelty decision step (numba), in one module.

Eq. A.1's penalty, the candidates' codes under either encoder, the PCA window's sums sliding
pair by pair, the autoencoder's training for the lean search, the KDE's sum over the window
points that can matter, the lean CMA-ES's ask and tell, and the whole lean search over them
(``lean_novelty_search``: 50 iterations in one call, without the Python calls a loop would
make in every iteration). They share a
module because numba's on-disk cache of a function holds the functions it calls, but is
invalidated only by a change of its own file.

The Python around them: ``engine.density`` (the KDE), ``engine.encoders`` and
``engine.autoencoder`` (the encoders),
``engine.search`` (the searches), ``engine.strategies.novelty`` (the objective).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types
from numba.core.extending import intrinsic, overload

LOG_KERNEL_FLOOR = -700.0  # see engine.density: exp of a subnormal result takes a slow path
TINY = 1e-280  # below this a kernel sum has lost digits to underflow: redo it shifted


# -- Eq. A.1's first case --------------------------------------------------------------------
@numba.njit(cache=True)
def constraint_penalty(actions: np.ndarray, limit: float, penalty: float) -> np.ndarray:
    """Eq. A.1's first case per candidate: B + sum_i max(|a_i| - a_c, 0) where that sum is > 0,
    else 0 (feasible)."""
    values = np.zeros(len(actions))
    for k in range(len(actions)):
        excess = 0.0
        for i in range(actions.shape[1]):
            excess += max(abs(actions[k, i]) - limit, 0.0)
        if excess > 0:
            values[k] = penalty + excess
    return values


# -- the candidates' codes -------------------------------------------------------------------
@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once, for three floats of one type (the instruction MKL's sgemm kernels
    use in float32)."""
    if not (isinstance(a, types.Float) and a == b == c):
        return None
    return a(a, b, c), lambda context, builder, signature, args: builder.fma(*args)


@numba.njit(cache=True)
def pca_candidates(offset, action_projection, actions, out):
    """PCA's codes of (s, a) for the rows a of ``actions``: offset + a W_a (see PCAEncoder)."""
    for i in range(actions.shape[0]):
        for j in range(offset.size):
            acc = offset[j]
            for t in range(actions.shape[1]):
                acc += actions[i, t] * action_projection[t, j]
            out[i, j] = acc


@numba.njit(cache=True)
def autoencoder_candidates(
    state_row, action_mean, action_scale, standardize, w_in, b_in, slope, w_out, b_out, actions, out
):
    """The encoder's float32 forward pass on the rows [state_row, a] (Linear, PReLU, Linear), as
    torch's ``addmm`` may compute it for two rows or more: each output a chain of FMAs over the
    inputs in order from 0, then the bias. One row goes through torch. Equal to torch only where
    MKL sums in that order, which AutoencoderEncoder checks on its weights before it uses this."""
    if actions.shape[0] == 1:  # torch takes another kernel (gemv) for one row, which sums otherwise
        with numba.objmode():
            autoencoder_candidates_torch(
                state_row, action_mean, action_scale, standardize, w_in, b_in, slope, w_out, b_out, actions, out
            )
        return
    s_dim, pair_dim, hidden, latent = state_row.size, w_in.shape[1], w_in.shape[0], w_out.shape[0]
    x, h = np.empty(pair_dim, np.float32), np.empty(hidden, np.float32)
    x[:s_dim] = state_row
    for i in range(actions.shape[0]):
        for t in range(pair_dim - s_dim):  # the standardiser in float64, then float32 (as encode)
            a = (actions[i, t] - action_mean[t]) / action_scale[t] if standardize else actions[i, t]
            x[s_dim + t] = np.float32(a)
        for j in range(hidden):
            acc = np.float32(0.0)
            for t in range(pair_dim):
                acc = _fma(x[t], w_in[j, t], acc)
            v = acc + b_in[j]
            w = slope[0] if slope.size == 1 else slope[j]
            h[j] = v if v > 0 else w * v  # torch's _prelu_kernel
        for j in range(latent):
            acc = np.float32(0.0)
            for t in range(hidden):
                acc = _fma(h[t], w_out[j, t], acc)
            out[i, j] = np.float64(acc + b_out[j])


def autoencoder_candidates_torch(
    state_row, action_mean, action_scale, standardize, w_in, b_in, slope, w_out, b_out, actions, out
):
    """``autoencoder_candidates`` through torch's kernels, on the same arrays: ``nn.Linear`` on a
    2-D input is ``addmm(bias, x, weight.t())`` (ATen's ``linear``), ``nn.PReLU`` is ``prelu``;
    the rows are standardised in float64, then float32, as in ``encode``. The weights are plain
    tensors, so no graph is recorded without an ``inference_mode`` block, whose entry and exit
    alone cost more than the three kernels. torch is imported here, not with this module: only
    an autoencoder run calls this, and it has imported torch already."""
    import torch
    from torch.nn import functional as F

    a = (actions - action_mean) / action_scale if standardize else actions
    x = np.empty((len(actions), w_in.shape[1]), dtype=np.float32)
    x[:, : state_row.size], x[:, state_row.size :] = state_row, a
    hidden = F.prelu(
        torch.addmm(torch.from_numpy(b_in), torch.from_numpy(x), torch.from_numpy(w_in).t()), torch.from_numpy(slope)
    )
    out[:] = torch.addmm(torch.from_numpy(b_out), hidden, torch.from_numpy(w_out).t()).numpy()


def encode_candidates(encoder_args, actions, out):
    """Codes of the rows of ``actions`` into ``out``, inside compiled code; ``encoder_args`` is a
    CandidateEncoder's ``kernel_args``: (offset, projection) for PCA, nine for the autoencoder."""
    raise NotImplementedError("compiled only (the overload below picks the encoder by its arguments)")


@overload(encode_candidates)
def _encode_candidates(encoder_args, actions, out):
    if len(encoder_args) == 2:
        return lambda encoder_args, actions, out: pca_candidates(*encoder_args, actions, out)
    return lambda encoder_args, actions, out: autoencoder_candidates(*encoder_args, actions, out)


# -- Variant II's PCA window ------------------------------------------------------------------
@numba.njit(cache=True)
def slide_moments(pairs, start, end, size, shift, total, gram):
    """Slide a window's sums about ``shift`` (engine.encoders.WindowMoments) from the last ``size``
    rows of pairs[:start] to those of pairs[:end]: for each row t in [start, end) add row t, then,
    once the window is full, remove row t - size. total = sum (x - shift), gram = sum (x - shift)
    (x - shift)^T (both triangles), in place."""
    d = shift.size
    x = np.empty(d)
    for t in range(start, end):
        for row, sign in ((t, 1.0), (t - size, -1.0)):
            if row < 0:
                continue
            for i in range(d):
                x[i] = pairs[row, i] - shift[i]
                total[i] += sign * x[i]
            for i in range(d):
                for j in range(i + 1):
                    gram[i, j] += sign * x[i] * x[j]
                    gram[j, i] = gram[i, j]


# -- the autoencoder's training (search: lean) -----------------------------------------------
# Minibatch Adam on MSE (Eq. 5.3) for AutoencoderNet (Linear, PReLU, Linear, Linear, PReLU,
# Linear), in float32 as torch trains it. Activations are stored feature-major (feature, row),
# so every loop runs over the minibatch's rows. The sums over rows (the weights' gradients) are
# reassociated by LLVM into vector lanes, which makes the float32 rounding the machine's, as
# MKL's is torch's: the same bits on one machine, torch's weights to float32 rounding.
@numba.njit(cache=True, fastmath={"reassoc"})
def _row_sum(a, b, rows):
    """sum over r < rows of a[r] * b[r] (float32)."""
    total = np.float32(0.0)
    for r in range(rows):
        total += a[r] * b[r]
    return total


@numba.njit(cache=True, fastmath={"reassoc"})
def _row_total(a, rows):
    total = np.float32(0.0)
    for r in range(rows):
        total += a[r]
    return total


@numba.njit(cache=True)
def _linear(h, weight, bias, out, rows):
    """out = weight h + bias: nn.Linear; h (in, rows), weight (out, in), out (out, rows)."""
    for j in range(weight.shape[0]):
        o = out[j]
        for r in range(rows):
            o[r] = bias[j]
        for k in range(weight.shape[1]):
            w, hk = weight[j, k], h[k]
            for r in range(rows):
                o[r] += w * hk[r]


@numba.njit(cache=True)
def _linear_backward(g, h, weight, d_weight, d_bias, d_input, rows, with_input):
    """The gradients of _linear for the output gradient g (out, rows): d_weight = g h^T,
    d_bias = g's row sums and, ``with_input``, d_input = weight^T g (in, rows)."""
    n_out, n_in = weight.shape
    for j in range(n_out):
        d_bias[j] = _row_total(g[j], rows)
        for k in range(n_in):
            d_weight[j, k] = _row_sum(g[j], h[k], rows)
    if with_input:
        for k in range(n_in):
            o = d_input[k]
            for r in range(rows):
                o[r] = 0.0
            for j in range(n_out):
                w, gj = weight[j, k], g[j]
                for r in range(rows):
                    o[r] += w * gj[r]


@numba.njit(cache=True)
def _prelu(h, slope, out, rows):
    """nn.PReLU: h where h > 0, else slope h (one slope, or one per feature)."""
    for j in range(h.shape[0]):
        a = slope[0] if slope.size == 1 else slope[j]
        for r in range(rows):
            v = h[j, r]
            out[j, r] = v if v > 0 else a * v


@numba.njit(cache=True)
def _prelu_backward(g, h, slope, d_input, d_slope, work, rows):
    """The gradients of _prelu for the output gradient g: d_input, and d_slope = the sum of
    g h where h <= 0 (per feature for per-feature slopes)."""
    d_slope[:] = 0.0
    for j in range(h.shape[0]):
        a = slope[0] if slope.size == 1 else slope[j]
        gj, hj, wj = g[j], h[j], work[j]
        for r in range(rows):
            negative = hj[r] <= 0
            d_input[j, r] = a * gj[r] if negative else gj[r]
            wj[r] = hj[r] if negative else np.float32(0.0)
        d_slope[0 if slope.size == 1 else j] += _row_sum(gj, wj, rows)


@numba.njit(cache=True)
def _adam(param, grad, exp_avg, exp_avg_sq, beta1, beta2, step_size, bias_correction2_sqrt, eps):
    """One Adam step (Kingma & Ba, Algorithm 1, as torch's fused kernel orders it)."""
    p, g, m, v = param.ravel(), grad.ravel(), exp_avg.ravel(), exp_avg_sq.ravel()
    one = np.float32(1.0)
    for i in range(p.size):
        m[i] = beta1 * m[i] + (one - beta1) * g[i]
        v[i] = beta2 * v[i] + (one - beta2) * g[i] * g[i]
        p[i] -= step_size * m[i] / (np.sqrt(v[i]) / bias_correction2_sqrt + eps)


@numba.njit(cache=True)
def train_autoencoder(x, permutations, batch, params, exp_avgs, exp_avg_sqs, step, lr, beta1, beta2, eps):
    """One epoch per row of ``permutations`` (the order of x's rows), minibatches of ``batch``
    rows, each one Adam step on MSE(net(xb), xb). ``params``, ``exp_avgs``, ``exp_avg_sqs``: the
    ten arrays of AutoencoderNet.parameters() in order, updated in place; ``step``: Adam's step
    count before. Returns (mean loss per epoch, the step count after)."""
    w1, b1, s1, w2, b2, w3, b3, s3, w4, b4 = params
    n, d = x.shape
    hidden, latent = w1.shape[0], w2.shape[0]
    f32 = np.float32

    def buffer(features):
        return np.zeros((features, batch), f32)

    xb, h1, a1, z, h3, a3, y = (
        buffer(d),
        buffer(hidden),
        buffer(hidden),
        buffer(latent),
        buffer(hidden),
        buffer(hidden),
        buffer(d),
    )
    g_y, g_a3, g_h3, g_z, g_a1, g_h1, work = (
        buffer(d),
        buffer(hidden),
        buffer(hidden),
        buffer(latent),
        buffer(hidden),
        buffer(hidden),
        buffer(hidden),
    )
    gw1, gb1, gs1, gw2, gb2 = (
        np.empty_like(w1),
        np.empty_like(b1),
        np.empty_like(s1),
        np.empty_like(w2),
        np.empty_like(b2),
    )
    gw3, gb3, gs3, gw4, gb4 = (
        np.empty_like(w3),
        np.empty_like(b3),
        np.empty_like(s3),
        np.empty_like(w4),
        np.empty_like(b4),
    )
    beta1_32, beta2_32, eps_32 = f32(beta1), f32(beta2), f32(eps)
    losses = np.zeros(permutations.shape[0])
    for epoch in range(permutations.shape[0]):
        for start in range(0, n, batch):
            rows = min(batch, n - start)
            for r in range(rows):
                row = x[permutations[epoch, start + r]]
                for k in range(d):
                    xb[k, r] = row[k]
            # forward
            _linear(xb, w1, b1, h1, rows)
            _prelu(h1, s1, a1, rows)
            _linear(a1, w2, b2, z, rows)
            _linear(z, w3, b3, h3, rows)
            _prelu(h3, s3, a3, rows)
            _linear(a3, w4, b4, y, rows)
            # MSE (mean over rows x d) and its gradient
            scale = f32(2.0) / f32(rows * d)
            squares = 0.0
            for k in range(d):
                for r in range(rows):
                    g_y[k, r] = y[k, r] - xb[k, r]
                squares += _row_sum(g_y[k], g_y[k], rows)
                for r in range(rows):
                    g_y[k, r] *= scale
            losses[epoch] += squares / d
            # backward
            _linear_backward(g_y, a3, w4, gw4, gb4, g_a3, rows, True)
            _prelu_backward(g_a3, h3, s3, g_h3, gs3, work, rows)
            _linear_backward(g_h3, z, w3, gw3, gb3, g_z, rows, True)
            _linear_backward(g_z, a1, w2, gw2, gb2, g_a1, rows, True)
            _prelu_backward(g_a1, h1, s1, g_h1, gs1, work, rows)
            _linear_backward(g_h1, xb, w1, gw1, gb1, g_h1, rows, False)  # the input needs no gradient
            # Adam, its bias corrections in float64 as torch's fused kernel computes them
            step += 1
            step_size = f32(lr / (1.0 - beta1**step))
            bias_correction2_sqrt = f32(math.sqrt(1.0 - beta2**step))
            adam = (beta1_32, beta2_32, step_size, bias_correction2_sqrt, eps_32)
            _adam(w1, gw1, exp_avgs[0], exp_avg_sqs[0], *adam)
            _adam(b1, gb1, exp_avgs[1], exp_avg_sqs[1], *adam)
            _adam(s1, gs1, exp_avgs[2], exp_avg_sqs[2], *adam)
            _adam(w2, gw2, exp_avgs[3], exp_avg_sqs[3], *adam)
            _adam(b2, gb2, exp_avgs[4], exp_avg_sqs[4], *adam)
            _adam(w3, gw3, exp_avgs[5], exp_avg_sqs[5], *adam)
            _adam(b3, gb3, exp_avgs[6], exp_avg_sqs[6], *adam)
            _adam(s3, gs3, exp_avgs[7], exp_avg_sqs[7], *adam)
            _adam(w4, gw4, exp_avgs[8], exp_avg_sqs[8], *adam)
            _adam(b4, gb4, exp_avgs[9], exp_avg_sqs[9], *adam)
        losses[epoch] /= n
    return losses, step


# -- the KDE ---------------------------------------------------------------------------------
@numba.njit(cache=True)
def augment_queries(queries, centre, reference, augmented):
    """Rows [q - c, |q - c|^2, 1] into ``augmented``; returns the largest |q - c|^2 and the
    largest |q - r|^2 (``reference`` r is given centred, as r - c)."""
    m, d = queries.shape
    top_centre = top_reference = 0.0
    for i in range(m):
        to_centre = to_reference = 0.0
        for j in range(d):
            x = queries[i, j] - centre[j]
            augmented[i, j] = x
            to_centre += x * x
            y = x - reference[j]
            to_reference += y * y
        augmented[i, d] = to_centre
        augmented[i, d + 1] = 1.0
        top_centre = max(top_centre, to_centre)
        top_reference = max(top_reference, to_reference)
    return top_centre, top_reference


@numba.njit(cache=True)
def distances(points, reference):
    """|p - r| for each row p of ``points``."""
    n, d = points.shape
    out = np.empty(n)
    for i in range(n):
        acc = 0.0
        for j in range(d):
            x = points[i, j] - reference[j]
            acc += x * x
        out[i] = math.sqrt(acc)
    return out


_LOG2E = 1.4426950408889634
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10  # Cody-Waite split of ln 2
_SHIFTER = 6755399441055744.0  # 1.5 * 2^52: x + it rounds x to an integer, kept in the low bits
_SHIFTER_BITS = int(np.array([_SHIFTER]).view(np.int64)[0])
_DOT_GROUP = 8  # entries of an augmented row per pass of _dot_rows (its eight named columns)


@intrinsic
def _as_int64(typingctx, x):
    """The bits of float64 x as an int64."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.int64))

    return types.int64(types.float64), codegen


@intrinsic
def _as_float64(typingctx, bits):
    """The float64 of these bits."""

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float64))

    return types.float64(types.int64), codegen


@numba.njit(cache=True, inline="always")
def _entry(a, t):
    """(a[t], t), or past a's end (0, its last index): a zero weight on a real column."""
    return (a[t], t) if t < a.size else (0.0, a.size - 1)


@numba.njit(cache=True)
def _dot_rows(a, columns, first, k, out):
    """out[j] = a . columns[:, first + j] for j < k, summed in the order of a's entries: a_0 c_0,
    then one FMA per further entry. Eight entries per pass over the columns, the running sum
    held in a register; the padding of the last pass adds 0 * c exactly. (A loop over the entries
    inside the loop over j would not vectorise, and a pass per entry loads and stores out[j]
    each time.)"""
    for g in range(0, a.size, _DOT_GROUP):
        (w0, r0), (w1, r1), (w2, r2), (w3, r3) = _entry(a, g), _entry(a, g + 1), _entry(a, g + 2), _entry(a, g + 3)
        (w4, r4), (w5, r5), (w6, r6), (w7, r7) = _entry(a, g + 4), _entry(a, g + 5), _entry(a, g + 6), _entry(a, g + 7)
        end = first + k
        c0, c1, c2, c3 = columns[r0, first:end], columns[r1, first:end], columns[r2, first:end], columns[r3, first:end]
        c4, c5, c6, c7 = columns[r4, first:end], columns[r5, first:end], columns[r6, first:end], columns[r7, first:end]
        for j in range(k):
            v = w0 * c0[j] if g == 0 else _fma(w0, c0[j], out[j])
            v = _fma(w1, c1[j], v)
            v = _fma(w2, c2[j], v)
            v = _fma(w3, c3[j], v)
            v = _fma(w4, c4[j], v)
            v = _fma(w5, c5[j], v)
            v = _fma(w6, c6[j], v)
            out[j] = _fma(w7, c7[j], v)


@numba.njit(cache=True, fastmath={"contract"})
def _sum_of_kernels(augmented_row, columns, first, k, work):
    """sum_j exp(max(l_j, LOG_KERNEL_FLOOR)) over the k columns from ``first`` on,
    l = augmented_row . columns.

    exp as 2^n p(r), x = n ln 2 + r, |r| <= ln 2 / 2, p the degree-13 Taylor polynomial
    (relative error 2.2e-16 over [-700, 0]), written so that the loops vectorise: numpy's exp
    cannot be called from here, and libm's takes one element at a time."""
    log_kernel, scale = work[0], work[1]
    _dot_rows(augmented_row, columns, first, k, log_kernel)
    for j in range(k):
        x = max(log_kernel[j], LOG_KERNEL_FLOOR)
        shifted = x * _LOG2E + _SHIFTER
        n = shifted - _SHIFTER
        r = x - n * _LN2_HI - n * _LN2_LO
        p = 1.0 / 6227020800.0
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        log_kernel[j] = p * r + 1.0
        scale[j] = _as_float64((_as_int64(shifted) - _SHIFTER_BITS + 1023) << 52)  # 2^n from n's bits in shifted
    s0 = s1 = s2 = s3 = 0.0
    whole = k // 4 * 4
    for j in range(0, whole, 4):
        s0 += log_kernel[j] * scale[j]
        s1 += log_kernel[j + 1] * scale[j + 1]
        s2 += log_kernel[j + 2] * scale[j + 2]
        s3 += log_kernel[j + 3] * scale[j + 3]
    for j in range(whole, k):
        s0 += log_kernel[j] * scale[j]
    return (s0 + s1) + (s2 + s3)


@numba.njit(cache=True, nogil=True)
def upper_kernel_sums(columns, augmented, start, step, block, work, out):
    """Adds to out[i], for the rows i = start, start + step, ... of the points, the sum over j > i
    of the kernel exp(augmented[i] . columns[:, j]) (GaussianKDE's augmented form, floored as
    _sum_of_kernels does): half of the symmetric kernel matrix. The columns are taken ``block``
    at a time, so that a block stays in cache while every row passes over it; a row's sum is
    its blocks' sums in block order, whichever thread computes it."""
    n = columns.shape[1]
    for j0 in range(0, n, block):
        j1 = min(j0 + block, n)
        for i in range(start, j1 - 1, step):
            first = max(j0, i + 1)
            out[i] += _sum_of_kernels(augmented[i], columns, first, j1 - first, work)


@numba.njit(cache=True)
def near_log_density(queries, centre, reference, columns, distance, margin2, log_norm, work, out):
    """log f_h of each query into ``out``, summed over the points of ``columns`` (ordered by
    ``distance`` from ``reference``) that can matter: GaussianKDE.near's bound. Returns how
    many points each query was summed over. ``work``: (2, n) scratch (GaussianKDE.kernel_args
    ends with the copy's own)."""
    m, d = queries.shape
    augmented = np.empty((m, d + 2))
    _, top_reference = augment_queries(queries, centre, reference, augmented)
    rho = math.sqrt(top_reference)
    reach = rho + math.sqrt((distance[0] + rho) ** 2 + margin2)
    k = np.searchsorted(distance, reach, side="right")
    for i in range(m):
        total = _sum_of_kernels(augmented[i], columns, 0, k, work)
        if total >= TINY:
            out[i] = math.log(total) - log_norm
        else:  # log-sum-exp shifted by the row maximum, for the far-away queries
            log_kernel = work[0]
            peak = -np.inf
            for j in range(k):
                v = 0.0
                for t in range(d + 2):
                    v += augmented[i, t] * columns[t, j]
                log_kernel[j] = v
                peak = max(peak, v)
            shifted = 0.0
            for j in range(k):
                shifted += math.exp(log_kernel[j] - peak)
            out[i] = peak + math.log(shifted) - log_norm
    return k


# -- Eq. A.1 for a population ----------------------------------------------------------------
@numba.njit(cache=True)
def novelty_values(actions, limit, penalty, encoder_args, kde_args, codes):
    """Eq. A.1 for each row of ``actions``: the penalty if infeasible, else the log density of its
    code under the KDE (``kde_args``: GaussianKDE.near's arrays). Returns (values, queries
    scored, kernels evaluated)."""
    values = constraint_penalty(actions, limit, penalty)
    feasible = np.flatnonzero(values == 0.0)
    if feasible.size == 0:
        return values, 0, 0
    rows = np.empty((feasible.size, actions.shape[1]))
    for r in range(feasible.size):
        rows[r] = actions[feasible[r]]
    encode_candidates(encoder_args, rows, codes[: feasible.size])
    log_density = np.empty(feasible.size)
    k = near_log_density(codes[: feasible.size], *kde_args, log_density)
    for r in range(feasible.size):
        values[feasible[r]] = log_density[r]
    return values, feasible.size, feasible.size * k


# -- the lean CMA-ES -------------------------------------------------------------------------
INITIAL_EIGENVALUE_SPREAD = 1e-4  # pycma's start: C = diag(exp(spread / n * i)), no equal eigenvalues


@numba.njit(cache=True)
def initial_distribution(n):
    """pycma's initial C = B diag(D)^2 B^T, nearly the identity (its eigenvalues kept apart for
    the eigensolver), as (C, B, BD_t)."""
    C, B, BD_t = np.eye(n), np.eye(n), np.eye(n)
    for i in range(n):
        C[i, i] = math.exp(INITIAL_EIGENVALUE_SPREAD / n * i)
        BD_t[i, i] = math.sqrt(C[i, i])
    return C, B, BD_t


@numba.njit(cache=True)
def ask(z, m, sigma, BD_t, y, candidates):
    """The population from the standard normals z: y = z BD_t (y ~ N(0, C)), candidates m + sigma y."""
    lam, n = z.shape
    for k in range(lam):
        for j in range(n):
            acc = 0.0
            for i in range(n):
                acc += z[k, i] * BD_t[i, j]
            y[k, j] = acc
            candidates[k, j] = m[j] + sigma * acc


@numba.njit(cache=True)
def tell(z, y, values, g, weights, mu, k, m, sigma, C, B, BD_t, p_sigma, p_c):
    """One update of the tutorial's Fig. 6 with pycma's constants and refinements
    (engine.search._pycma_constants) from the population (z, y) and its values, in place on m,
    sigma[0], C, B, BD_t and the paths; returns the index of the population's best."""
    lam, n = z.shape
    order = np.argsort(values, kind="mergesort")  # stable: ties keep the population's order
    y_w, z_w = np.zeros(n), np.zeros(n)
    for r in range(mu):
        for j in range(n):
            y_w[j] += weights[r] * y[order[r], j]
            z_w[j] += weights[r] * z[order[r], j]
    s = sigma[0]
    for j in range(n):
        m[j] += s * y_w[j]  # c_m = 1
    norm2 = 0.0
    for i in range(n):  # p_sigma gets C^(-1/2) y_w = B z_w
        acc = 0.0
        for j in range(n):
            acc += B[i, j] * z_w[j]
        p_sigma[i] = (1 - k.c_sigma) * p_sigma[i] + k.sqrt_cs * acc
        norm2 += p_sigma[i] * p_sigma[i]
    norm_ps = math.sqrt(norm2)
    h_sigma = norm2 / (1 - (1 - k.c_sigma) ** (2 * (g + 1))) < k.h_sigma_bound
    for j in range(n):
        p_c[j] = (1 - k.c_c) * p_c[j] + (k.sqrt_cc * y_w[j] if h_sigma else 0.0)
    delta_h = 0.0 if h_sigma else k.c_c * (2 - k.c_c)
    # Rank-mu with all lambda weights; a negative weight is rescaled by n / (||C^(-1/2) y|| + 1e-9)^2.
    w_circ = np.empty(lam)
    for r in range(lam):
        if r < mu:
            w_circ[r] = weights[r]
        else:
            z_norm2 = 0.0
            for j in range(n):
                z_norm2 += z[order[r], j] * z[order[r], j]
            w_circ[r] = weights[r] * n / (math.sqrt(z_norm2) + k.negative_norm_offset) ** 2
    decay = 1 + k.c_1 * delta_h - k.c_1 - k.c_mu * k.weights_sum
    for i in range(n):
        for j in range(i + 1):  # C stays exactly symmetric: the lower triangle, mirrored
            rank_mu = 0.0
            for r in range(lam):
                rank_mu += w_circ[r] * y[order[r], i] * y[order[r], j]
            C[i, j] = C[j, i] = decay * C[i, j] + k.c_1 * p_c[i] * p_c[j] + k.c_mu * rank_mu
    log_change = (k.c_sigma / k.d_sigma) * (norm_ps / k.chi_n - 1)
    sigma[0] = s * math.exp(min(k.max_delta_log_sigma, max(-k.max_delta_log_sigma, log_change)))
    eigenvalues, vectors = np.linalg.eigh(C)  # raises if LAPACK fails
    for j in range(n):  # column j of B is the eigenvector of eigenvalue D_j^2
        d = math.sqrt(max(eigenvalues[j], 1e-300))
        for i in range(n):
            B[i, j] = vectors[i, j]
            BD_t[j, i] = vectors[i, j] * d
    return order[0]


@numba.njit(cache=True)
def lean_novelty_search(zs, mean, sigma0, weights, mu, constants, limit, penalty, encoder_args, kde_args):
    """engine.search.lean_search's loop, compiled with the novelty objective (``novelty_values``):
    the same asks, values and tells, so the same result bit for bit (tests/test_engine.py).
    Returns (best, best value, queries scored, kernels evaluated)."""
    maxiter, lam, n = zs.shape
    m, sigma = mean.copy(), np.array([sigma0])
    C, B, BD_t = initial_distribution(n)
    p_sigma, p_c = np.zeros(n), np.zeros(n)
    y, candidates = np.empty((lam, n)), np.empty((lam, n))
    best, best_value, queries, kernels = m.copy(), np.inf, 0, 0
    codes = np.empty((lam, kde_args[0].size))
    for g in range(maxiter):
        ask(zs[g], m, sigma[0], BD_t, y, candidates)
        values, scored, evaluated = novelty_values(candidates, limit, penalty, encoder_args, kde_args, codes)
        queries, kernels = queries + scored, kernels + evaluated
        first = tell(zs[g], y, values, g, weights, mu, constants, m, sigma, C, B, BD_t, p_sigma, p_c)
        if values[first] < best_value:
            best, best_value = candidates[first].copy(), values[first]
    return best, best_value, queries, kernels
