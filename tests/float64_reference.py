"""Comparisons of float32 paths against a float64 reference run (docs/architecture.md, "Numerical
tolerances"): a path's relative error must be of the size of the float32 reference path's own,
with the discrete choices of the network (ReLU kinks, winner-take-all) pinned to the float64 run's."""
from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import torch
import torch.nn.functional as F

import endostereo.sttr.model as sttr_model

T = TypeVar("T")

#: float32 machine epsilon.
EPS32 = torch.finfo(torch.float32).eps
#: A relative error any float32 path may show from rounding alone, whatever the reference path's:
#: an entry sums up to some thousands of float32 terms, whose rounding grows like the square root
#: of their number, so a few hundred ulps (here 128) with no error in the computation itself.
ROUNDING_FLOOR = 128 * EPS32
#: How much larger than the float32 reference path's error a path's may be: both round the same
#: operations, in another order; a wrong computation is off by far more (one attention gradient
#: 0.1 % off fails the network's gradients by a factor of 10).
ERROR_FACTOR = 4
#: Tensors whose float64 norm is below this share of the norm of all of them together are
#: measured on the scale of all of them, not their own: they are zero but for rounding (a bias
#: right before a normalisation) or the difference of terms some million times larger, so their
#: float32 values are rounding noise (about EPS32 of those terms) on every path.
NEGLIGIBLE_GRADIENT = 1e-6
#: Relative gap between a pixel's best and second-best match under which winner-take-all counts
#: as tied: some hundred times the float32 error of the matching probabilities (about 1e-6).
TIE_GAP = 1e-4


class PinnedBranches:
    """The network's discrete choices, recorded in the float64 run and imposed on the float32 runs,
    so that all runs differentiate the same branch of the network and differ by rounding alone.

    ReLU: a pre-activation within rounding of 0 falls on either side of the kink in float32, and
    one such flip in the context adjustment layer moves every gradient by about 1e-4 of its size;
    ``F.relu`` (what ``nn.ReLU`` calls too) applies the float64 run's masks instead (``relu``;
    values are continuous across the kink, so comparisons of outputs leave it out).
    Winner-take-all: where the float64 run's best two matches of a pixel are a near-tie
    (:data:`TIE_GAP`), a float32 run may pick the other one; there its pick is raised to the next
    float above the other (a change within rounding), so that it takes the float64 run's window.
    Any other pick that differs fails.
    """

    def __init__(self, monkeypatch, relu: bool = True) -> None:
        self.masks: list[torch.Tensor] = []
        self.replay = None
        self.picks: list[torch.Tensor] = []
        self.ties: list[torch.Tensor] = []
        self.line = 0
        if relu:
            monkeypatch.setattr(F, "relu", self._relu)
        windowed = sttr_model.windowed_disparity
        monkeypatch.setattr(sttr_model, "windowed_disparity",
                            lambda match, occ=None: windowed(self._pinned(match), occ))

    def _relu(self, x: torch.Tensor, inplace: bool = False) -> torch.Tensor:
        if self.replay is None:
            self.masks.append(x.detach() > 0)
            mask = self.masks[-1]
        else:
            mask = next(self.replay, None)
            assert mask is not None and mask.shape == x.shape, "this run applies its ReLUs in another order"
        return x.masked_fill(~mask, 0.0)

    def _pinned(self, match: torch.Tensor) -> torch.Tensor:
        """B x W x W matches of the next B lines, with near-tied picks set to the float64 run's."""
        if self.replay is None:
            top = match.detach().topk(2, dim=-1)
            self.picks.append(top.indices[..., 0])
            self.ties.append(top.values[..., 0] - top.values[..., 1] <= TIE_GAP * top.values[..., 0])
            return match
        lines = slice(self.line, self.line + match.shape[0])
        self.line += match.shape[0]
        want, tie = torch.cat(self.picks)[lines], torch.cat(self.ties)[lines]
        best = match.detach().max(dim=-1)
        flipped = best.indices != want
        assert not (flipped & ~tie).any(), "a winner-take-all pick that is no near-tie differs from float64's"
        if not flipped.any():
            return match
        chosen = match.detach().gather(-1, want[..., None])[..., 0]
        above = torch.nextafter(best.values, torch.tensor(float("inf"), dtype=match.dtype))
        raise_by = torch.zeros_like(match).scatter_(-1, want[..., None], torch.where(flipped, above - chosen, 0)[..., None])
        return match + raise_by

    def reference(self, step: Callable[[], T]) -> T:
        """Run ``step`` (the float64 run), recording its choices."""
        self.masks, self.replay, self.picks, self.ties = [], None, [], []
        return step()

    def replayed(self, step: Callable[[], T]) -> T:
        """Run ``step`` (a float32 run) with the float64 run's choices."""
        self.replay, self.line = iter(self.masks), 0
        result = step()
        assert next(self.replay, None) is None, "this run applied fewer ReLUs than the float64 run"
        assert self.line == len(torch.cat(self.picks)), "this run matched other lines than the float64 run"
        return result


def compared(reference: dict[str, torch.Tensor]) -> list[str]:
    """The names of the tensors that are not negligible (:data:`NEGLIGIBLE_GRADIENT`)."""
    whole = torch.cat([g.detach().flatten() for g in reference.values()]).double().norm()
    return [n for n, g in reference.items() if g.detach().double().norm() >= NEGLIGIBLE_GRADIENT * whole]


def assert_as_accurate(candidate: dict[str, torch.Tensor], baseline: dict[str, torch.Tensor],
                       reference: dict[str, torch.Tensor], names: list[str] | None = None) -> None:
    """Each named tensor (all of ``reference``'s by default) of ``candidate`` is within
    :data:`ERROR_FACTOR` times the relative error of ``baseline`` (the float32 reference path)
    plus :data:`ROUNDING_FLOOR`, both against the float64 ``reference``. Negligible tensors
    (:func:`compared`) are measured on the scale of all of them together instead of their own."""
    names = list(reference) if names is None else names
    reference = {n: reference[n].detach().double() for n in names}
    whole = torch.cat([g.flatten() for g in reference.values()]).norm()
    kept = set(compared(reference))
    for name in names:
        want = reference[name]
        scale = want.norm() if name in kept else whole
        err = float((candidate[name].detach().double() - want).norm() / scale)
        base = float((baseline[name].detach().double() - want).norm() / scale)
        assert err <= ERROR_FACTOR * base + ROUNDING_FLOOR, (name, err, base)
