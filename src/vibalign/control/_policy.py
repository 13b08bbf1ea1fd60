"""The policy of strategy "model": where to put the next window, and when to stop.

1. **Bracket.**  From the start and the probe step, step outwards on the side of the
   best window (steps of at least S, growing by ``grow`` while the energy keeps
   rising) until, on each side of the best position, a window is lower by more than
   ``bracket_z`` standard deviations of the difference.
2. **Narrow.**  Fit the attenuation model to every window (:func:`fit_peak`) and put
   the next window where it most reduces the predicted variance of the peak position
   (:func:`center_variance_after`): candidates at ``design_widths`` attenuation widths
   either side of the estimate, and the positions already visited (a repeat is chosen
   only when it narrows the interval most, i.e. where it changes the decision).
3. **Stop** when the interval's half-width is below ``peak_tolerance`` (status
   "converged") or when the budget ``max_positions`` would be spent (status "budget"),
   with a final move to the estimate.

A pure function of the state and the configuration (docs/algorithm.md).
"""

from __future__ import annotations

import math

from ._estimator import PeakFit, center_variance_after, energy_sigma, fit_peak

__all__ = ["bracketed", "model_fit", "next_position", "seek_target"]

#: Candidates whose predicted variance is within this fraction of the best one's are
#: equally good; the one nearest the probe wins (a shorter move, less time).
DESIGN_TIE = 0.01


def _merged(history, sigmas):
    """Per distinct position: mean energy and the standard deviation of that mean."""
    pts: dict[float, list[tuple[float, float]]] = {}
    for (x, e), s in zip(history, sigmas, strict=True):
        pts.setdefault(round(x, 6), []).append((e, s))
    xs = sorted(pts)
    es, ss = [], []
    for x in xs:
        vals = pts[x]
        es.append(sum(v[0] for v in vals) / len(vals))
        ss.append(math.sqrt(sum(v[1] ** 2 for v in vals)) / len(vals))
    return xs, es, ss


def bracketed(history, sigmas, *, z: float, e_low: float = 0.0) -> bool:
    """The best position has, on each side, a window lower by more than ``z`` sd."""
    xs, es, ss = _merged(history, sigmas)
    if len(xs) < 3:
        return False
    i = max(range(len(xs)), key=es.__getitem__)
    if i == 0 or i == len(xs) - 1 or es[i] <= e_low:
        return False

    def lower(j: int) -> bool:
        return es[i] - es[j] > z * math.hypot(ss[i], ss[j])

    return any(lower(j) for j in range(i)) and any(lower(j) for j in range(i + 1, len(xs)))


def model_fit(cfg, history, sigmas) -> PeakFit | None:
    """The estimator over every window so far, with the configuration's priors."""
    return fit_peak(
        [h[0] for h in history],
        [h[1] for h in history],
        list(sigmas),
        width=float(cfg.width if cfg.width is not None else cfg.flank_distance),
        width_prior_cv=cfg.width_prior_cv,
        floor_fraction=cfg.floor_fraction,
        floor_prior_sd=cfg.floor_prior_sd,
    )


def seek_target(cfg, history, sigmas, last_move: float, origin: float = 0.0) -> tuple[float, str]:
    """Next position while the peak is not bracketed.

    Beyond the explored interval towards its higher edge when the two edges differ by
    more than ``bracket_z`` standard deviations; otherwise (the slope is not yet known
    against the noise) on the side explored less from ``origin``, so that an ambiguous
    first step does not send the probe away.  Steps are at least S and grow by
    ``grow`` while the energy keeps rising that way; a side explored to the travel
    limit is not extended ("travel limit" when the best window lies at that edge).
    """
    xs, es, ss = _merged(history, sigmas)
    travel = cfg.limits.max_travel(cfg.axis)
    diff = es[-1] - es[0]
    if abs(diff) > cfg.bracket_z * math.hypot(ss[-1], ss[0]):
        way = 1 if diff > 0 else -1
    else:
        way = 1 if xs[-1] - origin < origin - xs[0] else -1
    edge = xs[-1] if way > 0 else xs[0]
    if abs(edge) >= travel - 0.5 * cfg.min_step and way * edge > 0:
        if es[-1 if way > 0 else 0] == max(es):
            return edge, "travel limit"  # the energy rises beyond the reachable travel
        way = -way  # that side is explored to the travel limit: the other one
        edge = xs[-1] if way > 0 else xs[0]
    rising = len(history) >= 2 and history[-1][1] > history[-2][1] and last_move * way > 0
    stride = max(cfg.probe_step, cfg.grow * abs(last_move)) if rising else cfg.probe_step
    stride = min(stride, cfg.max_step)
    target = min(max(edge + way * stride, -travel), travel)
    return target, "seek" if abs(target - edge) > 1e-9 else "travel limit"


def next_position(cfg, fit: PeakFit, history, sigmas, *, floor: float | None) -> float:
    """The candidate position whose window most narrows the peak's interval.

    Candidates: ``centre +- k * width`` for ``k`` in ``design_widths`` (within the
    travel limits) and every position already visited.  A candidate within half a
    ``min_step`` of a visited position is that position (a repeat).  Ties (within 1 %)
    go to the candidate nearest the probe.
    """
    travel = cfg.limits.max_travel(cfg.axis)
    visited = sorted({round(h[0], 6) for h in history})
    cands = set(visited)
    for k in cfg.design_widths:
        for way in (-1.0, 1.0):
            x = min(max(fit.center + way * k * fit.width, -travel), travel)
            near = [v for v in visited if abs(v - x) < 0.5 * cfg.min_step]
            cands.add(near[0] if near else round(x, 6))
    rel = math.hypot(cfg.repeat_cv, cfg.landscape_cv)
    p = history[-1][0]
    scored = []
    for x in sorted(cands):
        e = float(fit.predict(x))
        s = energy_sigma(e, relative=rel, noise_floor=floor, floor_relative=cfg.floor_uncertainty)
        scored.append((center_variance_after(fit, x, s), abs(x - p), x))
    finite = [t for t in scored if math.isfinite(t[0])]
    if not finite:  # a degenerate fit (e.g. zero energies): no design, stay nearest
        return min(scored, key=lambda t: t[1])[2]
    best = min(v for v, _, _ in finite)
    close = [t for t in finite if t[0] <= best + DESIGN_TIE * abs(best)]
    return min(close, key=lambda t: t[1])[2]
