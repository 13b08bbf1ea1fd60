"""The session figure (``Session.plot`` and ``vibalign inspect --plot``)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_session"]


def plot_session(session, *, fig=None):
    """Energy, position, moves and controller states of a session, one panel each.

    Parameters
    ----------
    session : Session
    fig : matplotlib.figure.Figure, optional
        Drawn into (cleared) if given, else a new figure is made.

    Returns
    -------
    fig : matplotlib.figure.Figure
    """
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    if fig is None:
        fig = Figure(figsize=(9, 7.5), layout="constrained")
    else:
        fig.clear()
    n = len(session)
    idx = np.arange(n)
    energies = session.energies
    positions = session.positions
    commands = session.commands
    states = session.states
    best = int(np.argmax(energies)) if n else None
    heat = session.acquisitions[best].heatmap if best is not None else None

    grid = fig.add_gridspec(3, 2, width_ratios=(2.2, 1))
    ax_e = fig.add_subplot(grid[0, 0])
    ax_p = fig.add_subplot(grid[1, 0], sharex=ax_e)
    ax_c = fig.add_subplot(grid[2, 0], sharex=ax_e)
    ax_h = fig.add_subplot(grid[0:2, 1])
    ax_s = fig.add_subplot(grid[2, 1])

    ax_e.plot(idx, energies, "o-", ms=3, color="C0")
    if best is not None:
        ax_e.plot(best, energies[best], "*", ms=12, color="C3", label=f"max (#{best})")
        ax_e.legend(loc="best", fontsize="small")
    ax_e.set_ylabel("E_avg")
    ax_e.set_title(f"session: {n} acquisitions, status {session.status!r}", fontsize="medium")

    ax_p.plot(idx, positions, "o-", ms=3, color="C1")
    ax_p.set_ylabel("position")

    if n:
        ax_c.step(idx, commands[:, 0], where="post", label="requested")
        ax_c.step(idx, commands[:, 1], where="post", label="sent")
        ax_c.plot(idx, commands[:, 2], "x", label="made")
        ax_c.legend(loc="best", fontsize="small")
    ax_c.set_ylabel("move")
    ax_c.set_xlabel("acquisition")
    ax_c.xaxis.set_major_locator(MaxNLocator(integer=True))

    if heat is not None:
        im = ax_h.imshow(heat, cmap="inferno", aspect="auto")
        fig.colorbar(im, ax=ax_h, shrink=0.8)
        ax_h.set_title(f"heatmap #{best}", fontsize="medium")
    else:
        ax_h.text(0.5, 0.5, "no heatmap", ha="center", va="center", transform=ax_h.transAxes)
    ax_h.set_xticks([])
    ax_h.set_yticks([])

    names = sorted({s for s in states})
    if names and any(names):
        codes = np.array([names.index(s) for s in states])
        ax_s.plot(idx, codes, "o", ms=3)
        ax_s.set_yticks(range(len(names)), [s or "-" for s in names], fontsize="small")
        ax_s.set_xlabel("acquisition")
        ax_s.set_title("controller state", fontsize="medium")
    else:
        ax_s.text(
            0.5, 0.5, "no controller states", ha="center", va="center", transform=ax_s.transAxes
        )
        ax_s.set_axis_off()
    return fig
