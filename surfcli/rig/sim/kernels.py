"""Fused per-pixel loops of the sensor model, compiled with numba when it is installed.

Each function here does in one pass over the image what a chain of whole-image numpy
operations does in ``surfcli/rig/sim/sensors.py`` and ``raycast.py``, with the same float32
operations in the same order, so the frames are **bit-identical** to the numpy steps
(``tests/test_sensors.py`` compares them). Random numbers are still drawn by the caller from
the same ``numpy.random.Generator`` calls, so the random stream is unchanged too.

Why: an 848x480 image is 407k pixels; each numpy pass over it costs 0.2-0.4 ms on this kind
of machine, and the physics needs about 150 of them (~45 ms on one core, beside the first-hit
cast: Embree's ~35 ms, or ~9 ms by projection, ``raster.py``), where the frame budget is
50 ms for the whole frame. One loop per step keeps the data in cache and costs a few
milliseconds.

Without numba (``HAVE_NUMBA`` False) the sensor model uses its numpy steps: same frames,
slower. Transcendental functions stay in numpy (its SIMD ``power`` rounds differently from
libm's), which is why the colour shading factor is passed in.
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import HAVE_NUMBA, njit  # noqa: F401  (re-exported)


_JIT = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_JIT)
def _fmin(a, b):
    # np.minimum: nan propagates.
    if a != a:
        return a
    if b != b:
        return b
    return a if a <= b else b


@njit(**_JIT)
def _fmax(a, b):
    if a != a:
        return a
    if b != b:
        return b
    return a if a >= b else b


@njit(**_JIT)
def incidence(nrm, rays, dn):
    """``ndotd = einsum('ij,ij->i', nrm, rays[:, 3:])`` and
    ``cos = minimum(abs(ndotd) / dn, 1)``, both (n,) float32."""
    n = nrm.shape[0]
    ndotd = np.empty(n, np.float32)
    cos = np.empty(n, np.float32)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for i in range(n):
        s = zero + nrm[i, 0] * rays[i, 3]  # einsum accumulates from 0, in this order
        s = s + nrm[i, 1] * rays[i, 4]
        s = s + nrm[i, 2] * rays[i, 5]
        s = s + zero
        ndotd[i] = s
        c = abs(s) / dn[i]
        cos[i] = _fmin(c, one)
    return ndotd, cos


@njit(**_JIT)
def rays_outer(M, origin, h, w):
    """(h * w, 6) float32 rays as Open3D's ``create_rays_pinhole`` builds them: origin, and
    direction ``M @ [u + 0.5, v + 0.5, 1]`` with float32 ``M`` evaluated as
    ``M[:, 0] * (u + 0.5) + (M[:, 1] * (v + 0.5) + M[:, 2])`` (checked bit for bit)."""
    out = np.empty((h * w, 6), np.float32)
    half = np.float32(0.5)
    o0, o1, o2 = origin[0], origin[1], origin[2]
    for v in range(h):
        fv = np.float32(v) + half
        b0 = M[0, 1] * fv + M[0, 2]
        b1 = M[1, 1] * fv + M[1, 2]
        b2 = M[2, 1] * fv + M[2, 2]
        base = v * w
        for u in range(w):
            fu = np.float32(u) + half
            r = out[base + u]
            r[0] = o0
            r[1] = o1
            r[2] = o2
            r[3] = M[0, 0] * fu + b0
            r[4] = M[1, 0] * fu + b1
            r[5] = M[2, 0] * fu + b2
    return out


@njit(**_JIT)
def emitter_image(z, hit, valid, xn, yn, h, w, B, ca, sa, tx, ty, two_over_f, margin, big,
                  cont_rel):
    """The emitter field-of-view test and the image-space shadow candidates of
    ``TriangulationSensor._seen_by_emitter`` / ``_shadow_bound`` (``shadow_mode="image"``).

    Returns ``ok`` (n,) bool (in the emitter's field of view) and ``cand`` (n,) bool (valid,
    in view, and possibly hidden: to be confirmed by a ray cast)."""
    n = h * w
    ok = np.empty(n, np.bool_)
    cand = np.zeros(n, np.bool_)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    key = np.empty(w, np.float32)
    kk = np.empty(w, np.float32)
    cont = np.empty(w, np.bool_)
    sl = np.empty(w, np.float32)
    ext = np.empty(w, np.float32)
    lo = np.empty(w, np.float32)
    right = np.empty(w, np.float32)
    for r in range(h):
        base = r * w
        for j in range(w):
            i = base + j
            invz = one / z[i] if hit[i] else zero
            k = xn[i] - B * invz
            key[j] = k
            ze = ca - k * sa
            ok[i] = ((ze > zero) and (abs(k * ca + sa) <= tx * ze)
                     and (abs(yn[i]) <= ty * ze))
            # where(hit, key, inf), then minimum(., big)
            kk[j] = _fmin(k if hit[i] else np.float32(np.inf), big)
        # Continuous pairs and slopes (see _shadow_bound).
        for j in range(w - 1):
            z0 = z[base + j]
            z1 = z[base + j + 1]
            c = abs(z1 - z0) <= cont_rel * z0
            cont[j] = c
            sl[j] = abs(kk[j + 1] - kk[j]) if c else zero
        for j in range(w):
            s = sl[j] if j < w - 1 else zero
            if j >= 1:
                s = _fmax(s, sl[j - 1])
            if s == 0:
                s = two_over_f
            ext[j] = kk[j] - s
        for j in range(w - 1):
            if cont[j]:
                lo[j] = _fmin(kk[j], kk[j + 1])
            else:
                lo[j] = _fmin(ext[j], ext[j + 1])
        # right[u] = min over intervals j >= u + 1 (reverse running minimum).
        right[w - 1] = big
        if w >= 2:
            right[w - 2] = big
        if w >= 3:
            m = lo[w - 2]
            right[w - 3] = m
            for u in range(w - 4, -1, -1):
                m = _fmin(m, lo[u + 1])
                right[u] = m
        for u in range(w - 1):
            right[u] = _fmin(right[u], big if cont[u] else ext[u + 1])
        for u in range(w):
            i = base + u
            cand[i] = valid[i] and ok[i] and (key[u] >= right[u] - margin)
    return ok, cand


@njit(**_JIT)
def _reflect(q, n):
    # scipy.ndimage's "reflect" boundary: d c b a | a b c d | d c b a
    if q < 0:
        return -q - 1
    if q >= n:
        return 2 * n - q - 1
    return q


@njit(**_JIT)
def _correlate_rows(table, idx16, h, w, wt, r):
    """``correlate1d(table[idx16].reshape(h, w), wt, axis=1, mode="reflect")`` for a
    symmetric kernel: double accumulation in the order of scipy's NI_Correlate1D (centre
    tap, then the outer pairs inwards), rounded to float32."""
    out = np.empty((h, w), np.float32)
    line = np.empty(w + 2 * r, np.float64)
    for i in range(h):
        base = i * w
        for j in range(w + 2 * r):
            line[j] = table[idx16[base + _reflect(j - r, w)]]
        for j in range(w):
            c = j + r
            acc = line[c] * wt[r]
            for jj in range(-r, 0):
                acc += (line[c + jj] + line[c - jj]) * wt[r + jj]
            out[i, j] = np.float32(acc)
    return out


@njit(**_JIT)
def _correlate_col_row(src, i, h, w, wt, r, acc):
    """Row ``i`` of ``correlate1d(src, wt, axis=0, mode="reflect")`` into ``acc`` (w,)
    float64, row by row so that memory is read contiguously."""
    c = src[i]
    for j in range(w):
        acc[j] = np.float64(c[j]) * wt[r]
    for jj in range(-r, 0):
        a = src[_reflect(i + jj, h)]
        b = src[_reflect(i - jj, h)]
        wj = wt[r + jj]
        for j in range(w):
            acc[j] += (np.float64(a[j]) + np.float64(b[j])) * wj


@njit(**_JIT)
def noisy_depth(z, idx16, table, wt, inv_sumsq, h, w, sigma, scale, mesh_index, fB, step,
                inv_step, calib):
    """``TriangulationSensor._noisy_depth`` with ``correlated_noise``: unit noise from the
    16-bit inverse-CDF table, blurred by the symmetric kernel ``wt`` (float64 weights, length
    ``2r + 1``; empty: white noise) with scipy's reflect boundary, rescaled, scaled to the
    disparity sigma (per mesh when ``scale`` is not empty), added to the disparity,
    quantised, inverted to depth, plus the calibration error (when not empty). Returns
    (n,) float32, 0 where ``z`` is 0. ``sigma`` <= 0: no noise (``idx16`` unused)."""
    n = h * w
    out = np.empty(n, np.float32)
    one = np.float32(1.0)
    tiny = np.float32(1e-6)
    zero = np.float32(0.0)
    have_noise = sigma > 0
    blur = have_noise and wt.size > 0
    r = wt.size // 2
    rows = _correlate_rows(table, idx16, h, w, wt, r) if blur else np.empty((1, 1), np.float32)
    acc = np.empty(w, np.float64)
    nrow = np.empty(w, np.float32)
    use_scale = scale.size > 0
    use_calib = calib.size > 0
    for i in range(h):
        base = i * w
        if blur:
            _correlate_col_row(rows, i, h, w, wt, r, acc)
            for j in range(w):
                nrow[j] = np.float32(acc[j]) * inv_sumsq
        elif have_noise:
            for j in range(w):
                nrow[j] = table[idx16[base + j]]
        for j in range(w):
            k = base + j
            zi = z[k]
            zs = zi if zi > zero else one
            d = fB / zs
            if have_noise:
                if use_scale:
                    d = d + nrow[j] * (sigma * scale[mesh_index[k]])
                else:
                    d = d + nrow[j] * sigma
            if step > 0:
                d = np.float32(np.rint(d * inv_step)) * step
            o = fB / _fmax(d, tiny)
            if use_calib:
                o = o + calib[k]
            out[k] = o if zi > zero else zero
    return out


@njit(**_JIT)
def _clip_u8(x):
    # x + 0.5, clipped to [0, 255], truncated: np.clip then astype(uint8).
    x = x + np.float32(0.5)
    if x < np.float32(0.0):
        x = np.float32(0.0)
    elif x > np.float32(255.0):
        x = np.float32(255.0)
    return np.uint8(np.int32(x))


@njit(**_JIT)
def shade_color(shade, mesh_index, triangle, uv, uniform, face_colors, tri_offset, noise_b,
                table8, sr2, ss2, with_noise, h, w, dx, dy):
    """``TriangulationSensor._color`` for whole-pixel registration offsets, with the colour
    of ``SceneRaycaster._color_planar``: (h, w, 3) uint8.

    ``uniform`` (n_meshes + 1, 3) float32 per-mesh colours, or empty to interpolate the
    vertex colours in ``face_colors`` (m, 9) with Open3D's barycentrics ``uv``. ``noise_b``
    holds the ``3 n`` bytes of ``standard_normal(rng, (3, n), bits=8)``, channel-major.
    """
    n = h * w
    # Colour of every source pixel first (contiguous loops), then the registration shift.
    src = np.empty((h, w, 3), np.uint8)
    flat = src.reshape(n, 3)
    c255 = np.float32(255.0)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    use_uniform = uniform.shape[0] > 0
    m_last = face_colors.shape[0] - 1
    nm = uniform.shape[0]
    for i in range(n):
        mi = mesh_index[i]
        if use_uniform:
            row = mi if mi >= 0 else nm + mi  # -1: the miss row
            c0 = uniform[row, 0]
            c1 = uniform[row, 1]
            c2 = uniform[row, 2]
        else:
            g = tri_offset[mi if mi >= 0 else tri_offset.shape[0] + mi] + triangle[i]
            if g < 0:
                g = 0
            elif g > m_last:
                g = m_last
            w1 = uv[i, 0]
            w2 = uv[i, 1]
            w0 = (one - w1) - w2
            f = face_colors[g]
            hitf = one if mi >= 0 else zero
            c0 = ((f[0] * w0 + f[3] * w1) + f[6] * w2) * hitf
            c1 = ((f[1] * w0 + f[4] * w1) + f[7] * w2) * hitf
            c2 = ((f[2] * w0 + f[5] * w1) + f[8] * w2) * hitf
        s = shade[i]
        s255 = c255 * s
        x0 = c0 * s255
        x1 = c1 * s255
        x2 = c2 * s255
        if with_noise:
            sig = c255 * np.float32(np.sqrt(sr2 + ss2 * s))
            x0 = x0 + table8[noise_b[i]] * sig
            x1 = x1 + table8[noise_b[n + i]] * sig
            x2 = x2 + table8[noise_b[2 * n + i]] * sig
        fi = flat[i]
        fi[0] = _clip_u8(x0)
        fi[1] = _clip_u8(x1)
        fi[2] = _clip_u8(x2)
    if dx == 0 and dy == 0:
        return src
    out = np.empty((h, w, 3), np.uint8)
    for v in range(h):
        sv = min(max(v + dy, 0), h - 1)
        for u in range(w):
            su = min(max(u + dx, 0), w - 1)
            for c in range(3):
                out[v, u, c] = src[sv, su, c]
    return out


@njit(**_JIT)
def depth_hits(t, mesh_index, zmin, zmax):
    """``hit = mesh_index >= 0``, ``z = where(hit, t, 0)`` and
    ``valid = hit & (z >= zmin) & (z <= zmax)`` (float32 bounds, as numpy compares a
    float32 array with a Python float)."""
    n = t.shape[0]
    z = np.empty(n, np.float32)
    hit = np.empty(n, np.bool_)
    valid = np.empty(n, np.bool_)
    zero = np.float32(0.0)
    for i in range(n):
        h = mesh_index[i] >= 0
        zi = t[i] if h else zero
        z[i] = zi
        hit[i] = h
        valid[i] = h and zi >= zmin and zi <= zmax
    return z, hit, valid


@njit(**_JIT)
def survives_dropout(u, cos, mesh_index, c1, span, k_off, use_off, k_on, use_on, cos_mirror):
    """``TriangulationSensor._survives_dropout`` given its uniform draws ``u``: the keep
    probability (grazing ramp, times the per-mesh albedo/specular factor ``k_off``, and
    ``k_on / max(k_off, 1e-6)`` within the mirror cone) compared with ``u``."""
    n = u.shape[0]
    out = np.empty(n, np.bool_)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    tiny = np.float32(1e-6)
    nm = k_off.shape[0]
    for i in range(n):
        c = cos[i]
        keep = (c - c1) / span
        # np.clip(x, 0, 1): minimum(maximum(x, 0), 1)
        keep = _fmin(_fmax(keep, zero), one)
        mi = mesh_index[i]
        row = mi if mi >= 0 else nm + mi
        if use_off:
            keep = keep * k_off[row]
        if use_on and c >= cos_mirror:
            keep = keep * (k_on[row] / _fmax(k_off[row], tiny))
        out[i] = u[i] < keep
    return out


@njit(**_JIT)
def depth_edges(z, hit, h, w, rel):
    """``TriangulationSensor._flying_pixels``' edge mask: pixels with a 4-neighbour, both
    with a surface, whose ideal depth differs by more than ``rel`` times the smaller."""
    edge = np.zeros(h * w, np.bool_)
    for r in range(h):
        base = r * w
        for c in range(w):
            i = base + c
            if not hit[i]:
                continue
            zi = z[i]
            if c + 1 < w and hit[i + 1]:
                zj = z[i + 1]
                if abs(zj - zi) > rel * _fmin(zj, zi):
                    edge[i] = True
                    edge[i + 1] = True
            if r + 1 < h and hit[i + w]:
                zj = z[i + w]
                if abs(zj - zi) > rel * _fmin(zj, zi):
                    edge[i] = True
                    edge[i + w] = True
    return edge


@njit(**_JIT)
def finish_depth(depth, valid, ok, kept, h, w):
    """``where(valid & ok & kept & (depth > 0), depth, 0).reshape(h, w)``."""
    out = np.empty((h, w), np.float32)
    flat = out.reshape(h * w)
    zero = np.float32(0.0)
    for i in range(h * w):
        d = depth[i]
        flat[i] = d if (valid[i] and ok[i] and kept[i] and d > zero) else zero
    return out
