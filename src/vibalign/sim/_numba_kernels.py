"""The numba kernels behind :func:`vibalign.sim._kernels.kernels` (imported only there).

Module-level functions, not closures: numba keys a cached closure on its pickled free
variables, and a jitted callee pickles differently in every process, so a kernel that
called another one (the slab set-up calls ``probe_frame``) was compiled again in every
new process (about 5 s) and its cache index grew by one entry each time.
"""

from __future__ import annotations

import contextlib
import math
import threading

import numba
import numpy as np

f32 = np.float32
jit = numba.njit(cache=True, nogil=True, error_model="numpy")

# The geometry kernels let LLVM contract to FMA, reassociate, and assume finite values
# (every input is finite by construction): 8 % less CPU per benchmark restoration,
# measured (6 % without the finite-value flags), node images still within float32
# rounding of numpy's.  The grey levels themselves keep IEEE arithmetic (the scaling,
# clip and rounding of numpy's path); their log is a series within 3 ulps.
_FASTMATH = True
fast_jit = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
# kernels with a prange over independent parts (numba's threads; one thread inside a
# parallel task, every core in a lone process: ``vibalign.energy._core.fft_workers``)
_PARALLEL = {"cache": True, "nogil": True, "error_model": "numpy", "parallel": True}
# In these, only the prange loops may be parallel: numba turns an array expression, a
# slice assignment, np.zeros or a reduction into a parallel loop even in the serial
# branch, which inside a one-thread benchmark task wakes numba's pool on cores the other
# tasks hold (measured: without them `benchmark paper` took 83 s instead of 111)
par_jit = numba.njit(fastmath=_FASTMATH, **_PARALLEL)
par_ieee_jit = numba.njit(**_PARALLEL)  # parallel, IEEE arithmetic (the grey levels)


_LAUNCH = threading.Lock()  # held while a thread's parallel kernels run


@contextlib.contextmanager
def parallel_threads(requested: int):
    """The number of threads for the parallel kernels launched in this block.

    ``requested`` (``-1``: every thread numba has), within 1 and numba's pool; 1 while
    another Python thread is inside such a block, since numba's default (workqueue)
    threading layer takes one parallel launch at a time and aborts the process on a
    second.  With 1 the kernels take their serial loops and launch nothing."""
    pool = numba.config.NUMBA_NUM_THREADS
    n = pool if requested < 0 else max(1, min(int(requested), pool))
    if n > 1 and _LAUNCH.acquire(blocking=False):
        try:
            numba.set_num_threads(n)
            yield n
        finally:
            _LAUNCH.release()
    else:
        yield 1


@fast_jit
def probe_frame(xyz, s, position, rot, turned):
    """Scatterer ``s`` in the probe frame: ``(xyz[s] - position) @ rot`` (or unturned)."""
    dx_ = xyz[s, 0] - position[0]
    dy_ = xyz[s, 1] - position[1]
    dz_ = xyz[s, 2] - position[2]
    if not turned:
        return dx_, dy_, dz_
    qx = dx_ * rot[0, 0] + dy_ * rot[1, 0] + dz_ * rot[2, 0]
    qy = dx_ * rot[0, 1] + dy_ * rot[1, 1] + dz_ * rot[2, 1]
    qz = dx_ * rot[0, 2] + dy_ * rot[1, 2] + dz_ * rot[2, 2]
    return qx, qy, qz


@fast_jit
def sincos_reduced(ph):
    """``sin(ph), cos(ph)`` (float32) for ``|ph| <= pi``: Taylor series of the half angle
    in float64 (degree 13 and 14, truncation under 1e-9 at pi/2), then the double-angle
    formulas; within float32 rounding of the exact values, like libm's ``sinf`` and
    ``cosf`` (``tests/test_sim.py``), and cheaper: the slab set-up took 18.7 ms a pose
    instead of 24.5 (default preset, 484 000 candidates, measured side by side)."""
    h = 0.5 * np.float64(ph)
    x2 = h * h
    s = h * (1.0 + x2 * (-1 / 6 + x2 * (1 / 120 + x2 * (-1 / 5040 + x2 * (
        1 / 362880 + x2 * (-1 / 39916800 + x2 / 6227020800))))))  # fmt: skip
    c = 1.0 + x2 * (-0.5 + x2 * (1 / 24 + x2 * (-1 / 720 + x2 * (1 / 40320 + x2 * (
        -1 / 3628800 + x2 * (1 / 479001600 - x2 / 87178291200))))))  # fmt: skip
    return f32(2.0 * s * c), f32((c - s) * (c + s))


@par_jit
def fill_zero(a, threads):
    """``a[...] = 0`` for a flat float32 array, in steps on ``threads`` threads."""
    n = a.shape[0]
    step = 1 << 18
    n_steps = (n + step - 1) // step
    if threads > 1:
        for q in numba.prange(n_steps):
            a[q * step : min(n, (q + 1) * step)] = 0
    else:
        for i in range(n):
            a[i] = 0


@fast_jit
def add_bilinear(grid, rows, cols, values, h, w):
    """Add complex point values to ``grid`` (H*W, flat) by bilinear splatting at
    fractional pixel coordinates; points outside ``[0, H-1) x [0, W-1)`` are dropped
    (:func:`vibalign.sim._imaging.splat_iq`, added in place)."""
    for i in range(rows.shape[0]):
        r = rows[i]
        c = cols[i]
        if not (r >= 0 and r < h - 1 and c >= 0 and c < w - 1):
            continue
        r0 = int(r)
        c0 = int(c)
        fr = f32(r - r0)
        fc = f32(c - c0)
        v = np.complex64(values[i])
        j = r0 * w + c0
        grid[j] += v * ((1 - fr) * (1 - fc))
        grid[j + 1] += v * ((1 - fr) * fc)
        grid[j + w] += v * (fr * (1 - fc))
        grid[j + w + 1] += v * (fr * fc)


@fast_jit
def _near_flags(xyz32, i0, i1, ax, ay, az, offset, limit, near):
    """``near[i]`` for points ``i0:i1`` (see :func:`near_plane`): their count."""
    c = 0
    for i in range(i0, i1):
        q = xyz32[i, 0] * ax + xyz32[i, 1] * ay + xyz32[i, 2] * az - offset
        near[i] = abs(q) <= limit
        c += near[i]
    return c


@fast_jit
def _near_write(near, i0, i1, out, at):
    """The indices ``i0 <= i < i1`` where ``near[i]``, written from ``out[at]``."""
    n = at
    for i in range(i0, i1):
        if near[i]:  # (an unconditional store would reach the next step's first place)
            out[n] = i
            n += 1
    return n - at


_NEAR_CHUNK = 65536  # points per parallel step of near_plane


@par_jit
def near_plane(threads, xyz32, axis, offset, limit, out):
    """Indices (into ``out``, in order; returned as a count) of the points whose
    coordinate along ``axis`` minus ``offset`` is within ``limit`` (float32: a coarse
    cut that the slab set-up refines in float64).  On ``threads`` threads: each step
    flags and counts its points, then writes them at its place (the same indices
    whatever the number)."""
    ax, ay, az = axis[0], axis[1], axis[2]
    n = xyz32.shape[0]
    near = np.empty(n, np.bool_)
    if threads <= 1:
        _near_flags(xyz32, 0, n, ax, ay, az, offset, limit, near)
        return _near_write(near, 0, n, out, 0)
    n_chunks = (n + _NEAR_CHUNK - 1) // _NEAR_CHUNK
    counts = np.empty(n_chunks, np.int64)
    for q in numba.prange(n_chunks):
        i0 = q * _NEAR_CHUNK
        i1 = min(n, i0 + _NEAR_CHUNK)
        counts[q] = _near_flags(xyz32, i0, i1, ax, ay, az, offset, limit, near)
    starts = np.empty(n_chunks, np.int64)
    total = 0
    for q in range(n_chunks):
        starts[q] = total
        total += counts[q]
    for q in numba.prange(n_chunks):
        i0 = q * _NEAR_CHUNK
        _near_write(near, i0, min(n, i0 + _NEAR_CHUNK), out, starts[q])
    return total


@fast_jit
def _cut_range(
    j0, j1, xyz, sel, position, rot, turned, ext_cut, row_scale, row_off, col_scale, col_off,
    hp, wp, level_of, stripe_rows, n_stripes, keep, key, count,
):  # fmt: skip
    """Pass 1 of :func:`slab_setup` over candidates ``j0:j1``: kept or not, the part,
    and the count kept per part (``count``)."""
    for j in range(j0, j1):
        s = sel[j]
        qx, qy, qz = probe_frame(xyz, s, position, rot, turned)
        rows = qz * row_scale + row_off
        cols = qx * col_scale + col_off
        inside = abs(qy) <= ext_cut and rows >= 1 and rows < hp - 2
        keep[j] = inside and cols >= 1 and cols < wp - 2
        if keep[j]:
            key[j] = level_of[s] * n_stripes + min(int(rows) // stripe_rows, n_stripes - 1)
    for j in range(j0, j1):
        if keep[j]:
            count[key[j]] += 1


@fast_jit
def _place_range(j0, j1, keep, key, at, src):
    """The kept candidates ``j0:j1`` at their places: ``src[place] = j`` (``at``: the
    chunk's next place in each part)."""
    for j in range(j0, j1):
        if keep[j]:
            part = key[j]
            src[at[part]] = j
            at[part] += 1


@fast_jit
def _setup_range(
    j0, j1, xyz, sel, position, rot, turned, row_scale, row_off, col_scale, col_off, wp,
    table, bz0, bdz, bdy, extent, amp, gain, rho, tang, k2, src, qy32, qz32, base, cell,
    pack,
):  # fmt: skip
    """Pass 2 of :func:`slab_setup` over the places ``j0:j1`` of the kept points, in
    order (``src``: each place's candidate): the reads follow the candidates' order
    within a part and the writes are contiguous.  Three sub-passes: the gathers, the
    contiguous branch-free arithmetic (cell, carrier: vectorised), the beam's table
    (measured side by side: 17.9 -> 16.7 ms a pose on one thread, default preset)."""
    nz, ny = table.shape
    two_pi = 2.0 * math.pi
    inv_two_pi = 1.0 / two_pi
    z_top = nz - 1.000001
    inv_dy32 = f32(1.0 / bdy)
    n = j1 - j0
    # pass 1, gathers: the points' positions (probe frame), amplitudes, shear basis
    q = np.empty((3, n), np.float64)
    amp_t = np.empty(n, np.float32)
    for t in range(n):
        m = j0 + t
        s = sel[src[m]]
        qx, qy, qz = probe_frame(xyz, s, position, rot, turned)
        q[0, t] = qx
        q[1, t] = qy
        q[2, t] = qz
        amp_t[t] = amp[s]
        pack[_P_GAIN, m] = gain[s]
        for c in range(3):
            if turned:
                rv = rho[s, 0] * f32(rot[0, c]) + rho[s, 1] * f32(rot[1, c])
                rv += rho[s, 2] * f32(rot[2, c])
                tv = tang[s, 0] * f32(rot[0, c]) + tang[s, 1] * f32(rot[1, c])
                tv += tang[s, 2] * f32(rot[2, c])
            else:
                rv = rho[s, c]
                tv = tang[s, c]
            pack[_P_RHO + c, m] = rv
            pack[_P_TANG + c, m] = tv
    # pass 2, contiguous and branch-free (vectorised): cell, carrier
    for t in range(n):
        m = j0 + t
        qx = q[0, t]
        qy = q[1, t]
        qz = q[2, t]
        rows = qz * row_scale + row_off
        cols = qx * col_scale + col_off
        qy32[m] = qy
        qz32[m] = qz
        r0 = np.floor(rows)
        c0 = np.floor(cols)
        cell[m] = int(r0) * wp + int(c0)
        pack[_P_FR, m] = rows - r0
        pack[_P_FC, m] = cols - c0
        # depth carrier exp(-i k2 qz): reduced in float64, evaluated in float32
        ph = k2 * qz
        ph = f32(ph - math.floor(ph * inv_two_pi + 0.5) * two_pi)
        a = amp_t[t]
        sn, cs = sincos_reduced(ph)
        pack[_P_B1, m] = a * cs  # the carrier, for pass 3
        pack[_P_B1 + 1, m] = -(a * sn)
    # pass 3: the elevation beam, bilinear in (|y|, z), slope along |y| with y's sign
    for t in range(n):
        m = j0 + t
        qy = q[1, t]
        qz = q[2, t]
        ay = abs(qy)
        fy = ay / bdy
        fz = (qz - bz0) / bdz
        fz = min(max(fz, 0.0), z_top)
        iy = min(int(fy), ny - 2)
        iz = int(fz)
        ty = f32(fy - iy)
        tz = f32(fz - iz)
        t00 = table[iz, iy]
        t01 = table[iz, iy + 1]
        near = t00 + (table[iz + 1, iy] - t00) * tz
        far = t01 + (table[iz + 1, iy + 1] - t01) * tz
        step = far - near
        if ay <= extent:
            w0 = near + step * ty
            wy = step * (-inv_dy32 if qy < 0 else inv_dy32)
        else:
            w0 = np.complex64(0)
            wy = np.complex64(0)
        bv = np.complex64(complex(pack[_P_B1, m], pack[_P_B1 + 1, m]))
        base[m] = bv
        v0 = bv * w0
        v1 = bv * wy
        pack[_P_B0, m] = v0.real
        pack[_P_B0 + 1, m] = v0.imag
        pack[_P_B1, m] = v1.real
        pack[_P_B1 + 1, m] = v1.imag


_SETUP_CHUNK = 16384  # candidates per parallel step of the slab set-up

# the rows of the set-up's packed float32 point data (PACK_ROWS, n), all the splat reads
# but the cell: contiguous rows of one array, so that the splat's arithmetic vectorises
_P_GAIN, _P_RHO, _P_TANG, _P_B0, _P_B1, _P_FR, _P_FC = 0, 1, 4, 7, 9, 11, 12
PACK_ROWS = 13
#: each field's first row and number of rows (b0, b1: real, imaginary)
PACK_ROWS_OF = {
    "gain": (_P_GAIN, 1), "rho": (_P_RHO, 3), "tang": (_P_TANG, 3), "b0": (_P_B0, 2),
    "b1": (_P_B1, 2), "fr": (_P_FR, 1), "fc": (_P_FC, 1),
}  # fmt: skip


@par_jit
def slab_setup(
    threads, xyz, sel, position, rot, turned, ext_cut, row_scale, row_off, col_scale,
    col_off, hp, wp, table, bz0, bdz, bdy, extent, amp, gain, rho, tang, k2, level_of,
    n_levels, stripe_rows, n_stripes, keep, key, src, qy32, qz32, base, cell, pack,
):  # fmt: skip
    """Per candidate scatterer: the probe-frame cut and everything the splat needs.

    Returns the kept count per part: node group (``level_of``: each box scatterer's
    group) and grid stripe (``n_stripes`` of ``stripe_rows`` rows, by the cell's row),
    group by group, stripe by stripe.  Fills, in that order and each part in candidate
    order, the first entries of the output arrays (at least as long as ``sel``: a
    workspace the caller keeps, as fresh arrays of this size cost page faults on every
    pose): qy, qz (float32), base (complex64), cell, and the rows of ``pack``
    (``PACK_ROWS``, n) float32: gain, rho and tang in the probe frame, b0 and b1 (real,
    imaginary), fr, fc (``keep``, ``key`` and ``src``: scratch).  The two passes over the
    candidates run on ``threads`` threads (each candidate on its own, its place decided
    in order in between: the same arrays whatever the number)."""
    n = sel.shape[0]
    # one step on one thread, else steps of _SETUP_CHUNK candidates (the same arrays)
    size = _SETUP_CHUNK if threads > 1 else max(n, 1)
    n_chunks = (n + size - 1) // size
    n_keys = n_levels * n_stripes
    # pass 1: kept or not and the part, with each step's count per part
    at = np.empty((n_chunks, n_keys), np.int64)
    for q in range(n_chunks):
        for part in range(n_keys):
            at[q, part] = 0
    if threads > 1:
        for q in numba.prange(n_chunks):
            _cut_range(
                q * size, min(n, (q + 1) * size), xyz, sel, position, rot, turned, ext_cut,
                row_scale, row_off, col_scale, col_off, hp, wp, level_of, stripe_rows,
                n_stripes, keep, key, at[q],
            )  # fmt: skip
    else:
        for q in range(n_chunks):
            _cut_range(
                q * size, min(n, (q + 1) * size), xyz, sel, position, rot, turned, ext_cut,
                row_scale, row_off, col_scale, col_off, hp, wp, level_of, stripe_rows,
                n_stripes, keep, key, at[q],
            )  # fmt: skip
    # each step's first place in each part (the parts in order, each in candidate order)
    counts = np.empty(n_keys, np.int64)
    for part in range(n_keys):
        counts[part] = 0
        for q in range(n_chunks):
            counts[part] += at[q, part]
    start = 0
    for part in range(n_keys):
        for q in range(n_chunks):
            c = at[q, part]
            at[q, part] = start
            start += c
    n_kept = start
    if threads > 1:
        for q in numba.prange(n_chunks):
            _place_range(q * size, min(n, (q + 1) * size), keep, key, at[q], src)
    else:
        for q in range(n_chunks):
            _place_range(q * size, min(n, (q + 1) * size), keep, key, at[q], src)
    # pass 2: each kept point at its place
    if threads > 1:
        for q in numba.prange((n_kept + size - 1) // size):
            _setup_range(
                q * size, min(n_kept, (q + 1) * size), xyz, sel, position, rot, turned,
                row_scale, row_off, col_scale, col_off, wp, table, bz0, bdz, bdy, extent, amp,
                gain, rho, tang, k2, src, qy32, qz32, base, cell, pack,
            )  # fmt: skip
    else:
        _setup_range(
            0, n_kept, xyz, sel, position, rot, turned, row_scale, row_off, col_scale, col_off,
            wp, table, bz0, bdz, bdy, extent, amp, gain, rho, tang, k2, src, qy32, qz32, base,
            cell, pack,
        )  # fmt: skip
    return counts


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH, inline="always")
def _moved_point(pack, i, sb, cb):
    """Point ``i`` turned by ``(sin, cos - 1) = (sb, cb)`` about the shaft: its lateral
    and axial displacement and its value (the beam's first-order change with the
    elevation displacement), before the carrier's change."""
    d_x = cb * pack[_P_RHO, i] + sb * pack[_P_TANG, i]
    d_y = cb * pack[_P_RHO + 1, i] + sb * pack[_P_TANG + 1, i]
    d_z = cb * pack[_P_RHO + 2, i] + sb * pack[_P_TANG + 2, i]
    vre = pack[_P_B0, i] + pack[_P_B1, i] * d_y
    vim = pack[_P_B0 + 1, i] + pack[_P_B1 + 1, i] * d_y
    return d_x, d_z, vre, vim


@fast_jit
def _exact_point(pack, i, phi, k2f, large):
    """Point ``i`` at angle ``phi`` with libm's ``sin`` and ``cos`` of the carrier
    phase (and of the tissue's turn where it is ``large``): its value and move."""
    one = f32(1.0)
    beta = phi * pack[_P_GAIN, i]
    if large:
        sb = math.sin(beta)
        cb = math.cos(beta) - one
    else:
        b2 = beta * beta
        sb = beta * (one - b2 * f32(1.0 / 6.0))
        cb = b2 * (b2 * f32(1.0 / 24.0) - f32(0.5))
    d_x, d_z, vre, vim = _moved_point(pack, i, sb, cb)
    ph = k2f * d_z
    sn = math.sin(ph)
    cs = math.cos(ph)
    return vre * cs + vim * sn, vim * cs - vre * sn, d_x, d_z


_RUN = 1000  # points per step of the splat (not a power of two: no cache-set aliasing)


@fast_jit
def splat_nodes(grids, pack, cell, phis, k2, inv_dz, inv_dx, wp, large, start, stop):
    """Add the points ``start:stop`` (the set-up's ``pack`` and ``cell``), moved to each
    angle of ``phis``, to ``grids`` (K, Hp*Wp) by bilinear splatting.

    In runs of points: per angle one branch-free pass over the run (displacement, beam
    and carrier update as Taylor series, the new cell and offsets), which LLVM
    vectorises, then the scattered adds.  A point whose carrier phase changes by more
    than 1 rad (the needle's neighbours; under 1 rad the series' error is below float32
    rounding) is evaluated again with libm's functions, and every point where the
    tissue's turn is ``large``."""
    k = phis.shape[0]
    k2f = f32(k2)
    one = f32(1.0)
    sixth = f32(1.0 / 6.0)
    c24 = f32(1.0 / 24.0)
    half = f32(0.5)
    s3, s5, s7, s9 = f32(-1 / 6), f32(1 / 120), f32(-1 / 5040), f32(1 / 362880)
    c2, c4, c6, c8, c10 = (
        f32(-0.5),
        f32(1 / 24),
        f32(-1 / 720),
        f32(1 / 40320),
        f32(-1 / 3628800),
    )
    wp32 = np.int32(wp)
    tmp = np.empty((5, _RUN + 24), np.float32)  # value (re, im), phase, offsets
    step = np.empty(_RUN + 24, np.int32)  # the cell's move
    for a in range(start, stop, _RUN):
        m = min(stop, a + _RUN) - a
        for kk in range(k):
            phi = phis[kk]
            g = grids[kk]
            for t in range(m):
                i = a + t
                beta = phi * pack[_P_GAIN, i]
                b2 = beta * beta
                sb = beta * (one - b2 * sixth)
                cb = b2 * (b2 * c24 - half)
                d_x, d_z, vre, vim = _moved_point(pack, i, sb, cb)
                ph = k2f * d_z
                x2 = ph * ph
                sn = ph * (one + x2 * (s3 + x2 * (s5 + x2 * (s7 + x2 * s9))))
                cs = one + x2 * (c2 + x2 * (c4 + x2 * (c6 + x2 * (c8 + x2 * c10))))
                tmp[0, t] = vre * cs + vim * sn
                tmp[1, t] = vim * cs - vre * sn
                tmp[2, t] = ph
                r = pack[_P_FR, i] + d_z * inv_dz
                c = pack[_P_FC, i] + d_x * inv_dx
                sr = np.floor(r)
                sc = np.floor(c)
                tmp[3, t] = r - sr
                tmp[4, t] = c - sc
                step[t] = np.int32(sr) * wp32 + np.int32(sc)
            for t in range(m):
                i = a + t
                vre = tmp[0, t]
                vim = tmp[1, t]
                r = tmp[3, t]
                c = tmp[4, t]
                j = cell[i] + step[t]
                if large or abs(tmp[2, t]) > one:
                    vre, vim, d_x, d_z = _exact_point(pack, i, phi, k2f, large)
                    if large:
                        r = pack[_P_FR, i] + d_z * inv_dz
                        c = pack[_P_FC, i] + d_x * inv_dx
                        sr = np.floor(r)
                        sc = np.floor(c)
                        r -= sr
                        c -= sc
                        j = cell[i] + int(sr) * wp + int(sc)
                v = np.complex64(complex(vre, vim))
                vr = v * r
                v0 = v - vr
                g[j] += v0 - v0 * c
                g[j + 1] += v0 * c
                g[j + wp] += vr - vr * c
                g[j + wp + 1] += vr * c


@par_jit
def splat_stripes(grids, stripes, threads, pack, cell, phis, k2, inv_dz, inv_dx, wp, large):
    """:func:`splat_nodes` over points sorted into horizontal stripes of the grid
    (``stripes``: the S + 1 bounds of each stripe's points, indices into ``pack``): the
    even stripes first, then the odd ones, the stripes of each pass on ``threads``
    threads at once.

    A stripe's points move by under a pixel (the caller checks) and splat onto their
    cell's row and the next, so two stripes of one pass, an odd stripe apart, never add
    to the same grid cell: every cell gets its additions in the same order whatever the
    number of threads, and the grids are the same bit for bit."""
    n_s = stripes.shape[0] - 1
    for first in range(2):
        n_pass = (n_s - first + 1) // 2
        if threads > 1:
            for q in numba.prange(n_pass):
                i = first + 2 * q
                splat_nodes(
                    grids, pack, cell, phis, k2, inv_dz, inv_dx, wp, large, stripes[i],
                    stripes[i + 1],
                )  # fmt: skip
        else:
            for q in range(n_pass):
                i = first + 2 * q
                splat_nodes(
                    grids, pack, cell, phis, k2, inv_dz, inv_dx, wp, large, stripes[i],
                    stripes[i + 1],
                )  # fmt: skip


@fast_jit
def _mix_grid_row(out, work, mix_q, r, a0):
    """``out`` = ``sum_s mix_q[s] work[s, r, a0 : a0 + len(out)]`` (the zero weights
    skipped)."""
    n = out.shape[0]
    for c in range(n):
        out[c] = 0
    for s in range(work.shape[0]):
        m = mix_q[s]
        if m != 0:
            row = work[s, r]
            for c in range(n):
                out[c] += m * row[a0 + c]


@fast_jit
def _psf_one(work, mix_q, dst, acc, ext, tmp, kz, kx, r0, c0):
    """One node: ``dst`` (h, 2w) = rows ``r0:r0+h``, columns ``c0:c0+w`` of the circular
    convolution of ``sum_s mix_q[s] work[s]`` (S, Hp, 2 Wp; complex as float32 pairs)
    with ``kz (x) kx``, the mixed rows formed one at a time."""
    hp = work.shape[1]
    wp = work.shape[2] // 2
    w2 = dst.shape[1]
    rz = kz.shape[0] // 2
    rx = kx.shape[0] // 2
    n_ext2 = ext.shape[0]
    a0 = 2 * (c0 - rx)
    inside = c0 - rx >= 0 and c0 + dst.shape[1] // 2 + rx <= wp  # no column wraps
    for i in range(tmp.shape[0]):
        r = (r0 - rz + i) % hp
        if inside:  # mix only the columns c0 - rx .. c0 + w + rx, straight into ext
            _mix_grid_row(ext, work, mix_q, r, a0)
        else:
            _mix_grid_row(acc, work, mix_q, r, 0)
            for c in range(n_ext2 // 2):  # the row's columns c0 - rx .. c0 + w + rx, wrapped
                q = (c0 - rx + c) % wp
                ext[2 * c] = acc[2 * q]
                ext[2 * c + 1] = acc[2 * q + 1]
        t = tmp[i]
        for c in range(w2):
            t[c] = 0
        for j in range(kx.shape[0]):
            kj = kx[j]
            o = 2 * j
            for c in range(w2):
                t[c] += kj * ext[o + c]
    for i in range(dst.shape[0]):
        d = dst[i]
        for c in range(w2):
            d[c] = 0
        for j in range(kz.shape[0]):
            kj = kz[j]
            t = tmp[i + j]
            for c in range(w2):
                d[c] += kj * t[c]


@par_jit
def psf_convolve(work, mix, out, threads, kz, kx, r0, c0):
    """Node images ``out`` (K, h, 2w): the window at ``(r0, c0)`` of ``mix @ work`` (the
    grids (S, Hp, 2 Wp), complex as float32 pairs, mixed by the real ``mix`` (K, S))
    convolved circularly with the separable PSF ``kz (x) kx`` (odd lengths, centred):
    what the FFT product with the PSF's transfer function gives (the taps beyond these
    are below float32 resolution), at a fraction of its cost.  Lateral pass, then axial;
    the nodes on ``threads`` threads (each one on its own: the same images whatever the
    number)."""
    k = out.shape[0]
    h = out.shape[1]
    w2 = out.shape[2]
    rows = h + kz.shape[0] - 1
    n_ext = w2 // 2 + kx.shape[0] - 1
    if threads > 1:
        for q in numba.prange(k):
            acc = np.empty(work.shape[2], np.float32)
            ext = np.empty(2 * n_ext, np.float32)
            tmp = np.empty((rows, w2), np.float32)
            _psf_one(work, mix[q], out[q], acc, ext, tmp, kz, kx, r0, c0)
    else:
        acc = np.empty(work.shape[2], np.float32)
        ext = np.empty(2 * n_ext, np.float32)
        tmp = np.empty((rows, w2), np.float32)
        for q in range(k):
            _psf_one(work, mix[q], out[q], acc, ext, tmp, kz, kx, r0, c0)


# the frame kernel's row loops: float32, fast-math so that LLVM vectorises them (the
# grey levels themselves are computed with IEEE arithmetic, in grey_frames)
_SQRT2_32 = f32(math.sqrt(2.0))
_LN2_32 = f32(math.log(2.0))


@fast_jit
def _mix_row(acc, nodes_f, coef_t, r):
    """``acc`` (2W,) = ``sum_k coef_t[k] nodes_f[k, r]`` (float32 pairs of a complex row)."""
    n = acc.shape[0]
    for j in range(n):
        acc[j] = 0
    for k in range(nodes_f.shape[0]):
        ck = coef_t[k]
        row = nodes_f[k, r]
        for j in range(n):
            acc[j] += ck * row[j]


@fast_jit
def _power_row(power, iq_f, noise_f):
    """``max(|iq + noise|^2, 1e-30)`` of a row (float32 pairs of complex values)."""
    for c in range(power.shape[0]):
        a = iq_f[2 * c] + noise_f[2 * c]
        b = iq_f[2 * c + 1] + noise_f[2 * c + 1]
        power[c] = max(a * a + b * b, f32(1e-30))


@fast_jit
def _ln_row(out, bits, mant, mant_f):
    """``ln`` of positive, normal float32 values given their bits ``bits``: the exponent
    times ln 2 plus ``2 atanh((m - 1) / (m + 1))`` of the mantissa ``m`` taken in
    [0.71, 1.42) (series to degree 11): within 3 float32 ulps of the exact value
    (numpy's vectorised float32 ``log``: about 2; ``tests/test_sim.py``)."""
    one = f32(1.0)
    for c in range(bits.shape[0]):
        mant[c] = (bits[c] & 0x7FFFFF) | 0x3F800000
    for c in range(bits.shape[0]):
        e = f32((bits[c] >> 23) - 127)
        m = mant_f[c]
        big = m > _SQRT2_32
        m = m * f32(0.5) if big else m
        e = e + one if big else e
        q = (m - one) / (m + one)
        q2 = q * q
        odd = one + q2 * (f32(1 / 3) + q2 * (f32(1 / 5) + q2 * (f32(1 / 7) + q2 * (
            f32(1 / 9) + q2 * f32(1 / 11)))))  # fmt: skip
        out[c] = e * _LN2_32 + f32(2.0) * q * odd


@jit
def _grey_block(
    out, r0, r1, mixed, coef, nodes_f, elec_f, e_pick, e_r, e_c, grab, g_pick, g_r, g_c,
    has_grab, ln_to_db, ref_db, dr_db, scale,
):  # fmt: skip
    """Rows ``r0:r1`` of every frame of :func:`grey_frames`."""
    n_t = out.shape[0]
    w = out.shape[2]
    zero = f32(0.0)
    top = f32(255.0)
    acc = np.empty(2 * w, np.float32)
    power = np.empty(w, np.float32)
    bits = power.view(np.int32)
    mant = np.empty(w, np.int32)
    mant_f = mant.view(np.float32)
    ln_p = np.empty(w, np.float32)
    for t in range(n_t):
        ef = elec_f[e_pick[t]]
        gf = grab[g_pick[t]]
        er, ec, gr, gc = e_r[t], e_c[t], g_r[t], g_c[t]
        for r in range(r0, r1):
            if mixed:
                _mix_row(acc, nodes_f, coef[t], r)
                _power_row(power, acc, ef[er + r, 2 * ec : 2 * (ec + w)])
            else:
                _power_row(power, nodes_f[t, r], ef[er + r, 2 * ec : 2 * (ec + w)])
            _ln_row(ln_p, bits, mant, mant_f)
            o = out[t, r]
            for c in range(w):
                g = ln_p[c] * ln_to_db
                g -= ref_db
                g += dr_db
                g *= scale
                g = min(max(g, zero), top)
                if has_grab:
                    g += gf[gr + r, gc + c]
                g = np.rint(g)
                o[c] = np.uint8(min(max(g, zero), top))


@par_ieee_jit
def grey_frames(
    out, threads, mixed, coef, nodes_f, elec_f, e_pick, e_r, e_c, grab, g_pick, g_r, g_c,
    has_grab, ln_to_db, ref_db, dr_db, scale,
):  # fmt: skip
    """8-bit frames ``out`` (T, H, W) from IQ images, row by row: the IQ row (``mixed``:
    ``sum_k coef[t, k] nodes[k]`` from the node images, the ``(T, H, W)`` stack never
    formed; else row ``t`` of an IQ stack), the electronic noise (a window of the scaled,
    tiled pool field ``elec[e_pick[t]]`` at corner ``(e_r[t], e_c[t])``), the power, its
    log compression, the frame-grabber noise, rounding and clip.  Complex arrays come
    as float32 views (``nodes_f`` (K or T, H, 2W), ``elec_f`` (P, 2H, 4W)).

    In blocks of rows, so that the node images' rows stay in the cache across all
    frames; the blocks on ``threads`` threads (every pixel on its own: the same frames
    whatever the number)."""
    h = out.shape[1]
    block = 8
    n_blocks = (h + block - 1) // block
    if threads > 1:
        for q in numba.prange(n_blocks):
            _grey_block(
                out, q * block, min(h, (q + 1) * block), mixed, coef, nodes_f, elec_f, e_pick,
                e_r, e_c, grab, g_pick, g_r, g_c, has_grab, ln_to_db, ref_db, dr_db, scale,
            )  # fmt: skip
    else:
        for q in range(n_blocks):
            _grey_block(
                out, q * block, min(h, (q + 1) * block), mixed, coef, nodes_f, elec_f, e_pick,
                e_r, e_c, grab, g_pick, g_r, g_c, has_grab, ln_to_db, ref_db, dr_db, scale,
            )  # fmt: skip


@fast_jit
def tile_basis(pts, owner, tip, d, a, coupling, decay_power, cutoff, tip_decay):
    """The shear basis of tile scatterers (``pts`` (N, 4) float32: x, y, z, amplitude),
    without those above the skin (amplitude 0) or inside the shaft: the kept count and
    xyz (float64), xyz32, amp, gain, swing, rho, tang, owner (as :func:`shear_basis`;
    ``cutoff <= 0``: none)."""
    n = pts.shape[0]
    xyz = np.empty((n, 3), np.float64)
    xyz32 = np.empty((n, 3), np.float32)
    amp = np.empty(n, np.float32)
    gain_out = np.empty(n, np.float32)
    swing = np.empty(n, np.float64)
    rho_out = np.empty((n, 3), np.float32)
    tang_out = np.empty((n, 3), np.float32)
    owner_out = np.empty(n, owner.dtype)
    power = decay_power + 1.0
    m = 0
    for i in range(n):
        if pts[i, 3] == 0:
            continue
        x, y, z = np.float64(pts[i, 0]), np.float64(pts[i, 1]), np.float64(pts[i, 2])
        r0, r1, r2_ = x - tip[0], y - tip[1], z - tip[2]
        s_ax = r0 * d[0] + r1 * d[1] + r2_ * d[2]
        p0, p1, p2 = r0 - s_ax * d[0], r1 - s_ax * d[1], r2_ - s_ax * d[2]
        rr = p0 * p0 + p1 * p1 + p2 * p2
        if rr < a * a and s_ax <= 0:
            continue  # inside the steel shaft
        radial = math.sqrt(rr)
        r = max(radial, a)
        g = coupling * (a / r) ** power
        if cutoff > 0:
            g = g * math.exp(-(r - a) / cutoff)
        if s_ax > 0:
            g = g * math.exp(-max(s_ax, 0.0) / tip_decay)
        xyz[m, 0], xyz[m, 1], xyz[m, 2] = x, y, z
        xyz32[m, 0], xyz32[m, 1], xyz32[m, 2] = pts[i, 0], pts[i, 1], pts[i, 2]
        amp[m] = pts[i, 3]
        gain_out[m] = g
        swing[m] = g * radial
        rho_out[m, 0], rho_out[m, 1], rho_out[m, 2] = p0, p1, p2
        tang_out[m, 0] = d[1] * p2 - d[2] * p1
        tang_out[m, 1] = d[2] * p0 - d[0] * p2
        tang_out[m, 2] = d[0] * p1 - d[1] * p0
        owner_out[m] = owner[i]
        m += 1
    return m, xyz, xyz32, amp, gain_out, swing, rho_out, tang_out, owner_out
