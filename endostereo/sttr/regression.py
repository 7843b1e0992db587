"""From raw attention to disparity and occlusion (paper Sec. 3.3).

All functions work on independent epipolar lines: inputs are B x W x W raw attention (dim 1 left
position, dim 2 right position) for B lines, so they run on any chunk of rows.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

SINKHORN_ITERATIONS = 10
#: Window mass under which a pixel counts as unmatched at inference (no renormalisation).
MIN_WINDOW_MASS = 0.1


def _with_dustbins(attn: Tensor, phi: Tensor) -> Tensor:
    """B x W x W -> B x (W+1) x (W+1), the extra row and column filled with ``phi``."""
    b, w, _ = attn.shape
    phi = phi.to(attn.dtype)
    out = torch.cat([attn, phi.expand(b, w, 1)], dim=-1)
    return torch.cat([out, phi.expand(b, 1, w + 1)], dim=-2)


#: Bounds on the scaling vectors of :func:`optimal_transport`'s product form; a line whose
#: scalings leave them is computed in log space instead (float32 keeps about 1e-38 ... 3e38).
SCALING_BOUND = 1e20


def optimal_transport(attn: Tensor, phi: Tensor, iterations: int = SINKHORN_ITERATIONS) -> Tensor:
    """Entropy-regularised optimal transport with a dustbin.

    Marginals are ``1/(2W)`` for each real row/column and ``W/(2W)`` for the dustbin; Sinkhorn
    updates the column potentials first, from zero potentials. The plan is scaled by 2W so that
    each real row sums to 1.

    While a gradient is recorded the iterations run in log space, as published. At inference
    they run on the product form (:func:`_sinkhorn_scaled`), the same iterations with one
    exponential instead of two per entry and iteration, about six times faster; a line whose
    scalings leave :data:`SCALING_BOUND` is recomputed in log space.

    Args:
        attn: B x W x W raw attention (logits; -inf where masked).
        phi: scalar dustbin logit.

    Returns:
        B x (W+1) x (W+1) matching probabilities, last row/column the dustbins.
    """
    b, w, _ = attn.shape
    scores = _with_dustbins(attn, phi)
    marginal = torch.cat([torch.ones(w), torch.tensor([float(w)])]) / (2 * w)
    marginal = marginal.to(device=attn.device, dtype=scores.dtype)
    if torch.is_grad_enabled() and scores.requires_grad:
        return _sinkhorn_log(scores, marginal, iterations)
    plan, ok = _sinkhorn_scaled(scores, marginal, iterations)
    if not bool(ok.all()):
        redo = ~ok
        plan[redo] = _sinkhorn_log(scores[redo], marginal, iterations)
    return plan


def _sinkhorn_log(scores: Tensor, marginal: Tensor, iterations: int) -> Tensor:
    """Sinkhorn in log space: scores B x (W+1) x (W+1), marginal (W+1,); the plan times 2W."""
    b, n, _ = scores.shape
    log_marginal = marginal.log().expand(b, n)
    u = torch.zeros_like(log_marginal)
    v = torch.zeros_like(log_marginal)
    for _ in range(iterations):
        v = log_marginal - torch.logsumexp(scores + u.unsqueeze(2), dim=1)
        u = log_marginal - torch.logsumexp(scores + v.unsqueeze(1), dim=2)
    return (scores + u.unsqueeze(2) + v.unsqueeze(1) + math.log(2.0 * (n - 1))).exp()


def _sinkhorn_scaled(scores: Tensor, marginal: Tensor, iterations: int) -> tuple[Tensor, Tensor]:
    """The iterations of :func:`_sinkhorn_log` on the product form P = diag(a) K diag(b).

    K = exp(scores - r) with r each row's largest score, so every row of K peaks at 1 and no
    entry overflows; zero potentials are a_i = exp(r_i), taken relative to the line's largest
    r (the plan does not change when a is multiplied and b divided by one factor). Each update
    is then a vector-matrix product and a division; both products take the scalings as row
    vectors (1 x (W+1) per line), which torch's batched product runs several times faster than
    a matrix times a column. Returns the plan times 2W (B x (W+1) x (W+1), written over K) and,
    per line, whether every scaling stayed within :data:`SCALING_BOUND` (where one did not, the
    plan of that line is not to be used).
    """
    b, n, _ = scores.shape
    r = scores.amax(dim=2, keepdim=True)
    kernel = (scores - r).exp_()
    rows = (r - r.amax(dim=1, keepdim=True)).exp_().transpose(1, 2)  # a: B x 1 x (W+1)
    cols = rows
    for _ in range(iterations):
        cols = marginal / torch.bmm(rows, kernel)                    # b_j = mu_j / sum_i a_i K_ij
        rows = marginal / torch.bmm(cols, kernel.transpose(1, 2))    # a_i = mu_i / sum_j K_ij b_j
    within = lambda x: ((x > 1 / SCALING_BOUND) & (x < SCALING_BOUND)).all(dim=2).squeeze(1)  # noqa: E731
    ok = within(rows) & within(cols)
    return kernel.mul_(rows.transpose(1, 2)).mul_(cols).mul_(2.0 * (n - 1)), ok


def dustbin_softmax(attn: Tensor, phi: Tensor) -> Tensor:
    """The alternative head: a row-wise softmax over the attention augmented with dustbins."""
    return _with_dustbins(attn, phi).softmax(dim=-1)


def windowed_disparity(match: Tensor, occluded: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Modified winner-take-all over a 3 px window (paper Eq. 5-6).

    The best right match k of each left pixel i and its two neighbours form the window; the
    disparity is the window's mean of (i - j), clipped at 0, weighted by the renormalised
    matching probabilities (out-of-image neighbours weigh 0). The occlusion probability is
    1 - the window's mass.

    Args:
        match: B x W x W matching probabilities (dustbins removed).
        occluded: B x W bool ground-truth occlusion (training) or None (inference).

    Returns:
        disparity B x W (in the units of the sampled positions), occlusion B x W, and the
        window mass B x W before any renormalisation guard (a confidence).

    The published network guards the division differently at inference and in training and
    the occlusion is taken from the guarded mass: at inference, lines whose mass is below
    0.1 are not renormalised and get occlusion 0; in training, ground-truth occluded pixels.
    """
    w = match.shape[-1]
    best = match.argmax(dim=-1)
    window = torch.stack([best - 1, best, best + 1], dim=-1) + 1  # index into the padded line
    padded = F.pad(match, [1, 1], value=0.0)
    weights = torch.gather(padded, -1, window)  # B x W x 3
    mass = weights.sum(-1)
    guarded = mass.clone()
    if occluded is None:
        guarded[guarded < MIN_WINDOW_MASS] = 1.0
    else:
        guarded[occluded] = 1.0
    position = torch.arange(w, dtype=match.dtype, device=match.device)
    shift = (position[:, None] - position[None, :]).clamp_min(0)  # W_left x W_right
    shift = F.pad(shift, [1, 1]).expand(match.shape[0], w, w + 2)
    disparity = (weights / guarded.unsqueeze(-1) * torch.gather(shift, -1, window)).sum(-1)
    return disparity, 1.0 - guarded, mass


def sample_line(values: Tensor, positions: Tensor) -> Tensor:
    """Linear interpolation of ``values`` (B x W x W) along the last dimension at ``positions``
    (B x W), as the published training code does (indices clamped to the line; the weight of the
    right sample is ``position - clamped floor``)."""
    last = values.shape[-1] - 1
    lo = positions.floor().long().clamp(0, last)
    hi = positions.ceil().long().clamp(0, last)
    w_hi = positions - lo
    w_lo = 1 - w_hi
    return (torch.gather(values, -1, lo.unsqueeze(-1)).squeeze(-1) * w_lo
            + torch.gather(values, -1, hi.unsqueeze(-1)).squeeze(-1) * w_hi)
