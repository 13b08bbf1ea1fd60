"""The numba kernels behind :func:`vibalign.sim._kernels.kernels` (imported only there).

Module-level functions, not closures: numba keys a cached closure on its pickled free
variables, and a jitted callee pickles differently in every process, so a kernel that
called another one (the slab set-up calls ``probe_frame``) was compiled again in every
new process (about 5 s) and its cache index grew by one entry each time.
"""

from __future__ import annotations

import math

import numba
import numpy as np

f32 = np.float32
jit = numba.njit(cache=True, nogil=True, error_model="numpy")

# The geometry kernels let LLVM contract to FMA, reassociate, and assume finite values
# (every input is finite by construction): 8 % less CPU per benchmark restoration,
# measured (6 % without the finite-value flags), node images still within float32
# rounding of numpy's.  The grey-level kernels keep IEEE arithmetic: they round as
# numpy does, grey level for grey level.
_FASTMATH = True
fast_jit = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)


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
def slab_setup(
    xyz, sel, position, rot, turned, ext_cut, row_scale, row_off, col_scale, col_off,
    hp, wp, table, bz0, bdz, bdy, extent, amp, gain, rho, tang, k2, level_of, n_levels,
):  # fmt: skip
    """Per candidate scatterer: the probe-frame cut and everything the splat needs.

    Returns the kept count per node group (``level_of``: each box scatterer's group)
    and, group by group, each group in candidate order: idx, qy, qz (float32), gain,
    rho/tang (3, n) in the probe frame, base, b0, b1 (complex64), cell, fr, fc."""
    n = sel.shape[0]
    nz, ny = table.shape
    # pass 1: the cut, and the size of each group
    keep = np.zeros(n, np.bool_)
    counts = np.zeros(n_levels, np.int64)
    for j in range(n):
        s = sel[j]
        qx, qy, qz = probe_frame(xyz, s, position, rot, turned)
        rows = qz * row_scale + row_off
        cols = qx * col_scale + col_off
        if abs(qy) <= ext_cut and rows >= 1 and rows < hp - 2 and cols >= 1 and cols < wp - 2:
            keep[j] = True
            counts[level_of[s]] += 1
    start = np.zeros(n_levels, np.int64)
    for lv in range(1, n_levels):
        start[lv] = start[lv - 1] + counts[lv - 1]
    idx = np.empty(n, np.int64)
    qy32 = np.empty(n, np.float32)
    qz32 = np.empty(n, np.float32)
    g_out = np.empty(n, np.float32)
    rho_out = np.empty((3, n), np.float32)
    tang_out = np.empty((3, n), np.float32)
    base = np.empty(n, np.complex64)
    b0 = np.empty(n, np.complex64)
    b1 = np.empty(n, np.complex64)
    cell = np.empty(n, np.int64)
    fr = np.empty(n, np.float32)
    fc = np.empty(n, np.float32)
    two_pi = 2.0 * math.pi
    inv_two_pi = 1.0 / two_pi
    z_top = nz - 1.000001
    inv_dy32 = f32(1.0 / bdy)
    m = 0
    for j in range(n):
        if not keep[j]:
            continue
        s = sel[j]
        lv = level_of[s]
        m = start[lv]
        start[lv] += 1
        qx, qy, qz = probe_frame(xyz, s, position, rot, turned)
        rows = qz * row_scale + row_off
        cols = qx * col_scale + col_off
        idx[m] = s
        qy32[m] = qy
        qz32[m] = qz
        g_out[m] = gain[s]
        for c in range(3):
            if turned:
                rv = rho[s, 0] * f32(rot[0, c]) + rho[s, 1] * f32(rot[1, c])
                rv += rho[s, 2] * f32(rot[2, c])
                tv = tang[s, 0] * f32(rot[0, c]) + tang[s, 1] * f32(rot[1, c])
                tv += tang[s, 2] * f32(rot[2, c])
            else:
                rv = rho[s, c]
                tv = tang[s, c]
            rho_out[c, m] = rv
            tang_out[c, m] = tv
        # elevation beam: bilinear in (|y|, z), slope along |y| with the sign of y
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
        # depth carrier exp(-i k2 qz): reduced in float64, evaluated in float32
        ph = k2 * qz
        ph = f32(ph - math.floor(ph * inv_two_pi + 0.5) * two_pi)
        a = amp[s]
        bv = np.complex64(complex(a * math.cos(ph), -(a * math.sin(ph))))
        base[m] = bv
        b0[m] = bv * w0
        b1[m] = bv * wy
        r0 = np.floor(rows)
        c0 = np.floor(cols)
        cell[m] = int(r0) * wp + int(c0)
        fr[m] = rows - r0
        fc[m] = cols - c0
    return counts, idx, qy32, qz32, g_out, rho_out, tang_out, base, b0, b1, cell, fr, fc


@fast_jit
def splat_nodes(
    grids, cell, fr, fc, b0, b1, gain, rho, tang, phis, k2, inv_dz, inv_dx, wp, large
):  # fmt: skip
    """Add the scatterers, moved to each angle of ``phis``, to ``grids`` (K, Hp*Wp)
    by bilinear splatting (in runs of points that keep their data in the cache)."""
    n = gain.shape[0]
    k = phis.shape[0]
    run = 2048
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
    for a in range(0, n, run):
        e = min(n, a + run)
        for kk in range(k):
            phi = phis[kk]
            g = grids[kk]
            for i in range(a, e):
                beta = phi * gain[i]
                if large:
                    sb = math.sin(beta)
                    cb = math.cos(beta) - one
                else:
                    b2 = beta * beta
                    sb = beta * (one - b2 * sixth)
                    cb = b2 * (b2 * c24 - half)
                d_x = cb * rho[0, i] + sb * tang[0, i]
                d_y = cb * rho[1, i] + sb * tang[1, i]
                d_z = cb * rho[2, i] + sb * tang[2, i]
                v = b0[i] + b1[i] * d_y
                if phi != 0:
                    ph = k2f * d_z
                    if abs(ph) <= one:
                        # a small phase (all but the needle's neighbours): Taylor series
                        # to degree 9/10, error below float32 rounding (1/11! at 1 rad)
                        x2 = ph * ph
                        sn = ph * (one + x2 * (s3 + x2 * (s5 + x2 * (s7 + x2 * s9))))
                        cs = one + x2 * (c2 + x2 * (c4 + x2 * (c6 + x2 * (c8 + x2 * c10))))
                    else:
                        sn = math.sin(ph)
                        cs = math.cos(ph)
                    v = v * np.complex64(complex(cs, -sn))
                r = fr[i] + d_z * inv_dz
                c = fc[i] + d_x * inv_dx
                sr = np.floor(r)
                sc = np.floor(c)
                r -= sr
                c -= sc
                j = cell[i] + int(sr) * wp + int(sc)
                vr = v * r
                v0 = v - vr
                g[j] += v0 - v0 * c
                g[j + 1] += v0 * c
                g[j + wp] += vr - vr * c
                g[j + wp + 1] += vr * c


@jit
def noisy_power(power, iq, elec, er, ec):
    """``max(|iq + noise|^2, 1e-30)`` of one frame, the noise a window of the scaled,
    tiled pool field ``elec`` at corner ``(er, ec)``."""
    h, w = iq.shape
    tiny = f32(1e-30)
    for r in range(h):
        for c in range(w):
            v = elec[er + r, ec + c] + iq[r, c]
            p = v.real * v.real
            p += v.imag * v.imag
            power[r, c] = max(p, tiny)


@jit
def grey_levels(out, log_power, grab, gr, gc, has_grab, ln_to_db, ref_db, dr_db, scale):
    """8-bit grey levels of one frame from ``ln(power)``: the log compression's
    scaling and clip, the grabber noise window, rounding and clip (as numpy does)."""
    h, w = log_power.shape
    zero = f32(0.0)
    top = f32(255.0)
    for r in range(h):
        for c in range(w):
            p = log_power[r, c] * ln_to_db
            p -= ref_db
            p += dr_db
            p *= scale
            p = min(max(p, zero), top)
            if has_grab:
                p += grab[gr + r, gc + c]
            p = np.rint(p)
            out[r, c] = np.uint8(min(max(p, zero), top))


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
