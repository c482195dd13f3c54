"""Compiled loops of the renderer and the sensor model (numba).

Whole-image numpy expressions make a pass over memory per step, each with its temporary; the
per-pixel work of the renderer (shading a hit, registering a depth pixel, the depth sensor) is
a short chain of scalar steps, which a compiled loop does in one pass. Kernels are compiled on
first use and cached on disk (``cache=True``): a fresh checkout compiles them once (~7 s),
later processes load them in ~0.6 s.

Depth registration and the depth sensor keep the float32 arithmetic of the numpy code they
replaced, bit for bit. Shading differs from it in the last bits: the textures' sines are a
polynomial (:func:`_sin`) that vectorises.

Imported lazily by :mod:`recon.synthetic.sensor` and :mod:`recon.synthetic.render` (importing numba costs ~0.3 s).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# error_model="numpy": a float division by zero gives inf/NaN as in numpy (not an exception).
_jit = njit(cache=True, nogil=True, error_model="numpy")
# Small helpers inlined where they are called (in numba's IR: LLVM may not inline a helper
# called many times, and a call keeps a loop from vectorising).
_inline = njit(cache=True, nogil=True, error_model="numpy", inline="always")

# -- depth registration (sensor.align_depth) ----------------------------------------------------
# Each cell keeps its nearest point: depth (float32) and offset in the cell (1/256 pixel, u in
# the high byte, v in the low one), compared as one key: depth first, then offset.


@_jit
def _empty_cells(w, h):
    n = (h + 3) * (w + 3)
    return np.full(n, np.inf, np.float32), np.full(n, 0xFFFF, np.int32)


@_jit
def _cells(u, v, w, h, W, cell, sub):
    """Cell and offset key of each projected point; cell -1 where it reaches no pixel (cells
    -1..w-1 and -1..h-1 are read)."""
    for i in range(u.size):
        fu = np.floor(u[i])
        fv = np.floor(v[i])
        sub[i] = (np.int32((u[i] - fu) * np.float32(256)) << 8) | np.int32((v[i] - fv) * np.float32(256))
        inside = (fu >= np.float32(-1)) & (fu < np.float32(w)) & (fv >= np.float32(-1)) & (fv < np.float32(h))
        fu = min(max(fu, np.float32(-2)), np.float32(w))
        fv = min(max(fv, np.float32(-2)), np.float32(h))
        c = (np.int32(fv) + 2) * np.int32(W) + np.int32(fu) + 2
        cell[i] = c if inside else -1


@_jit
def _scatter(zbuf, subbuf, cell, Z, sub):
    for i in range(cell.size):
        c = cell[i]
        if c >= 0 and (Z[i] < zbuf[c] or (Z[i] == zbuf[c] and sub[i] < subbuf[c])):
            zbuf[c] = Z[i]
            subbuf[c] = sub[i]


@_jit
def align_project_pinhole(counts, a, b, depth_unit, fx, skew, cx, fy, cy):
    """Depth ``Z`` (inf: invalid) and pixel coordinates ``u``, ``v`` (n,) float32 in a pinhole
    ``dst`` of source depth ``counts`` (n,) uint16; ``a`` (3, n), ``b`` (3,) float32 from
    ``sensor._aligned_rays``. With an identity ``K``: normalised coordinates."""
    n = counts.size
    Z = np.empty(n, np.float32)
    u = np.empty(n, np.float32)
    v = np.empty(n, np.float32)
    unit = np.float32(depth_unit)
    one = np.float32(1)
    inf = np.float32(np.inf)
    for i in range(n):  # branch-free: vectorised
        z = np.float32(counts[i]) * unit
        Zi = z * a[2, i] + b[2]
        Zi = Zi if (counts[i] != 0) & (Zi > np.float32(1e-6)) else inf
        inv = one / Zi
        x = (z * a[0, i] + b[0]) * inv
        y = (z * a[1, i] + b[1]) * inv
        Z[i] = Zi
        u[i] = fx * x + cx + skew * y
        v[i] = fy * y + cy
    return Z, u, v


@_jit
def align_splat(Z, u, v, w, h):
    """Z-buffer cells ``(h + 3) * (w + 3)`` (depth, offset) of points of depth ``Z`` (inf:
    invalid) projected at pixel coordinates ``u``, ``v`` of ``dst``; all (n,) float32."""
    W = w + 3
    zbuf, subbuf = _empty_cells(w, h)
    cell = np.empty(Z.size, np.int32)
    sub = np.empty(Z.size, np.int32)
    _cells(u, v, w, h, W, cell, sub)
    _scatter(zbuf, subbuf, cell, Z, sub)
    return zbuf, subbuf


@_jit
def align_resolve(zbuf, sub, w, h, grow, inv_unit):
    """Per ``dst`` pixel, of the points in its 2 x 2 cells: the nearest surface (within
    ``grow`` of the nearest depth) and on it the point closest to the pixel centre; returns
    ``(h, w)`` uint16 counts (0: nothing landed)."""
    W = w + 3
    out = np.empty((h, w), np.uint16)
    full = np.float32(256)
    half = np.float32(0.5)
    inf = np.float32(np.inf)
    for y in range(h):
        r1 = (y + 2) * W + 2  # this row's cells (oy = 0); the row above: oy = 1
        r0 = r1 - W
        row = out[y]
        for x in range(w):  # branch-free (selects): vectorised
            z00 = zbuf[r1 + x]
            z01 = zbuf[r1 + x - 1]
            z10 = zbuf[r0 + x]
            z11 = zbuf[r0 + x - 1]
            s00 = sub[r1 + x]
            s01 = sub[r1 + x - 1]
            s10 = sub[r0 + x]
            s11 = sub[r0 + x - 1]
            zmin = min(min(z00, z01), min(z10, z11)) * grow
            u0 = np.float32((s00 >> 8) & 255) + half
            v0 = np.float32(s00 & 255) + half
            d00 = u0 * u0 + v0 * v0
            u1 = np.float32((s01 >> 8) & 255) + half - full
            v1 = np.float32(s01 & 255) + half
            d01 = u1 * u1 + v1 * v1
            u2 = np.float32((s10 >> 8) & 255) + half
            v2 = np.float32(s10 & 255) + half - full
            d10 = u2 * u2 + v2 * v2
            u3 = np.float32((s11 >> 8) & 255) + half - full
            v3 = np.float32(s11 & 255) + half - full
            d11 = u3 * u3 + v3 * v3
            bz = inf
            bd = inf
            t = (z00 <= zmin) & (d00 < bd)
            bz = z00 if t else bz
            bd = d00 if t else bd
            t = (z01 <= zmin) & (d01 < bd)
            bz = z01 if t else bz
            bd = d01 if t else bd
            t = (z10 <= zmin) & (d10 < bd)
            bz = z10 if t else bz
            bd = d10 if t else bd
            t = (z11 <= zmin) & (d11 < bd)
            bz = z11 if t else bz
            c = np.float32(np.rint(bz * inv_unit))
            c = max(c, np.float32(1))
            row[x] = np.uint16(c) if c <= np.float32(65535) else np.uint16(0)
    return out


# -- depth sensor (sensor.depth_from_range) ------------------------------------------------------


@_jit
def valid_depth(z, invalid, min_depth, max_depth):
    """Exact depth where it can be measured, inf elsewhere; ``z`` (h, w) float32, ``invalid``
    (h, w) bool."""
    out = np.empty_like(z)
    inf = np.float32(np.inf)
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            x = z[i, j]
            ok = (x >= min_depth) & (x <= max_depth) & (not invalid[i, j]) & (x < inf)
            out[i, j] = x if ok else inf
    return out


@_jit
def depth_edges(zz, nb, keep):
    """Flat indices of the valid pixels whose nearest 4-neighbour ``nb`` lies closer than
    ``keep`` times their own depth (the far side of a depth edge)."""
    z, n = zz.reshape(-1), nb.reshape(-1)
    out = np.empty(z.size, np.int64)
    m = 0
    for i in range(z.size):
        if z[i] < np.inf and n[i] < z[i] * keep:
            out[m] = i
            m += 1
    return out[:m]


@_jit
def edge_ramp(zz, disp, d_max, d_min, r, keep, fb, u_cell, cw, cell, invalid, lone):
    """Mixed pixels at depth edges: a valid pixel (disparity ``disp``, 0 where invalid) whose
    (2 r + 1)^2 window holds a surface nearer than ``keep`` times its depth (window maximum
    ``d_max``) or farther than its depth over ``keep`` (window minimum ``d_min``) takes the
    mean disparity of the window's valid pixels, or none where its cell's ``u_cell`` (cells of
    ``cell`` px, ``cw`` per row) is below ``invalid``; then drops the valid pixels whose four
    neighbours all differ from them by more than ``lone`` (m); returns the new (h, w) depths
    (inf: invalid). The window sums run in a fixed order (no reassociation)."""
    h, w = zz.shape
    out = zz.copy()
    inf = np.float32(np.inf)
    zero = np.float32(0)
    for y in range(h):
        cy = (y // cell) * cw
        y0, y1 = max(y - r, 0), min(y + r + 1, h)
        for x in range(w):
            z = zz[y, x]
            d = disp[y, x]
            if z < inf and (d_max[y, x] * keep > d or d_min[y, x] < d * keep):
                if u_cell[cy + x // cell] < invalid:
                    out[y, x] = inf
                else:
                    total = zero
                    count = zero
                    for yy in range(y0, y1):
                        for xx in range(max(x - r, 0), min(x + r + 1, w)):
                            q = disp[yy, xx]
                            if q > zero:
                                total += q
                                count += np.float32(1)
                    out[y, x] = fb / (total / count)
    # A pixel unlike all four neighbours (a ramp's corner, a finger's tip, a surface seen at
    # grazing incidence) is dropped, as the D435's own filters drop isolated depths: the real
    # CCM depth has no flying pixels. Decided on the depths before this pass.
    dropped = np.zeros((h, w), np.bool_)
    lim = lone
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            z = out[y, x]
            if z < inf:
                if (abs(out[y - 1, x] - z) > lim and abs(out[y + 1, x] - z) > lim
                        and abs(out[y, x - 1] - z) > lim and abs(out[y, x + 1] - z) > lim):
                    dropped[y, x] = True
    for y in range(h):
        for x in range(w):
            if dropped[y, x]:
                out[y, x] = inf
    return out


@_jit
def depth_counts(zz, nb, edges, u_edge, a_edge, flying, edge_invalid, fb, subpixel, normal, uniform,
                 dropout, depth_unit, lowfreq, growth, fb_out):
    """Quantised noisy depth counts (uint16, 0: invalid) of valid depths ``zz`` (inf: invalid):
    flying pixels and dropouts at ``edges``, disparity noise (white, plus the smooth ``lowfreq``
    (n,) px unless it is empty), holes (a pixel with ``uniform`` below ``dropout`` and each of
    its 4-neighbours with probability ``growth``); see ``sensor.depth_from_range`` (the random
    numbers are its pool's). ``fb``: focal length times baseline; ``fb_out``: what the device
    takes it for when it turns disparity into depth (``fb`` times its depth scale)."""
    z = zz.reshape(-1).copy()
    near = nb.reshape(-1)
    inf = np.float32(np.inf)
    for k in range(edges.size):
        i = edges[k]
        if u_edge[k] < flying:
            z[i] = near[i] + a_edge[k] * (z[i] - near[i])
        elif u_edge[k] < flying + edge_invalid:
            z[i] = inf
    n = z.size
    out = np.empty(n, np.uint16)
    one, top = np.float32(1), np.float32(65535)
    smooth = lowfreq.size == n
    for i in range(n):
        d = fb / z[i] + subpixel * normal[i]
        if smooth:
            d += lowfreq[i]
        c = np.float32(np.rint(fb_out / d / depth_unit))
        ok = (z[i] < inf) & (d > 0)
        out[i] = np.uint16(min(max(c, one), top)) if ok else np.uint16(0)
    h, w = zz.shape
    for i in range(n):
        if uniform[i] < dropout:
            out[i] = 0
            if growth > 0:
                y, x = i // w, i % w
                # Further numbers of the same pool, away from this pixel's.
                if x > 0 and uniform[(i + 7919) % n] < growth:
                    out[i - 1] = 0
                if x < w - 1 and uniform[(i + 15737) % n] < growth:
                    out[i + 1] = 0
                if y > 0 and uniform[(i + 23719) % n] < growth:
                    out[i - w] = 0
                if y < h - 1 and uniform[(i + 31667) % n] < growth:
                    out[i + w] = 0
    return out.reshape(zz.shape)


@_jit
def drop_isolated(counts, lone):
    """Depth counts (h, w) uint16 without the valid pixels whose four neighbours all differ
    from them by more than ``lone`` counts (decided on the input)."""
    h, w = counts.shape
    out = counts.copy()
    lim = np.float32(lone)
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            c = counts[y, x]
            if c == 0:
                continue
            z = np.float32(c)
            if (abs(np.float32(counts[y - 1, x]) - z) > lim and abs(np.float32(counts[y + 1, x]) - z) > lim
                    and abs(np.float32(counts[y, x - 1]) - z) > lim and abs(np.float32(counts[y, x + 1]) - z) > lim):
                out[y, x] = 0
    return out


# -- shading (render._Imager) ---------------------------------------------------------------------
# Texture codes of render._SurfaceTable.
PLAIN, GRAIN, STRIPES, BLOBS = 0, 1, 2, 3
_TWO_PI = np.float32(2 * np.pi)


@_jit
def _dot_at(img, x0, y0, inv_res, x, y):
    """The projector's dot pattern ``img`` towards normalised direction (x, y); 0 outside."""
    fx = (x - x0) * inv_res + np.float32(0.5)
    fy = (y - y0) * inv_res + np.float32(0.5)
    h, w = img.shape
    if fx >= 0 and fx < w and fy >= 0 and fy < h:
        return img[np.int32(fy), np.int32(fx)]
    return np.float32(0)


@_jit
def projector_dots(img, x0, y0, inv_res, x, y):
    """:func:`_dot_at` of (n,) float32 ``x``, ``y``."""
    out = np.empty(x.size, np.float32)
    for i in range(x.size):
        out[i] = _dot_at(img, x0, y0, inv_res, x[i], y[i])
    return out


@_inline
def _sin(x):
    """sin of float32 ``x`` (|x| < 2e4), to float32 precision (1.6e-7): a polynomial after
    reduction by pi, branch-free so that loops of it vectorise (libm's sinf is scalar and 7x
    slower than numpy's)."""
    k = np.rint(x * np.float32(1 / np.pi))
    r = x - k * np.float32(3.140625)  # pi in three parts; the first two have 8 and 11 bits: exact products
    r -= k * np.float32(9.67502593994140625e-4)
    r -= k * np.float32(1.509957990978376432e-7)
    r2 = r * r
    p = np.float32(-2.5052108385441720e-8) * r2 + np.float32(2.7557319223985893e-6)
    p = p * r2 - np.float32(1.9841269841269841e-4)
    p = p * r2 + np.float32(8.3333333333333333e-3)
    p = p * r2 - np.float32(1.6666666666666667e-1)
    y = r + r * r2 * p
    return y * np.float32(1 - 2 * (np.int32(k) & 1))  # odd k: -sin (no branch: vectorises)


@_inline
def _hash01(a, b, c):
    """Deterministic pseudo-random value in [0, 1) of an integer cell."""
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return np.float32((h ^ (h >> 16)) & 0xFFFF) / np.float32(65536)


@_jit
def _patterns(code, s, q0, q1, q2, w):
    """Weights ``w`` (m,) of the second texture colour at texture points ``(q0, q1, q2)`` (m,)
    of one texture ``code`` and sizes ``s`` (m,), m.

    Loops of at most three independent sines: LLVM vectorises those (not a deeper nest).
    """
    if code == GRAIN:
        # Cells centred on the multiples of s: a plane at a round coordinate (a floor at z =
        # -0.76 m, s = 1 cm) lies mid-cell, not on a boundary where the last bit of a hit
        # point decides the cell.
        half = np.float32(0.5)
        for j in range(w.size):
            w[j] = _hash01(np.int64(np.floor(q0[j] / s[j] + half)), np.int64(np.floor(q1[j] / s[j] + half)),
                           np.int64(np.floor(q2[j] / s[j] + half)))
    elif code == STRIPES:  # a checked weave
        for j in range(w.size):
            a = np.float32(0.6) if _sin(_TWO_PI * q0[j] / s[j]) > np.float32(0.55) else np.float32(0)
            b = np.float32(0.6) if _sin(_TWO_PI * (q2[j] + q1[j]) / s[j]) > np.float32(0.55) else np.float32(0)
            w[j] = min(a + b, np.float32(1))
    else:  # blobs: a few incommensurate sinusoids thresholded into patches
        t1 = np.empty(w.size, np.float32)
        t2 = np.empty(w.size, np.float32)
        t3 = np.empty(w.size, np.float32)
        for j in range(w.size):
            t1[j] = _sin(_TWO_PI * q1[j] / (np.float32(1.9) * s[j]))
            t2[j] = _sin(_TWO_PI * q2[j] / (np.float32(1.7) * s[j]))
            t3[j] = _sin(_TWO_PI * q0[j] / (np.float32(2.3) * s[j]))
        for j in range(w.size):
            f = (_sin(_TWO_PI * q0[j] / s[j] + np.float32(1.7) * t1[j])
                 + _sin(_TWO_PI * q1[j] / (np.float32(1.3) * s[j]) + np.float32(1.3) * t2[j])
                 + _sin(_TWO_PI * q2[j] / (np.float32(0.9) * s[j]) + np.float32(1.1) * t3[j]))
            w[j] = min(max((f - np.float32(0.3)) * np.float32(2), np.float32(0)), np.float32(1))


@_jit
def _texture_weights(origin, dirs, idx, t, obj, tex, tex_scale, n_colors, to_object, textured_frame):
    """Per hit, the weights of the first and second texture colours (0 on plain surfaces).
    The textured hits are sorted by texture so that each texture is one vectorised loop."""
    m = idx.size
    w1 = np.zeros(m, np.float32)
    w2 = np.zeros(m, np.float32)
    count = np.zeros(4, np.int64)
    for k in range(m):
        if obj[k] >= 0:
            count[tex[obj[k]]] += 1
    start = np.zeros(4, np.int64)  # of each texture's run (plain hits have none)
    for c in range(2, 4):
        start[c] = start[c - 1] + count[c - 1]
    n = start[3] + count[3]
    fill = start.copy()
    q = np.empty((3, n), np.float32)  # columns: contiguous loops
    scale = np.empty(n, np.float32)
    hit = np.empty(n, np.int64)
    for k in range(m):
        i = obj[k]
        if i < 0 or tex[i] == PLAIN:
            continue
        j = fill[tex[i]]
        fill[tex[i]] += 1
        r = idx[k]
        p0 = origin[0] + dirs[r, 0] * t[k]
        p1 = origin[1] + dirs[r, 1] * t[k]
        p2 = origin[2] + dirs[r, 2] * t[k]
        if textured_frame[i]:  # textures live in the object's frame
            T = to_object[i]
            q[0, j] = T[0, 0] * p0 + T[0, 1] * p1 + T[0, 2] * p2 + T[0, 3]
            q[1, j] = T[1, 0] * p0 + T[1, 1] * p1 + T[1, 2] * p2 + T[1, 3]
            q[2, j] = T[2, 0] * p0 + T[2, 1] * p1 + T[2, 2] * p2 + T[2, 3]
        else:
            q[0, j], q[1, j], q[2, j] = p0, p1, p2
        scale[j] = tex_scale[i]
        hit[j] = k
    w = np.empty(n, np.float32)
    for c in range(1, 4):
        a, b = start[c], start[c] + count[c]
        if b > a:
            _patterns(c, scale[a:b], q[0, a:b], q[1, a:b], q[2, a:b], w[a:b])
    for j in range(n):
        w1[hit[j]] = w[j]
    # The second patch colour, on a second, finer pattern.
    second = False
    for j in range(n):
        if n_colors[obj[hit[j]]] > 1:
            second = True
            break
    if second:
        q *= np.float32(1.7)
        q += np.float32(0.13)
        for c in range(1, 4):
            a, b = start[c], start[c] + count[c]
            if b > a:
                _patterns(c, scale[a:b], q[0, a:b], q[1, a:b], q[2, a:b], w[a:b])
        for j in range(n):
            if n_colors[obj[hit[j]]] > 1:
                w2[hit[j]] = np.float32(0.7) * w[j]
    return w1, w2


@_jit
def shade_hits(out, rgb, origin, dirs, idx, t, obj, prim, uv, normal,
               smooth, corner_normals, face_offset, tex, tex_scale, color, ir_albedo, tex_colors, n_colors,
               to_object, textured_frame, lum,
               light, ambient, w2p, projector_centre, projector_power, ir_ambient, dots, x0, y0, inv_res):
    """Radiance of opaque hits: ``out`` (m, 3) linear rgb (``rgb``) or (m, 1) IR in [0, ~1];
    0 where ``obj`` < 0.

    Rays ``idx`` (m,) of ``dirs`` (n, 3) from ``origin`` met object ``obj`` (m,) at distance
    ``t``, on triangle ``prim`` at barycentric ``uv`` (m, 2), face normal ``normal`` (m, 3).
    Per object (see ``render._SurfaceTable``): ``smooth`` normals from ``corner_normals``
    (faces, 9) starting at ``face_offset``; texture code, size, base ``color`` (3,) and
    ``ir_albedo``, second colours ``tex_colors`` (2, 3) of which ``n_colors``, world-to-object
    ``to_object`` (3, 4) where ``textured_frame``. ``lum``: rgb luminance weights. Light:
    ``light`` direction, ``ambient``; IR: the projector's world-to-projector ``w2p`` (3, 4),
    centre, power, the ambient IR, and its dot pattern (``dots``, ``x0``, ``y0``, ``inv_res``).
    """
    zero = np.float32(0)
    one = np.float32(1)
    w1s, w2s = _texture_weights(origin, dirs, idx, t, obj, tex, tex_scale, n_colors, to_object, textured_frame)
    for k in range(idx.size):
        i = obj[k]
        if i < 0:
            for c in range(out.shape[1]):
                out[k, c] = zero
            continue
        r = idx[k]
        d0, d1, d2 = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        tk = t[k]
        p0 = origin[0] + d0 * tk
        p1 = origin[1] + d1 * tk
        p2 = origin[2] + d2 * tk
        if smooth[i]:
            g = face_offset[i] + prim[k]
            u, v = uv[k, 0], uv[k, 1]
            n0 = corner_normals[g, 0] + (corner_normals[g, 3] - corner_normals[g, 0]) * u
            n1 = corner_normals[g, 1] + (corner_normals[g, 4] - corner_normals[g, 1]) * u
            n2 = corner_normals[g, 2] + (corner_normals[g, 5] - corner_normals[g, 2]) * u
            n0 += (corner_normals[g, 6] - corner_normals[g, 0]) * v
            n1 += (corner_normals[g, 7] - corner_normals[g, 1]) * v
            n2 += (corner_normals[g, 8] - corner_normals[g, 2]) * v
            s = one / max(np.sqrt(n0 * n0 + n1 * n1 + n2 * n2), np.float32(1e-12))
            n0 *= s
            n1 *= s
            n2 *= s
        else:
            n0, n1, n2 = normal[k, 0], normal[k, 1], normal[k, 2]
        if n0 * d0 + n1 * d1 + n2 * d2 > 0:  # face the viewer
            n0, n1, n2 = -n0, -n1, -n2
        lam = max(n0 * light[0] + n1 * light[1] + n2 * light[2], zero)
        code = tex[i]
        w, w2 = w1s[k], w2s[k]
        if rgb:
            shade = ambient + (one - ambient) * lam
            for c in range(3):
                alb = color[i, c]
                if code != PLAIN:
                    alb = alb + (tex_colors[i, 0, c] - alb) * w
                    if n_colors[i] > 1:
                        alb += (tex_colors[i, 1, c] - alb) * w2
                out[k, c] = alb * shade
            continue
        alb = ir_albedo[i]
        if code != PLAIN:
            # Prints and weaves show in IR with the contrast of their visible luminance, halved
            # (dyes differ less at 850 nm).
            lb = color[i, 0] * lum[0] + color[i, 1] * lum[1] + color[i, 2] * lum[2]
            l0 = tex_colors[i, 0, 0] * lum[0] + tex_colors[i, 0, 1] * lum[1] + tex_colors[i, 0, 2] * lum[2]
            ll = lb + (l0 - lb) * w
            if n_colors[i] > 1:
                l1 = tex_colors[i, 1, 0] * lum[0] + tex_colors[i, 1, 1] * lum[1] + tex_colors[i, 1, 2] * lum[2]
                ll += (l1 - ll) * w2
            alb = alb * (np.float32(0.5) + np.float32(0.5) / max(lb, np.float32(1e-3)) * ll)
        # The projector's irradiance: its dot pattern, incidence and inverse-square fall-off.
        pp0 = w2p[0, 0] * p0 + w2p[0, 1] * p1 + w2p[0, 2] * p2 + w2p[0, 3]
        pp1 = w2p[1, 0] * p0 + w2p[1, 1] * p1 + w2p[1, 2] * p2 + w2p[1, 3]
        pp2 = w2p[2, 0] * p0 + w2p[2, 1] * p1 + w2p[2, 2] * p2 + w2p[2, 3]
        irr = zero
        if pp2 > 0:
            r2 = pp0 * pp0 + pp1 * pp1 + pp2 * pp2
            # The projector's rotation keeps dot products: n_p . p_p = n . (c - p).
            cos_p = (n0 * (projector_centre[0] - p0) + n1 * (projector_centre[1] - p1)
                     + n2 * (projector_centre[2] - p2)) / np.sqrt(r2)
            dot = _dot_at(dots, x0, y0, inv_res, pp0 / pp2, pp1 / pp2)
            irr = projector_power * dot * max(cos_p, zero) / max(r2, np.float32(1e-4))
        out[k, 0] = alb * (ir_ambient * (np.float32(0.55) + np.float32(0.45) * lam) + irr)


@_jit
def add_noise_u8(img, noise):
    """8-bit image of an int16 image (n,) plus int16 noise (n,), clipped to 0..255."""
    out = np.empty(img.size, np.uint8)
    for i in range(img.size):
        out[i] = np.uint8(min(max(np.int32(img[i]) + np.int32(noise[i]), 0), 255))
    return out


@_jit
def finish_u8(img, noise, gain, field):
    """8-bit image (n,) of an int16 image times ``gain`` (n,) float32 (vignetting; none if
    empty), plus white int16 ``noise`` and float32 ``field`` (n,) (coarse noise; none if
    empty), rounded and clipped to 0..255."""
    n = img.size
    out = np.empty(n, np.uint8)
    zero, top = np.float32(0), np.float32(255)
    has_gain = gain.size == n
    has_field = field.size == n
    for i in range(n):
        v = np.float32(img[i])
        if has_gain:
            v *= gain[i]
        v += np.float32(noise[i])
        if has_field:
            v += field[i]
        out[i] = np.uint8(min(max(np.rint(v), zero), top))
    return out


@_jit
def disparity_of(zz, fb):
    """Disparity ``fb / z`` (0 where invalid) and the same with 1e9 where invalid, (h, w)
    float32 each."""
    disp = np.empty_like(zz)
    far = np.empty_like(zz)
    inf = np.float32(np.inf)
    for i in range(zz.shape[0]):
        for j in range(zz.shape[1]):
            z = zz[i, j]
            good = z < inf
            d = fb / z
            disp[i, j] = d if good else np.float32(0)
            far[i, j] = d if good else np.float32(1e9)
    return disp, far


# -- ray casting (render._Geometry) ---------------------------------------------------------------


@_jit
def rays_of(origin, dirs, idx):
    """Open3D's rays ``(m, 6)`` float32: ``origin`` (3,) and the directions ``dirs[idx]``."""
    out = np.empty((idx.size, 6), np.float32)
    for k in range(idx.size):
        r = idx[k]
        out[k, 0], out[k, 1], out[k, 2] = origin[0], origin[1], origin[2]
        out[k, 3], out[k, 4], out[k, 5] = dirs[r, 0], dirs[r, 1], dirs[r, 2]
    return out


@_jit
def objects_of(geometry_ids, lut):
    """Object index of each hit's Open3D geometry id through ``lut``; misses (ids beyond the
    table, Open3D's INVALID_ID) get the table's last entry (-1)."""
    out = np.empty(geometry_ids.size, np.intp)
    last = lut.size - 1
    for k in range(geometry_ids.size):
        out[k] = lut[min(np.int64(geometry_ids[k]), last)]
    return out


@_jit
def hit_boxes(origin, dirs, idx, lo, hi, box_object, t, obj, prim, uv, normal):
    """Bring axis-aligned boxes into cast results: where ray ``dirs[idx[k]]`` from ``origin``
    meets box ``b`` (corners ``lo[b]``, ``hi[b]``, (k, 3) float64) nearer than ``t[k]``, hit
    ``k`` becomes that box's face: object ``box_object[b]``, its outward normal, primitive and
    barycentric coordinates 0. A ray from inside a box meets its far side (as a triangle mesh's
    back face would be met).

    Slab test in float32, box after box over all rays (branch-free: vectorised).
    """
    m = idx.size
    inv = np.empty((3, m), np.float32)
    tiny = np.float32(1e-30)  # a ray parallel to an axis: a huge inverse (no 0 * inf)
    for k in range(m):
        for a in range(3):
            d = dirs[idx[k], a]
            inv[a, k] = np.float32(1) / (d if d != 0 else tiny)
    best = t.copy()
    which = np.full(m, -1, np.int32)
    zero = np.float32(0)
    for b in range(lo.shape[0]):
        l0, l1, l2 = np.float32(lo[b, 0] - origin[0]), np.float32(lo[b, 1] - origin[1]), np.float32(lo[b, 2] - origin[2])
        h0, h1, h2 = np.float32(hi[b, 0] - origin[0]), np.float32(hi[b, 1] - origin[1]), np.float32(hi[b, 2] - origin[2])
        for k in range(m):
            t1, t2 = l0 * inv[0, k], h0 * inv[0, k]
            t3, t4 = l1 * inv[1, k], h1 * inv[1, k]
            t5, t6 = l2 * inv[2, k], h2 * inv[2, k]
            tn = max(max(min(t1, t2), min(t3, t4)), min(t5, t6))
            tf = min(min(max(t1, t2), max(t3, t4)), max(t5, t6))
            th = tn if tn > zero else tf
            ok = (tf >= max(tn, zero)) & (th < best[k])
            best[k] = th if ok else best[k]
            which[k] = b if ok else which[k]
    for k in range(m):
        b = which[k]
        if b < 0:
            continue
        # The face hit: the last slab entered (from outside) or the first left (from inside).
        tn, an, tf, af = -np.inf, 0, np.inf, 0
        for a in range(3):
            t1 = np.float32(lo[b, a] - origin[a]) * inv[a, k]
            t2 = np.float32(hi[b, a] - origin[a]) * inv[a, k]
            if min(t1, t2) > tn:
                tn, an = min(t1, t2), a
            if max(t1, t2) < tf:
                tf, af = max(t1, t2), a
        up = inv[an if tn > 0 else af, k] > 0
        t[k] = best[k]
        obj[k] = box_object[b]
        prim[k] = 0
        uv[k, 0] = 0
        uv[k, 1] = 0
        normal[k, 0] = 0
        normal[k, 1] = 0
        normal[k, 2] = 0
        if tn > 0:  # entered: the face against the ray
            normal[k, an] = -1 if up else 1
        else:
            normal[k, af] = 1 if up else -1
