"""Channel pruning of a models/ detector with torch-pruning, to a parameter or MAC target.

torch-pruning's dependency graph finds the channels that must go together (a C3's residual adds,
the Concats of the neck, SPPF's pooled copies) so every pruned model still runs. Importance is the
L2 norm of each channel group's weights (``MagnitudeImportance(p=2)``) or, as an option, the
BatchNorm scale (``BNScaleImportance``, network-slimming style). Detect's output convolutions are
never pruned (their channel count is anchors x (5 + nc)).

Every pruned layer keeps a multiple of ``round_to`` channels (default 32: int8 kernels on CPUs and
Tensor Cores work in blocks; FACTS.md measured unrounded pruning slower than no pruning). The
pruning ratio is uniform over layers and searched (bisection) so that the fraction of parameters
(or MACs) removed is the smallest achievable value >= the target. Layer counts are rounded to the
*nearest* multiple (torch-pruning rounds down, which on a narrow model turns a 5 % ratio into
halving a 64-channel layer); the achieved fraction is reported, and it can overshoot the target
on narrow models where one step of ``round_to`` channels is a large share of a layer.
"""

from __future__ import annotations

import copy
import functools
import logging
from dataclasses import dataclass

from earlap.errors import OptionError

log = logging.getLogger(__name__)

SEARCH_SIZE = (64, 64)  # tracing input; the fractions removed do not depend on the input size (a multiple of the strides)


@dataclass
class PruneResult:
    model: object  # the pruned model (a new object)
    ratio: float  # the uniform pruning ratio found
    target: float
    by: str  # "params" or "macs"
    achieved: float  # fraction removed (of params or MACs, as ``by``)
    params_before: int
    params_after: int
    macs_before: float  # at SEARCH_SIZE; see count_macs for the export size
    macs_after: float
    channels: dict  # conv module name -> [in, out] after pruning
    importance: str
    round_to: int

    def as_dict(self) -> dict:
        return {
            "by": self.by, "target": self.target, "achieved": round(self.achieved, 5), "ratio": round(self.ratio, 5),
            "params_before": self.params_before, "params_after": self.params_after,
            "importance": self.importance, "round_to": self.round_to,
        }


def count_params(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def count_macs(model, imgsz) -> float:
    """Multiply-accumulates of one forward at ``imgsz`` (W, H): convolutions (what dominates)."""
    import torch

    w, h = imgsz
    total = [0]

    def hook(mod, inp, out):
        k = mod.kernel_size[0] * mod.kernel_size[1] * (mod.in_channels // mod.groups)
        total[0] += int(out.numel() // out.shape[0]) * k

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    was = model.training
    model.eval()
    try:
        with torch.no_grad():
            model(torch.zeros(1, 3, h, w))
    finally:
        for hk in hs:
            hk.remove()
        model.train(was)
    return float(total[0])


def channel_map(model) -> dict[str, list[int]]:
    """``{conv module name: [in_channels, out_channels]}`` for every Conv2d."""
    import torch

    return {n: [m.in_channels, m.out_channels] for n, m in model.named_modules() if isinstance(m, torch.nn.Conv2d)}


@functools.cache
def _pruner_class():
    """torch-pruning's ``BasePruner`` with nearest rounding. It has no public option for the
    rounding direction (``round_to`` rounds each layer's kept channels down), so this overrides
    its ``_round_to(n_pruned, current_channels, round_to)``, which 1.4-1.6 call for every layer;
    the dependency is pinned to those versions and tests/export/test_prune.py checks the hook is
    still called. A torch-pruning without it is refused, never silently rounded down."""
    import inspect

    import torch_pruning as tp

    base = tp.pruner.BasePruner
    hook = getattr(base, "_round_to", None)
    if hook is None or list(inspect.signature(hook).parameters) != ["self", "n_pruned", "current_channels", "round_to"]:
        raise RuntimeError(f"torch-pruning {getattr(tp, '__version__', '?')} has no BasePruner._round_to(n_pruned, "
                           "current_channels, round_to) to round channel counts to the nearest multiple; install "
                           "torch-pruning>=1.4,<1.7 (pyproject pins it)")

    class NearestRoundPruner(base):
        """torch-pruning's BasePruner, rounding each layer to the nearest multiple (not down)."""

        def _round_to(self, n_pruned, current_channels, round_to):
            keep = current_channels - n_pruned
            r = int(round(keep / round_to)) * round_to
            if r > current_channels:  # current is not a multiple: the nearest multiple below
                r = current_channels - current_channels % round_to
            r = max(r, round_to) if current_channels >= round_to else current_channels
            return max(current_channels - r, 0)

    return NearestRoundPruner


def _importance(name: str):
    import torch_pruning as tp

    if name == "l2":
        return tp.importance.MagnitudeImportance(p=2)
    if name == "bn":
        return tp.importance.BNScaleImportance()
    raise OptionError("{importance} {v!r}: use l2 (weight magnitude) or bn (BatchNorm scale)", "importance", v=name)


def prune_once(model, ratio: float, round_to: int = 32, importance: str = "l2"):
    """A pruned deep copy of ``model`` at a uniform channel ratio."""
    import torch

    m = copy.deepcopy(model)
    was_training = m.training
    m.eval()
    m.export = True
    det = m.model[-1]
    pruner = _pruner_class()(
        m, torch.zeros(1, 3, SEARCH_SIZE[1], SEARCH_SIZE[0]), importance=_importance(importance),
        pruning_ratio=float(ratio), ignored_layers=[det.m], round_to=int(round_to) if round_to > 1 else None,
    )
    pruner.step()
    m.export = False
    m.train(was_training)
    for p in m.parameters():
        p.requires_grad_(True)
    return m


def check_round_to(original, pruned, round_to: int) -> list[str]:
    """Names of convolutions whose channel count changed but is not a multiple of ``round_to``."""
    before, after = channel_map(original), channel_map(pruned)
    det = f"model.{len(pruned.model) - 1}."
    bad = []
    for name, (cin, cout) in after.items():
        if name.startswith(det):
            continue
        if before[name][1] != cout and cout % round_to:
            bad.append(f"{name} out={cout}")
        if before[name][0] != cin and cin % round_to:
            bad.append(f"{name} in={cin}")
    return bad


def prune_to_target(model, size: float | None = None, macs: float | None = None, round_to: int = 32,
                    importance: str = "l2", max_iter: int = 14, progress: bool = True) -> PruneResult:
    """Prune ``model`` (unchanged; a pruned copy is returned) so that at least ``size`` of its
    parameters (or ``macs`` of its MACs) are removed, as close to the target as the rounding allows."""
    from tqdm import tqdm

    if (size is None) == (macs is None):
        raise OptionError("give exactly one of {prune_size} and {prune_macs}", "prune_size", "prune_macs")
    target = float(size if size is not None else macs)
    by = "params" if size is not None else "macs"
    if not 0.0 < target < 1.0:
        name = "prune_size" if by == "params" else "prune_macs"
        raise OptionError("{%s} {v}: must be in (0, 1), a fraction to remove" % name, name, v=target)
    if round_to < 1:
        raise OptionError("{round_to} {v}: must be >= 1", "round_to", v=round_to)
    p0 = count_params(model)
    m0 = count_macs(model, SEARCH_SIZE)

    def removed(m) -> float:
        return 1.0 - (count_params(m) / p0 if by == "params" else count_macs(m, SEARCH_SIZE) / m0)

    # Bracket the ratio: parameters and MACs fall roughly like (1 - ratio)^2.
    guess = min(0.85, max(0.01, 1.0 - (1.0 - target) ** 0.5))
    lo, hi = 0.0, None
    best = None  # (ratio, achieved, model)
    bar = tqdm(total=max_iter, desc=f"prune search ({by} -{target:.1%})", disable=not progress, leave=False)
    n_iter = 0

    def trial(r):
        nonlocal best, lo, hi, n_iter
        m = prune_once(model, r, round_to, importance)
        a = removed(m)
        n_iter += 1
        bar.update(1)
        bar.set_postfix(ratio=f"{r:.4f}", removed=f"{a:.3%}")
        if a >= target:
            hi = r if hi is None else min(hi, r)
            if best is None or a < best[1] or (a == best[1] and r < best[0]):
                best = (r, a, m)
        else:
            lo = max(lo, r)
        return a

    try:
        r = guess
        while hi is None:
            trial(r)
            if hi is None:
                if r >= 0.9:
                    raise OptionError("pruning cannot remove {t} of the {by} with {round_to} {v}; lower the target", "round_to",
                                      t=f"{target:.1%}", by=by, v=round_to)
                r = min(0.9, r * 1.6)
        while n_iter < max_iter and hi - lo >= 2e-3 and best[1] - target >= 0.002:
            trial(0.5 * (lo + hi))
    finally:
        bar.close()
    ratio, achieved, pruned = best
    bad = check_round_to(model, pruned, round_to)
    if bad:  # torch-pruning's contract broken: a bug, not a user error
        raise AssertionError(f"pruned channel counts not multiples of {round_to}: {bad[:5]}")
    if achieved - target > 0.02:
        log.warning("pruning: %.1f%% of %s removed for a target of %.1f%%: with --round-to %d the steps are coarse on this model (try a smaller --round-to)",
                    100 * achieved, by, 100 * target, round_to)
    return PruneResult(
        pruned, ratio, target, by, achieved, p0, count_params(pruned), m0, count_macs(pruned, SEARCH_SIZE),
        channel_map(pruned), importance, round_to,
    )
