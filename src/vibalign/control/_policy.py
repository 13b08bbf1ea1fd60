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

__all__ = ["bracketed", "model_fit", "next_position", "pose_variance", "seek_target"]

#: Candidates whose predicted variance is within this fraction of the best one's are
#: equally good; the one nearest the probe wins (a shorter move, less time).
DESIGN_TIE = 0.01


def _merged(history, sigmas, landscape_cv: float = 0.0):
    """Per distinct position: mean energy and the standard deviation of that mean.

    The landscape's bumps (``landscape_cv`` times the energy) belong to the pose, so the
    windows at one pose share them: only the rest of each window's variance averages
    down with repeats (:func:`pose_variance`).
    """
    pts: dict[float, list[tuple[float, float]]] = {}
    for (x, e), s in zip(history, sigmas, strict=True):
        pts.setdefault(round(x, 6), []).append((e, s))
    xs = sorted(pts)
    es, ss = [], []
    for x in xs:
        vals = pts[x]
        mean = sum(v[0] for v in vals) / len(vals)
        es.append(mean)
        own = [max(v[1] ** 2 - (landscape_cv * v[0]) ** 2, 0.0) for v in vals]
        ss.append(math.sqrt(pose_variance(mean, own, landscape_cv)))
    return xs, es, ss


def pose_variance(energy: float, own_variances, landscape_cv: float) -> float:
    """Variance of the mean energy of the windows at one pose.

    ``(landscape_cv * energy)^2`` (the pose's own bump, shared by its windows) plus the
    mean of the windows' other variances (repeatability, spread, noise floor) over their
    number: repeating a window averages its noise, never the landscape's bump.
    """
    n = len(own_variances)
    return (landscape_cv * energy) ** 2 + sum(own_variances) / (n * n)


def bracketed(history, sigmas, *, z: float, e_low: float = 0.0, landscape_cv: float = 0.0) -> bool:
    """The best position has, on each side, a window lower by more than ``z`` sd."""
    xs, es, ss = _merged(history, sigmas, landscape_cv)
    if len(xs) < 3:
        return False
    i = max(range(len(xs)), key=es.__getitem__)
    if i == 0 or i == len(xs) - 1 or es[i] <= e_low:
        return False

    def lower(j: int) -> bool:
        return es[i] - es[j] > z * math.hypot(ss[i], ss[j])

    return any(lower(j) for j in range(i)) and any(lower(j) for j in range(i + 1, len(xs)))


def model_fit(cfg, history, sigmas) -> PeakFit | None:
    """The estimator over every pose so far, with the configuration's priors.

    Windows repeated at one pose enter as their mean, with the variance of that mean
    (:func:`pose_variance`): they share the pose's landscape bump, so fitting them as
    independent entries would count that bump once per repeat.
    """
    xs, es, ss = _merged(history, sigmas, cfg.landscape_cv)
    return fit_peak(
        xs,
        es,
        ss,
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
    xs, es, ss = _merged(history, sigmas, cfg.landscape_cv)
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
    ``min_step`` of a visited position is that position (a repeat); a repeat adds only
    what it takes off that pose's variance (:func:`pose_variance`: the noise averages,
    the landscape's bump does not).  Ties (within 1 %) go to the candidate nearest the
    probe.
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
    lcv = cfg.landscape_cv
    at_pose: dict[float, list[tuple[float, float]]] = {}
    for (hx, he), hs in zip(history, sigmas, strict=True):
        at_pose.setdefault(round(hx, 6), []).append((he, hs))
    p = history[-1][0]
    scored = []
    for x in sorted(cands):
        e = float(fit.predict(x))
        s = energy_sigma(e, relative=rel, noise_floor=floor, floor_relative=cfg.floor_uncertainty)
        seen = at_pose.get(round(x, 6))
        if seen:  # a repeat: the information it adds to that pose's mean
            mean = sum(v[0] for v in seen) / len(seen)
            own = [max(v[1] ** 2 - (lcv * v[0]) ** 2, 0.0) for v in seen]
            before = pose_variance(mean, own, lcv)
            after = pose_variance(mean, [*own, max(s * s - (lcv * e) ** 2, 0.0)], lcv)
            gain = 1.0 / after - 1.0 / before if after > 0 and before > 0 else 0.0
            if not gain > 0:
                scored.append((math.inf, abs(x - p), x))
                continue
            s = 1.0 / math.sqrt(gain)
        scored.append((center_variance_after(fit, x, s), abs(x - p), x))
    finite = [t for t in scored if math.isfinite(t[0])]
    if not finite:  # a degenerate fit (e.g. zero energies): no design, stay nearest
        return min(scored, key=lambda t: t[1])[2]
    best = min(v for v, _, _ in finite)
    close = [t for t in finite if t[0] <= best + DESIGN_TIE * abs(best)]
    return min(close, key=lambda t: t[1])[2]
