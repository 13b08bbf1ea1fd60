"""Markdown tables (as in docs/results.md) from a paper-benchmark JSON.

.venv/bin/python benchmarks/paper_markdown.py benchmarks/results/paper.json
"""

from __future__ import annotations

import argparse
import json

from vibalign.control._benchmark import _stats

PAPER = {"translation": ("mm", 0.41, 0.27, 1.13), "rotation": ("deg", 0.51, 0.19, 0.91)}


def tables(result: dict) -> str:
    rows = result["trials"]
    signed = {(r["axis"], r["offset"]) for r in rows}
    per_sign = round(len(rows) / max(1, len(signed)))
    out = []
    for axis, (unit, p_mean, p_std, p_worst) in PAPER.items():
        mine = [r for r in rows if r["axis"] == axis]
        if not mine:
            continue
        out += [
            f"**{axis}** (strategy `{result['strategy']}`, {per_sign} trials per offset and sign)",
            "",
            f"| offset ({unit}, both signs) | n | mean error | std | worst | positions | frames "
            "| sim time (s) | needle visible (CNR > 3) | converged |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        groups = [
            (f"{m:g}", [r for r in mine if abs(r["offset"]) == m])
            for m in sorted({abs(r["offset"]) for r in mine})
        ]
        for label, group in [*groups, ("**all**", mine)]:
            s = _stats(group)
            bold = label == "**all**"
            mean = f"**{s['mean']:.3f}**" if bold else f"{s['mean']:.3f}"
            worst = f"**{s['worst']:.3f}**" if bold else f"{s['worst']:.3f}"
            out.append(
                f"| {label} | {s['n']} | {mean} | {s['std']:.3f} | {worst} | "
                f"{s['positions_mean']:.1f} | {s['frames_mean']:.0f} | {s['sim_s_mean']:.1f} | "
                f"{100 * s['visible_fraction']:.0f} % | {100 * s['converged_fraction']:.0f} % |"
            )
        out += [f"| paper (porcine) | | {p_mean} | {p_std} | {p_worst} | | | | 100 % | |", ""]
    out.append(
        f"Benchmark wall time {result['wall_s']:.0f} s on {result['workers']} worker processes."
    )
    return "\n".join(out)


ANGLE_BINS = ((35, 45), (45, 55), (55, 65))


def by_angle(result: dict) -> str:
    """Mean / worst final error per insertion-angle bin (steeper needles lie closer to
    the probe's centre line, the axis of rotation)."""
    rows = result["trials"]
    head = " | ".join(f"{lo}-{hi} deg" for lo, hi in ANGLE_BINS)
    out = [f"| axis | {head} |", "|---|" + "---|" * len(ANGLE_BINS)]
    for axis, (unit, *_paper) in PAPER.items():
        mine = [r for r in rows if r["axis"] == axis]
        if not mine:
            continue
        cells = []
        for lo, hi in ANGLE_BINS:
            grp = [r for r in mine if lo <= r["overrides"]["insertion_angle_deg"] < hi]
            if grp:
                s = _stats(grp)
                cells.append(f"{s['mean']:.3f} (worst {s['worst']:.3f}, n {s['n']})")
            else:
                cells.append("-")
        out.append(f"| {axis} ({unit}) | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("json", nargs="?", default="benchmarks/results/paper.json")
    args = ap.parse_args()
    with open(args.json, encoding="utf-8") as f:
        result = json.load(f)
    print(tables(result))
    print()
    print("Final error by insertion angle (mean, worst, runs):")
    print()
    print(by_angle(result))


if __name__ == "__main__":
    main()
