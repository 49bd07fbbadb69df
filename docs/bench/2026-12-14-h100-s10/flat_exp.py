"""Session 10 experiment: in-graph cost per kernel per level of the MG-PCG solve (package kernels)
against flat-index variants (one base index, neighbours at constant offsets, 1D launch)."""
import json, sys, time
import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_ERROR
wp.init()
sys.path.insert(0, "benchmarks")
from bench_pressure import seed_grid, bed_density
from warp_tumbler.pressure_solver import PressureOptions, PressureSolver
from warp_tumbler.kernels import multigrid as mgk, pressure as pk

F1 = wp.array(dtype=wp.float32)


@wp.func
def flat_gs(n: wp.vec3i, bx: F1, by: F1, bz: F1, b: F1, x: F1, i: int, j: int, k: int) -> float:
    nyz = n[1] * n[2]
    last = n[0] * nyz - 1
    c = i * nyz + j * n[2] + k
    fy = c + i * n[2]
    fz = c + i * n[1] + j
    bw = bx[c]
    be = bx[c + nyz]
    bs = by[fy]
    bn = by[fy + n[2]]
    bb = bz[fz]
    bt = bz[fz + 1]
    s = (bw * x[wp.max(c - nyz, 0)] + be * x[wp.min(c + nyz, last)] + bs * x[wp.max(c - n[2], 0)]
         + bn * x[wp.min(c + n[2], last)] + bb * x[wp.max(c - 1, 0)] + bt * x[wp.min(c + 1, last)])
    d = bw + be + bs + bn + bb + bt
    value = float(0.0)
    if d > 0.0:
        value = (b[c] + s) / d
    return value


@wp.kernel
def flat_smooth(color: int, from_zero: int, n: wp.vec3i, bx: F1, by: F1, bz: F1, b: F1, x: F1):
    t = wp.tid()
    nzh = (n[2] + 1) // 2
    col = t // nzh
    kh = t - col * nzh
    i = col // n[1]
    j = col - i * n[1]
    off = (i + j + color) % 2
    k = 2 * kh + off
    if from_zero != 0:
        ko = 2 * kh + 1 - off
        if ko < n[2]:
            x[col * n[2] + ko] = 0.0
    if k < n[2]:
        if from_zero != 0:
            nyz = n[1] * n[2]
            c = col * n[2] + k
            fy = c + i * n[2]
            fz = c + i * n[1] + j
            d = bx[c] + bx[c + nyz] + by[fy] + by[fy + n[2]] + bz[fz] + bz[fz + 1]
            v = float(0.0)
            if d > 0.0:
                v = b[c] / d
            x[c] = v
        else:
            x[col * n[2] + k] = flat_gs(n, bx, by, bz, b, x, i, j, k)


@wp.kernel
def flat_residual(n: wp.vec3i, bx: F1, by: F1, bz: F1, b: F1, x: F1, r: F1):
    c = wp.tid()
    nyz = n[1] * n[2]
    last = n[0] * nyz - 1
    i = c // nyz
    j = (c - i * nyz) // n[2]
    fy = c + i * n[2]
    fz = c + i * n[1] + j
    xc = wp.float64(x[c])
    a = (wp.float64(bx[c]) * (xc - wp.float64(x[wp.max(c - nyz, 0)])) + wp.float64(bx[c + nyz]) * (xc - wp.float64(x[wp.min(c + nyz, last)]))
         + wp.float64(by[fy]) * (xc - wp.float64(x[wp.max(c - n[2], 0)])) + wp.float64(by[fy + n[2]]) * (xc - wp.float64(x[wp.min(c + n[2], last)]))
         + wp.float64(bz[fz]) * (xc - wp.float64(x[wp.max(c - 1, 0)])) + wp.float64(bz[fz + 1]) * (xc - wp.float64(x[wp.min(c + 1, last)])))
    r[c] = b[c] - float(a)


@wp.kernel
def flat_residual_red(n: wp.vec3i, bx: F1, by: F1, bz: F1, b: F1, x: F1, r: F1):
    """r at red cells only (black = 0 after a black half sweep); one thread per k pair."""
    t = wp.tid()
    nzh = (n[2] + 1) // 2
    col = t // nzh
    kh = t - col * nzh
    i = col // n[1]
    j = col - i * n[1]
    off = (i + j) % 2
    k = 2 * kh + off
    ko = 2 * kh + 1 - off
    if ko < n[2]:
        r[col * n[2] + ko] = 0.0
    if k < n[2]:
        nyz = n[1] * n[2]
        last = n[0] * nyz - 1
        c = col * n[2] + k
        fy = c + i * n[2]
        fz = c + i * n[1] + j
        xc = wp.float64(x[c])
        a = (wp.float64(bx[c]) * (xc - wp.float64(x[wp.max(c - nyz, 0)])) + wp.float64(bx[c + nyz]) * (xc - wp.float64(x[wp.min(c + nyz, last)]))
             + wp.float64(by[fy]) * (xc - wp.float64(x[wp.max(c - n[2], 0)])) + wp.float64(by[fy + n[2]]) * (xc - wp.float64(x[wp.min(c + n[2], last)]))
             + wp.float64(bz[fz]) * (xc - wp.float64(x[wp.max(c - 1, 0)])) + wp.float64(bz[fz + 1]) * (xc - wp.float64(x[wp.min(c + 1, last)])))
        r[c] = b[c] - float(a)


@wp.func
def taps(coarse: int, fine_count: int, coarse_count: int) -> wp.vec4:
    return mgk.restriction_weights(coarse, fine_count, coarse_count)


@wp.kernel
def flat_restrict(nf: wp.vec3i, nc: wp.vec3i, mean: float, r: F1, bc: F1):
    t = wp.tid()
    ncyz = nc[1] * nc[2]
    I = t // ncyz
    J = (t - I * ncyz) // nc[2]
    K = t - I * ncyz - J * nc[2]
    wi = taps(I, nf[0], nc[0])
    wj = taps(J, nf[1], nc[1])
    wk = taps(K, nf[2], nc[2])
    nfyz = nf[1] * nf[2]
    s = float(0.0)
    for a in range(4):
        oi = wp.clamp(2 * I - 1 + a, 0, nf[0] - 1) * nfyz
        for bb in range(4):
            oj = oi + wp.clamp(2 * J - 1 + bb, 0, nf[1] - 1) * nf[2]
            for c in range(4):
                o = oj + wp.clamp(2 * K - 1 + c, 0, nf[2] - 1)
                s += wi[a] * wj[bb] * wk[c] * (r[o] - mean)
    bc[t] = 0.125 * s


@wp.kernel
def flat_restrict_sep(nf: wp.vec3i, nc: wp.vec3i, mean: float, r: F1, bc: F1):
    """factored sums (other rounding)"""
    t = wp.tid()
    ncyz = nc[1] * nc[2]
    I = t // ncyz
    J = (t - I * ncyz) // nc[2]
    K = t - I * ncyz - J * nc[2]
    wi = taps(I, nf[0], nc[0])
    wj = taps(J, nf[1], nc[1])
    wk = taps(K, nf[2], nc[2])
    nfyz = nf[1] * nf[2]
    s = float(0.0)
    for a in range(4):
        oi = wp.clamp(2 * I - 1 + a, 0, nf[0] - 1) * nfyz
        sa = float(0.0)
        for bb in range(4):
            oj = oi + wp.clamp(2 * J - 1 + bb, 0, nf[1] - 1) * nf[2]
            sb = float(0.0)
            for c in range(4):
                sb += wk[c] * r[oj + wp.clamp(2 * K - 1 + c, 0, nf[2] - 1)]
            sa += wj[bb] * sb
        s += wi[a] * sa
    bc[t] = 0.125 * (s - mean * 8.0)


@wp.kernel
def flat_prolong(nf: wp.vec3i, nc: wp.vec3i, xc: F1, xf: F1):
    c = wp.tid()
    nfyz = nf[1] * nf[2]
    i = c // nfyz
    j = (c - i * nfyz) // nf[2]
    k = c - i * nfyz - j * nf[2]
    ci = mgk.coarse_pair(i, nc[0])
    cj = mgk.coarse_pair(j, nc[1])
    ck = mgk.coarse_pair(k, nc[2])
    w = wp.vec2(0.75, 0.25)
    ncyz = nc[1] * nc[2]
    s = float(0.0)
    for a in range(2):
        for bb in range(2):
            for cc in range(2):
                s += w[a] * w[bb] * w[cc] * xc[ci[a] * ncyz + cj[bb] * nc[2] + ck[cc]]
    xf[c] = xf[c] + s


@wp.kernel
def empty3(a: F1):
    i, j, k = wp.tid()


@wp.kernel
def empty1(a: F1):
    t = wp.tid()


@wp.kernel
def stream(n: int, a0: F1, a1: F1, a2: F1, a3: F1, a4: F1, out: F1):
    t = wp.tid()
    out[t] = a0[t] + a1[t] + a2[t] + a3[t] + a4[t]


def flat(a):
    return a.reshape((a.size,))


def timed(device, fn, repeats=50, replays=10):
    """us per fn() inside a captured graph of ``repeats`` calls (eager on the CPU)."""
    if device.is_cuda:
        with wp.ScopedCapture(device) as cap:
            for _ in range(repeats):
                fn()
        wp.capture_launch(cap.graph)
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(replays):
            wp.capture_launch(cap.graph)
        wp.synchronize_device(device)
        return 1e6 * (time.perf_counter() - t0) / (replays * repeats)
    fn()
    t0 = time.perf_counter()
    n = 2
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def main():
    device = wp.get_device(sys.argv[1] if len(sys.argv) > 1 else None)
    out = sys.argv[2] if len(sys.argv) > 2 else None
    grid = seed_grid(int(sys.argv[3]) if len(sys.argv) > 3 else 37)
    s = PressureSolver(grid, options=PressureOptions(multigrid_layout="separate", smoothing_sweeps=2), device=device)
    s.set_density(wp.array(bed_density(grid), dtype=wp.float32, device=device))
    rng = np.random.default_rng(0)
    levels = s._levels
    for lev in levels:
        lev.b.assign(rng.standard_normal(lev.shape).astype(np.float32))
        lev.x.assign(rng.standard_normal(lev.shape).astype(np.float32))
    rows = []

    def rec(level, name, us, **kw):
        row = dict(level=level, shape=list(levels[level].shape), kernel=name, us=round(us, 2), **kw)
        rows.append(row)
        print(f"L{level} {row['kernel']:34s} {row['us']:8.2f}", flush=True)

    # correctness: flat == package, bits
    checks = {}
    for li in range(min(3, len(levels) - 1)):
        L, C = levels[li], levels[li + 1]
        n = wp.vec3i(*L.shape)
        nc = wp.vec3i(*C.shape)
        nx, ny, nz = L.shape
        pairs = nx * ny * ((nz + 1) // 2)
        x0 = L.x.numpy().copy()
        for color, fz in ((0, 1), (1, 0), (0, 0)):
            L.x.assign(x0)
            s._smooth(L, color, bool(fz))
            ref = L.x.numpy().copy()
            L.x.assign(x0)
            wp.launch(flat_smooth, dim=pairs, inputs=[color, fz, n, *map(flat, L.beta), flat(L.b), flat(L.x)], device=device)
            checks[f"L{li} smooth c{color} z{fz} max|diff|"] = float(np.abs(L.x.numpy() - ref).max())
        L.x.assign(x0)
        wp.launch(mgk.residual, dim=L.shape, inputs=[*L.beta, L.b, L.x, L.r], device=device)
        ref = L.r.numpy().copy()
        wp.launch(flat_residual, dim=L.x.size, inputs=[n, *map(flat, L.beta), flat(L.b), flat(L.x), flat(L.r)], device=device)
        checks[f"L{li} residual"] = float(np.abs(L.r.numpy() - ref).max())
        wp.launch(mgk.restrict_residual, dim=C.shape, inputs=[0, s._scalars, L.r, C.b], device=device)
        ref = C.b.numpy().copy()
        wp.launch(flat_restrict, dim=C.b.size, inputs=[n, nc, 0.0, flat(L.r), flat(C.b)], device=device)
        checks[f"L{li} restrict"] = float(np.abs(C.b.numpy() - ref).max())
        wp.launch(flat_restrict_sep, dim=C.b.size, inputs=[n, nc, 0.0, flat(L.r), flat(C.b)], device=device)
        checks[f"L{li} restrict_sep (rel)"] = float(np.abs(C.b.numpy() - ref).max() / np.abs(ref).max())
        C.x.assign(rng.standard_normal(C.shape).astype(np.float32))
        L.x.assign(x0)
        wp.launch(mgk.prolong_add, dim=L.shape, inputs=[C.x, L.x], device=device)
        ref = L.x.numpy().copy()
        L.x.assign(x0)
        wp.launch(flat_prolong, dim=L.x.size, inputs=[n, nc, flat(C.x), flat(L.x)], device=device)
        checks[f"L{li} prolong"] = float(np.abs(L.x.numpy() - ref).max())
        # red-only residual after a black sweep: compare with the full residual
        s._smooth(L, 1, False)
        wp.launch(mgk.residual, dim=L.shape, inputs=[*L.beta, L.b, L.x, L.r], device=device)
        ref = L.r.numpy().copy()
        wp.launch(flat_residual_red, dim=pairs, inputs=[n, *map(flat, L.beta), flat(L.b), flat(L.x), flat(L.r)], device=device)
        checks[f"L{li} residual_red rel"] = float(np.abs(L.r.numpy() - ref).max() / np.abs(ref).max())
    print(json.dumps(dict(checks=checks)), flush=True)

    for li in range(len(levels)):
        L = levels[li]
        n = wp.vec3i(*L.shape)
        nx, ny, nz = L.shape
        pairs = nx * ny * ((nz + 1) // 2)
        fb = list(map(flat, L.beta))
        rec(li, "empty 3D (pairs)", timed(device, lambda: wp.launch(empty3, dim=(nx, ny, (nz + 1) // 2), inputs=[flat(L.x)], device=device)))
        rec(li, "empty 1D (pairs)", timed(device, lambda: wp.launch(empty1, dim=pairs, inputs=[flat(L.x)], device=device)))
        rec(li, "half sweep", timed(device, lambda: s._smooth(L, 0, False)))
        rec(li, "half sweep flat", timed(device, lambda: wp.launch(flat_smooth, dim=pairs, inputs=[0, 0, n, *fb, flat(L.b), flat(L.x)], device=device)))
        if li < 2:
            for bd in (128, 512):
                rec(li, f"half sweep flat block {bd}", timed(device, lambda: wp.launch(flat_smooth, dim=pairs, inputs=[0, 0, n, *fb, flat(L.b), flat(L.x)], device=device, block_dim=bd)))
        rec(li, "half sweep from zero", timed(device, lambda: s._smooth(L, 0, True)))
        rec(li, "half sweep from zero flat", timed(device, lambda: wp.launch(flat_smooth, dim=pairs, inputs=[0, 1, n, *fb, flat(L.b), flat(L.x)], device=device)))
        if li == len(levels) - 1:
            break
        C = levels[li + 1]
        nc = wp.vec3i(*C.shape)
        rec(li, "residual", timed(device, lambda: wp.launch(mgk.residual, dim=L.shape, inputs=[*L.beta, L.b, L.x, L.r], device=device)))
        rec(li, "residual flat", timed(device, lambda: wp.launch(flat_residual, dim=L.x.size, inputs=[n, *fb, flat(L.b), flat(L.x), flat(L.r)], device=device)))
        rec(li, "residual red flat", timed(device, lambda: wp.launch(flat_residual_red, dim=pairs, inputs=[n, *fb, flat(L.b), flat(L.x), flat(L.r)], device=device)))
        rec(li, "restrict", timed(device, lambda: wp.launch(mgk.restrict_residual, dim=C.shape, inputs=[int(li == 0), s._scalars, L.r, C.b], device=device)))
        rec(li, "restrict flat", timed(device, lambda: wp.launch(flat_restrict, dim=C.b.size, inputs=[n, nc, 0.0, flat(L.r), flat(C.b)], device=device)))
        rec(li, "restrict flat factored", timed(device, lambda: wp.launch(flat_restrict_sep, dim=C.b.size, inputs=[n, nc, 0.0, flat(L.r), flat(C.b)], device=device)))
        rec(li, "prolong", timed(device, lambda: wp.launch(mgk.prolong_add, dim=L.shape, inputs=[C.x, L.x], device=device)))
        rec(li, "prolong flat", timed(device, lambda: wp.launch(flat_prolong, dim=L.x.size, inputs=[n, nc, flat(C.x), flat(L.x)], device=device)))
        if li == 0:
            arrs = [flat(a) for a in (L.beta[0], L.b, L.x, L.r, s._p)]
            rec(li, "stream 5 read 1 write (4 B each)", timed(device, lambda: wp.launch(stream, dim=L.x.size, inputs=[L.x.size, *[flat(a)[: L.x.size] for a in (L.beta[0], L.b, L.x, L.r, s._p)], flat(s._q)], device=device)))
    # CG kernels and the whole V-cycle of the package, for the shares
    rec(0, "vcycle separate V(2,2)", timed(device, s._vcycle, repeats=10))
    sh = PressureSolver(grid, options=PressureOptions(multigrid_layout="shared", smoothing_sweeps=2), device=device)
    sh.set_density(wp.array(bed_density(grid), dtype=wp.float32, device=device))
    sh._r.assign(levels[0].b.numpy())
    rec(0, "vcycle shared V(2,2)", timed(device, sh._vcycle, repeats=10))
    rec(0, "shared block alone", timed(device, sh._coarse_end, repeats=20))
    n = s._n
    rec(0, "dot_rz + finish", timed(device, lambda: (s._reduce(pk.dot_rz, [n, s._r, s._z, s._partials]), s._finish(pk.S_RZ))))
    rec(0, "finish alone", timed(device, lambda: s._finish(pk.S_RZ)))
    if out:
        with open(out, "w") as f:
            json.dump(dict(device=f"{device} ({device.name})", checks=checks, rows=rows), f, indent=1)


if __name__ == "__main__":
    main()
