"""numba kernels: element residuals and consistent tangents, scattered into CSR.

Notation (spatial form, Bonet & Wood): for each Gauss point, ``F`` the
deformation gradient, ``J = det F``, ``b = F F^T``, ``g_a = F^{-T} dN_a/dX``
the spatial shape-function gradient. Strain energy per unit reference volume

    W = C1 (J^{-2/3} I1 - 3) + kappa/2 (theta - 1)^2
        [+ c2/2 <I4bar - 1>^2 + c2/2 <Kbar - 1>^2]

(the bracket: optional transversely isotropic term for the reference fibre
direction ``a0``, ``<.>`` the positive part; ``I4bar = J^{-2/3} a0.C a0`` is the
squared fibre stretch and ``Kbar = J^{2/3} a0.C^{-1} a0`` the squared area
stretch of the fibre's cross-section, so the first part resists stretching
the fibre and the second compressing it. Both are convex, non-decreasing
functions of the polyconvex invariants |F a0|^2 and |cof F a0|^2; to second order
at the reference they equal c2/2 (I4bar - 1)^2, whose compression side loses
strong ellipticity below I4bar = 1 - C1/c2), with ``theta = J`` (standard
displacement element) or ``theta = v_e / V_e``
(Q1/P0 mean dilatation: one dilatation and pressure per element, which
removes volumetric locking of trilinear hexahedra). Cauchy stress

    sigma = 2 C1 J^{-5/3} (b - I1/3 I) + p I,   p = kappa (theta - 1).

The spatial elasticity tensor of the isochoric part is
``s [I1/9 I(x)I + I1/3 II - 1/3 (b(x)I + I(x)b)]`` with ``s = 4 C1 J^{-5/3}``
and ``II`` the symmetric fourth-order identity; the pressure adds
``p (I(x)I - 2 II)``; in the standard element also ``J kappa I(x)I``, while
mean dilatation adds the rank-one term ``kappa/V_e G (x) G``, ``G_a = dv_e/dx_a``.
The element stiffness block is then

    K_ab = A g_a(x)g_b + B/2 [(g_a.g_b) I + g_b(x)g_a]
           - C [(b g_a)(x)g_b + g_a(x)(b g_b)] + (g_a.sigma g_b) I

integrated over the current volume (``J w0``).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True)
def _inv3(F, Finv):
    """Inverse of a 3x3 matrix into ``Finv``; returns the determinant."""
    a, b, c = F[0, 0], F[0, 1], F[0, 2]
    d, e, f = F[1, 0], F[1, 1], F[1, 2]
    g, h, i = F[2, 0], F[2, 1], F[2, 2]
    A = e * i - f * h
    B = -(d * i - f * g)
    C = d * h - e * g
    det = a * A + b * B + c * C
    if det == 0.0:
        return 0.0
    r = 1.0 / det
    Finv[0, 0] = A * r
    Finv[0, 1] = -(b * i - c * h) * r
    Finv[0, 2] = (b * f - c * e) * r
    Finv[1, 0] = B * r
    Finv[1, 1] = (a * i - c * g) * r
    Finv[1, 2] = -(a * f - c * d) * r
    Finv[2, 0] = C * r
    Finv[2, 1] = -(a * h - b * g) * r
    Finv[2, 2] = (a * e - b * d) * r
    return det


@njit(cache=True, inline="always")
def _kinematics(x, conn, dNdX, w0, kappa, e, F, Finv, Fs, g, Js, bs):
    """F, J, spatial gradients and b at every Gauss point of element ``e``.

    Fills ``Fs``, ``g``, ``Js``, ``bs``; returns (current volume, reference
    volume, volume-weighted bulk modulus, whether some det F <= 0).
    """
    ng = dNdX.shape[1]
    nn = dNdX.shape[2]
    vol = 0.0
    vol0 = 0.0
    kap_e = 0.0
    bad = False
    for gp in range(ng):
        for i in range(3):
            for j in range(3):
                s = 0.0
                for a in range(nn):
                    s += x[conn[e, a], i] * dNdX[e, gp, a, j]
                F[i, j] = s
        J = _inv3(F, Finv)
        Fs[gp] = F
        if not (J > 0.0):
            bad = True
            J = 1.0
        Js[gp] = J
        for a in range(nn):
            for i in range(3):
                s = 0.0
                for j in range(3):
                    s += Finv[j, i] * dNdX[e, gp, a, j]
                g[gp, a, i] = s
        for i in range(3):
            for j in range(3):
                bs[gp, i, j] = F[i, 0] * F[j, 0] + F[i, 1] * F[j, 1] + F[i, 2] * F[j, 2]
        vol += J * w0[e, gp]
        vol0 += w0[e, gp]
        kap_e += kappa[e, gp] * w0[e, gp]
    return vol, vol0, kap_e, bad


@njit(cache=True, inline="always")
def _finish_and_scatter(Ke, Gv, kv, mean_dilatation, conn, e, blk, node_rowptr, kdata):
    """Add the mean-dilatation rank-one term ``kv G (x) G``, mirror the upper block
    triangle and add the element matrix to the CSR values."""
    nn = Gv.shape[0]
    if mean_dilatation:
        for a in range(nn):
            for bb in range(a, nn):
                for i in range(3):
                    for k in range(3):
                        Ke[3 * a + i, 3 * bb + k] += kv * Gv[a, i] * Gv[bb, k]
    for a in range(nn):
        for bb in range(a + 1, nn):
            for i in range(3):
                for k in range(3):
                    Ke[3 * bb + k, 3 * a + i] = Ke[3 * a + i, 3 * bb + k]
    for a in range(nn):
        r = conn[e, a]
        start = node_rowptr[r]
        deg = node_rowptr[r + 1] - start
        for bb in range(nn):
            base = 9 * start + 3 * (blk[e, a, bb] - start)
            for i in range(3):
                row = base + 3 * i * deg
                for k in range(3):
                    kdata[row + k] += Ke[3 * a + i, 3 * bb + k]


@njit(cache=True, parallel=True)
def assemble_neo_hookean(x, conn, dNdX, w0, c1, kappa, c2, fibre, mean_dilatation,
                         order, color_ptr, blk, node_rowptr,
                         want_tangent, rint, kdata, energy, inverted, p_tangent):
    """Internal forces, tangent and strain energy of all elements.

    Parameters
    ----------
    x : (n_nodes, 3) current coordinates, m.
    conn : (n_el, nn) connectivity.
    dNdX : (n_el, ng, nn, 3) reference shape-function gradients, 1/m.
    w0 : (n_el, ng) reference quadrature weights times det(dX/dxi), m^3.
    c1, kappa : (n_el, ng) material constants per Gauss point, Pa.
    c2 : (n_el, ng) fibre stiffness of the transversely isotropic terms
        c2/2 <I4bar - 1>^2 + c2/2 <Kbar - 1>^2, Pa (0 for isotropic points).
    fibre : (n_el, ng, 3) unit fibre direction in the reference configuration.
    mean_dilatation : bool, one pressure per element (Q1/P0) if True.
    order, color_ptr : elements grouped by colour; elements of one colour
        share no node, so they are assembled in parallel without races.
    blk : (n_el, nn, nn) index of the node pair (a, b) in the node-graph CSR.
    node_rowptr : (n_nodes + 1,) row pointer of the node-graph CSR.
    want_tangent : bool.
    rint : (3 n_nodes,) out, internal force vector (zeroed by the caller), N.
    kdata : (9 nnz_nodes,) out, CSR values of the tangent (zeroed), N/m.
    energy : (n_el,) out, strain energy per element, J.
    inverted : (n_el,) out, 1 where det F <= 0 at a Gauss point.
    p_tangent : (n_el,) or (0,) element pressures, Pa, that the tangent's
        pressure terms use instead of ``kappa (theta - 1)`` (one pressure per
        element: mean dilatation, or a one-point element; empty: none). The residual and energy keep the displacement
        pressure. This is the tangent of the mixed (u, p) Newton iteration
        whose element pressure is an unknown updated by the linearised
        volume change (see ``Assembler.linearised_pressure``).
    """
    ng = dNdX.shape[1]
    nn = dNdX.shape[2]
    n_colors = color_ptr.shape[0] - 1
    for col in range(n_colors):
        for q in prange(color_ptr[col], color_ptr[col + 1]):
            e = order[q]
            F = np.empty((3, 3))
            Finv = np.empty((3, 3))
            g = np.empty((ng, nn, 3))
            Js = np.empty(ng)
            bs = np.empty((ng, 3, 3))
            Fs = np.empty((ng, 3, 3))
            # --- kinematics at all Gauss points (needed first for theta)
            vol, vol0, kap_e, bad = _kinematics(x, conn, dNdX, w0, kappa, e, F, Finv, Fs, g, Js, bs)
            if bad:
                inverted[e] = 1
                energy[e] = np.inf
                continue
            kap_e /= vol0
            theta = vol / vol0
            p_el = kap_e * (theta - 1.0)
            Ke = np.zeros((3 * nn, 3 * nn))
            # per-Gauss-point work arrays, allocated once per element (hot loop)
            sig = np.empty((3, 3))
            abar = np.empty(3)
            nbar = np.empty(3)
            bg = np.empty((nn, 3))          # cC b g_a + gam devA g_a + gamK devN g_a
            dg = np.empty((nn, 3))          # devA g_a
            dn = np.empty((nn, 3))          # devN g_a
            ng_ = np.empty(nn)              # nbar . g_a
            sg = np.empty((nn, 3))
            Gv = np.zeros((nn, 3))
            en = 0.0
            fe = np.zeros((nn, 3))
            for gp in range(ng):
                J = Js[gp]
                b = bs[gp]
                I1 = b[0, 0] + b[1, 1] + b[2, 2]
                Jm23 = J ** (-2.0 / 3.0)
                Jm53 = Jm23 / J
                en += c1[e, gp] * (Jm23 * I1 - 3.0) * w0[e, gp]
                if mean_dilatation:
                    p = p_el
                else:
                    p = kappa[e, gp] * (J - 1.0)
                    en += 0.5 * kappa[e, gp] * (J - 1.0) ** 2 * w0[e, gp]
                mu = 2.0 * c1[e, gp] * Jm53
                for i in range(3):
                    for j in range(3):
                        sig[i, j] = mu * b[i, j]
                    sig[i, i] += -mu * I1 / 3.0 + p
                # fibre terms (see the module docstring): c2/2 (I4bar - 1)^2 while the
                # fibre is stretched (abar = J^-1/3 F a0), c2/2 (Kbar - 1)^2 while its
                # cross-section is stretched (nbar = J^1/3 F^-T a0, Kbar = |nbar|^2).
                # One energy for both signs, c2/2 (I4bar - 1)^2, loses strong ellipticity
                # under fibre compression (I4bar < 1 - C1/c2) and the solve stalls there.
                cf = c2[e, gp]
                for i in range(3):
                    abar[i] = 0.0
                    nbar[i] = 0.0
                I4b = 1.0
                Kb = 1.0
                dpsi = 0.0        # dW/dI4bar
                dphi = 0.0        # dW/dKbar
                ddpsi = 0.0
                ddphi = 0.0
                if cf > 0.0:
                    Fg = Fs[gp]
                    _inv3(Fg, Finv)
                    Jm13 = J ** (-1.0 / 3.0)
                    J13 = 1.0 / Jm13
                    for i in range(3):
                        abar[i] = Jm13 * (Fg[i, 0] * fibre[e, gp, 0] + Fg[i, 1] * fibre[e, gp, 1]
                                          + Fg[i, 2] * fibre[e, gp, 2])
                        nbar[i] = J13 * (Finv[0, i] * fibre[e, gp, 0] + Finv[1, i] * fibre[e, gp, 1]
                                         + Finv[2, i] * fibre[e, gp, 2])
                    I4b = abar[0] * abar[0] + abar[1] * abar[1] + abar[2] * abar[2]
                    Kb = nbar[0] * nbar[0] + nbar[1] * nbar[1] + nbar[2] * nbar[2]
                    # >= : at the reference state the tension branch carries the
                    # small-strain fibre stiffness (both branches agree there)
                    if I4b >= 1.0:
                        dpsi = cf * (I4b - 1.0)
                        ddpsi = cf
                        en += 0.5 * cf * (I4b - 1.0) ** 2 * w0[e, gp]
                    if Kb > 1.0:
                        dphi = cf * (Kb - 1.0)
                        ddphi = cf
                        en += 0.5 * cf * (Kb - 1.0) ** 2 * w0[e, gp]
                    t = 2.0 * dpsi / J
                    u = 2.0 * dphi / J
                    for i in range(3):
                        for j in range(3):
                            sig[i, j] += t * abar[i] * abar[j] - u * nbar[i] * nbar[j]
                        sig[i, i] -= (t * I4b - u * Kb) / 3.0
                dv = J * w0[e, gp]
                for a in range(nn):
                    for i in range(3):
                        fe[a, i] += (sig[i, 0] * g[gp, a, 0] + sig[i, 1] * g[gp, a, 1]
                                     + sig[i, 2] * g[gp, a, 2]) * dv
                        Gv[a, i] += g[gp, a, i] * dv
                if not want_tangent:
                    continue
                if p_tangent.shape[0] > 0:
                    for i in range(3):
                        sig[i, i] += p_tangent[e] - p
                    p = p_tangent[e]
                s4 = 2.0 * mu
                cA = s4 * I1 / 9.0 + p
                if not mean_dilatation:
                    cA += J * kappa[e, gp]
                cB = 0.5 * (s4 * I1 / 3.0 - 2.0 * p)
                cC = s4 / 3.0
                # Fibre tangents (Cauchy), A = abar(x)abar, N = nbar(x)nbar:
                #   4 psi''/J devA(x)devA - (4/3) psi'/J (devA(x)I + I(x)devA)
                #     - (4/9) psi' I4bar/J I(x)I + (4/3) psi' I4bar/J II
                #   4 phi''/J devN(x)devN - (4/3) phi'/J (devN(x)I + I(x)devN)
                #     - (4/9) phi' Kbar/J I(x)I - (4/3) phi' Kbar/J II + 2 phi'/J T,
                # T:d = 2 (d nbar (x) nbar + nbar (x) d nbar) (nbar is convected as a
                # covector, hence T). The I(x)I and II parts go into cA, cB; the
                # dev(x)I parts share the b-term structure.
                alpha = 4.0 * ddpsi / J
                alphaK = 4.0 * ddphi / J
                gam = 4.0 / 3.0 * dpsi / J
                gamK = 4.0 / 3.0 * dphi / J
                eK = 2.0 * dphi / J
                cA += -4.0 / 9.0 * (dpsi * I4b + dphi * Kb) / J
                cB += 2.0 / 3.0 * (dpsi * I4b - dphi * Kb) / J
                for a in range(nn):
                    ag = abar[0] * g[gp, a, 0] + abar[1] * g[gp, a, 1] + abar[2] * g[gp, a, 2]
                    na = nbar[0] * g[gp, a, 0] + nbar[1] * g[gp, a, 1] + nbar[2] * g[gp, a, 2]
                    ng_[a] = na
                    for i in range(3):
                        if cf > 0.0:
                            dg[a, i] = ag * abar[i] - I4b / 3.0 * g[gp, a, i]
                            dn[a, i] = na * nbar[i] - Kb / 3.0 * g[gp, a, i]
                        else:
                            dg[a, i] = 0.0
                            dn[a, i] = 0.0
                        bg[a, i] = cC * (b[i, 0] * g[gp, a, 0] + b[i, 1] * g[gp, a, 1]
                                         + b[i, 2] * g[gp, a, 2]) + gam * dg[a, i] + gamK * dn[a, i]
                        sg[a, i] = sig[i, 0] * g[gp, a, 0] + sig[i, 1] * g[gp, a, 1] + sig[i, 2] * g[gp, a, 2]
                for a in range(nn):
                    ga0, ga1, ga2 = g[gp, a, 0], g[gp, a, 1], g[gp, a, 2]
                    for bb in range(a, nn):
                        gb0, gb1, gb2 = g[gp, bb, 0], g[gp, bb, 1], g[gp, bb, 2]
                        dot = ga0 * gb0 + ga1 * gb1 + ga2 * gb2
                        geo = ga0 * sg[bb, 0] + ga1 * sg[bb, 1] + ga2 * sg[bb, 2]
                        diag = (cB * dot + geo) * dv
                        for i in range(3):
                            gai = g[gp, a, i]
                            bgai = bg[a, i]
                            gbi = g[gp, bb, i]
                            dgai = alpha * dg[a, i]
                            for k in range(3):
                                val = (cA * gai * g[gp, bb, k] + cB * gbi * g[gp, a, k]
                                       - (bgai * g[gp, bb, k] + gai * bg[bb, k])
                                       + dgai * dg[bb, k]) * dv
                                Ke[3 * a + i, 3 * bb + k] += val
                            Ke[3 * a + i, 3 * bb + i] += diag
                        if dphi > 0.0:
                            # the fibre-compression terms, only where active
                            tdiag = eK * ng_[a] * ng_[bb] * dv
                            for i in range(3):
                                gbi = g[gp, bb, i]
                                dnai = alphaK * dn[a, i]
                                for k in range(3):
                                    Ke[3 * a + i, 3 * bb + k] += (
                                        dnai * dn[bb, k]
                                        + eK * (ng_[a] * gbi * nbar[k] + ng_[bb] * nbar[i] * g[gp, a, k]
                                                + dot * nbar[i] * nbar[k])) * dv
                                Ke[3 * a + i, 3 * bb + i] += tdiag
            if mean_dilatation:
                en += 0.5 * kap_e * (theta - 1.0) ** 2 * vol0
            energy[e] = en
            for a in range(nn):
                r = conn[e, a]
                for i in range(3):
                    rint[3 * r + i] += fe[a, i]
            if not want_tangent:
                continue
            _finish_and_scatter(Ke, Gv, kap_e / vol0, mean_dilatation, conn, e, blk, node_rowptr, kdata)


@njit(cache=True)
def color_elements(conn, n_nodes):
    """Greedy colouring: elements of one colour share no node (<= 63 colours)."""
    n_el, nn = conn.shape
    masks = np.zeros(n_nodes, dtype=np.int64)
    colors = np.empty(n_el, dtype=np.int64)
    for e in range(n_el):
        used = np.int64(0)
        for a in range(nn):
            used |= masks[conn[e, a]]
        c = 0
        while (used >> c) & 1:
            c += 1
        if c > 62:
            return colors, -1
        colors[e] = c
        bit = np.int64(1) << c
        for a in range(nn):
            masks[conn[e, a]] |= bit
    return colors, 0


@njit(cache=True)
def block_indices(conn, rowptr, cols):
    """Index of each element node pair (a, b) in the node-graph CSR."""
    n_el, nn = conn.shape
    out = np.empty((n_el, nn, nn), dtype=np.int32)
    for e in range(n_el):
        for a in range(nn):
            r = conn[e, a]
            lo = rowptr[r]
            hi = rowptr[r + 1]
            for b in range(nn):
                c = conn[e, b]
                # binary search in the sorted row
                l, h = lo, hi
                while l < h:
                    m = (l + h) // 2
                    if cols[m] < c:
                        l = m + 1
                    else:
                        h = m
                out[e, a, b] = l
    return out


@njit(cache=True)
def dof_csr_from_node_csr(rowptr, cols):
    """Expand a node-graph CSR to the 3-dof-per-node CSR (same sparsity per 3x3 block)."""
    n = rowptr.shape[0] - 1
    nnz = rowptr[n]
    indptr = np.empty(3 * n + 1, dtype=np.int64)
    indices = np.empty(9 * nnz, dtype=np.int32)
    indptr[0] = 0
    for r in range(n):
        start = rowptr[r]
        deg = rowptr[r + 1] - start
        for i in range(3):
            row = 3 * r + i
            base = 9 * start + 3 * i * deg
            indptr[row + 1] = base + 3 * deg
            for j in range(deg):
                c = cols[start + j]
                for k in range(3):
                    indices[base + 3 * j + k] = 3 * c + k
    return indptr, indices


# --------------------------------------------------------------------------
# Average nodal pressure (ANP) volumetric part of linear tetrahedra
# (Bonet & Burton 1998; NiftySim's T4ANP element). The volumetric energy is
# carried by the nodes instead of the elements:
#
#     W_vol = sum_a V_a kappa_a/2 (J_a - 1)^2,   J_a = v_a / V_a,
#     v_a = sum_{e at a} v_e / nn,  V_a = sum_{e at a} V_e / nn,
#
# so there is one volume constraint per node instead of about five per node
# (one per tetrahedron), which is what locks linear tetrahedra. Forces:
# f = sum_e pbar_e dv_e/dx with pbar_e the mean of the nodal pressures
# p_a = kappa_a (J_a - 1) of its nodes. Tangent:
#
#     K = sum_a kappa_a / V_a (dv_a/dx)(x)(dv_a/dx) + sum_e pbar_e d2v_e/dx2,
#
# the first term couples all nodes of the elements around a node, so the
# tangent pattern is the graph's two-ring.
# --------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def element_volumes(x, conn, dNdX, w0, vol, Gv, g, jw):
    """Current element volume v_e and its gradient (pass 1 of the ANP part).

    Parameters
    ----------
    x, conn, dNdX, w0 : as for :func:`assemble_neo_hookean`.
    vol : (n_el,) out, current volume v_e, m^3 (0 where det F <= 0).
    Gv : (n_el, nn, 3) out, dv_e/dx_a, m^2.
    g : (n_el, ng, nn, 3) out, spatial shape-function gradients, 1/m.
    jw : (n_el, ng) out, J w0 (current quadrature volume), m^3.
    """
    n_el = conn.shape[0]
    ng = dNdX.shape[1]
    nn = dNdX.shape[2]
    for e in prange(n_el):
        F = np.empty((3, 3))
        Finv = np.empty((3, 3))
        v = 0.0
        for a in range(nn):
            for i in range(3):
                Gv[e, a, i] = 0.0
        for gp in range(ng):
            for i in range(3):
                for j in range(3):
                    s = 0.0
                    for a in range(nn):
                        s += x[conn[e, a], i] * dNdX[e, gp, a, j]
                    F[i, j] = s
            J = _inv3(F, Finv)
            if not (J > 0.0):
                J = 0.0
            dv = J * w0[e, gp]
            jw[e, gp] = dv
            v += dv
            for a in range(nn):
                for i in range(3):
                    s = 0.0
                    for j in range(3):
                        s += Finv[j, i] * dNdX[e, gp, a, j]
                    g[e, gp, a, i] = s
                    Gv[e, a, i] += s * dv
        vol[e] = v


@njit(cache=True, parallel=True)
def nodal_pressure_elements(conn, Gv, g, jw, p_node, order, color_ptr, blk, node_rowptr,
                            want_tangent, rint, kdata):
    """Forces pbar_e dv_e/dx and the pressure part pbar_e d2v_e/dx2 of the tangent (pass 2)."""
    ng = g.shape[1]
    nn = conn.shape[1]
    n_colors = color_ptr.shape[0] - 1
    for col in range(n_colors):
        for q in prange(color_ptr[col], color_ptr[col + 1]):
            e = order[q]
            pbar = 0.0
            for a in range(nn):
                pbar += p_node[conn[e, a]]
            pbar /= nn
            for a in range(nn):
                r = conn[e, a]
                for i in range(3):
                    rint[3 * r + i] += pbar * Gv[e, a, i]
            if not want_tangent:
                continue
            # d2v/dx_ai dx_bk = sum_gp J w0 (g_ai g_bk - g_ak g_bi)
            for a in range(nn):
                r = conn[e, a]
                start = node_rowptr[r]
                deg = node_rowptr[r + 1] - start
                for bb in range(nn):
                    base = 9 * start + 3 * (blk[e, a, bb] - start)
                    for i in range(3):
                        row = base + 3 * i * deg
                        for k in range(3):
                            s = 0.0
                            for gp in range(ng):
                                s += jw[e, gp] * (g[e, gp, a, i] * g[e, gp, bb, k]
                                                  - g[e, gp, a, k] * g[e, gp, bb, i])
                            kdata[row + k] += pbar * s


@njit(cache=True, parallel=True)
def nodal_pressure_rank_one(Gv, coef, ne_ptr, ne_el, ne_pos, ring_ptr, ring_cols,
                            node_order, node_color_ptr, node_rowptr, node_cols, kdata):
    """The nodal terms kappa_a / V_a (dv_a/dx)(x)(dv_a/dx) of the tangent (pass 3).

    Parameters
    ----------
    Gv : (n_el, nn, 3) dv_e/dx_a from :func:`element_volumes`, m^2.
    coef : (n_nodes,) kappa_a / V_a, Pa/m^3.
    ne_ptr, ne_el : node -> element incidence CSR.
    ne_pos : (n_incidences, nn) position of each node of the element in the
        node's patch (its one-ring row ``ring_cols[ring_ptr[a]:ring_ptr[a+1]]``).
    node_order, node_color_ptr : nodes grouped by colours of the two-ring
        graph; nodes of one colour have disjoint patches (no write races).
    node_rowptr, node_cols : the tangent's (two-ring) node-graph CSR.
    kdata : (9 nnz_nodes,) in/out tangent values, N/m.
    """
    nn = Gv.shape[1]
    n_colors = node_color_ptr.shape[0] - 1
    for col in range(n_colors):
        for q in prange(node_color_ptr[col], node_color_ptr[col + 1]):
            a = node_order[q]
            p0 = ring_ptr[a]
            npatch = ring_ptr[a + 1] - p0
            D = np.zeros((npatch, 3))
            for t in range(ne_ptr[a], ne_ptr[a + 1]):
                e = ne_el[t]
                for m in range(nn):
                    for i in range(3):
                        D[ne_pos[t, m], i] += Gv[e, m, i] / nn
            c = coef[a]
            for ib in range(npatch):
                b = ring_cols[p0 + ib]
                start = node_rowptr[b]
                deg = node_rowptr[b + 1] - start
                j = start
                for ic in range(npatch):
                    cc = ring_cols[p0 + ic]
                    while node_cols[j] < cc:      # both rows sorted: merge
                        j += 1
                    base = 9 * start + 3 * (j - start)
                    for i in range(3):
                        row = base + 3 * i * deg
                        di = c * D[ib, i]
                        for k in range(3):
                            kdata[row + k] += di * D[ic, k]


@njit(cache=True)
def color_graph(rowptr, cols):
    """Greedy colouring of a graph given as CSR: neighbours get different colours."""
    n = rowptr.shape[0] - 1
    colors = np.full(n, -1, dtype=np.int64)
    maxdeg = 0
    for a in range(n):
        maxdeg = max(maxdeg, rowptr[a + 1] - rowptr[a])
    used = np.full(maxdeg + 1, -1, dtype=np.int64)
    for a in range(n):
        for t in range(rowptr[a], rowptr[a + 1]):
            cb = colors[cols[t]]
            if cb >= 0:
                used[cb] = a
        c = 0
        while used[c] == a:
            c += 1
        colors[a] = c
    return colors


# --------------------------------------------------------------------------
# Isotropic hyperelastic laws in principal stretches (any law of
# materials.LAWS). The isochoric energy W(l1, l2, l3) of the isochoric
# stretches l_a (squares s_a, the eigenvalues of J^{-2/3} b, directions n_a)
# gives, with psi_a = l_a dW/dl_a and psi_ab = d psi_a / d ln l_b, the
# deviatoric Kirchhoff stress and its derivative (P = I - 1/3 1 1^T, the
# isochoric projection of d ln l / d ln lambda):
#
#     tau_a = (P psi)_a,     D = P psi P,
#
# and the spatial elasticity tensor (Bonet & Wood, Nonlinear continuum
# mechanics for FEA, 2nd ed., sec. 6.6)
#
#     J c = sum_ab (D_ab - 2 tau_a delta_ab) N_a (x) N_b
#           + sum_(a != b) G_ab (n_a n_b n_a n_b + n_a n_b n_b n_a),
#     G_ab = (tau_a s_b - tau_b s_a) / (s_a - s_b),
#
# N_a = n_a (x) n_a, with the limit G_ab = (D_aa - D_ba) / 2 - tau_a for
# equal stretches (the reference state, uniaxial and equibiaxial states), so
# the tangent stays exact where the eigenvectors are not unique. The
# volumetric part and the element stiffness are as in assemble_neo_hookean.
# --------------------------------------------------------------------------

#: Relative gap below which two principal stretches are taken as equal in
#: the tangent (the limit form of G_ab); its error is of the order of the gap.
EQUAL_STRETCH_GAP = 1.0e-7


@njit(cache=True)
def eig_sym3(A, w, V):
    """Eigenvalues ``w`` and unit eigenvectors (columns of ``V``) of a symmetric 3x3 ``A``.

    Cyclic Jacobi rotations: accurate for equal and nearly equal eigenvalues
    (where closed-form cubic roots lose digits), a few sweeps for 3x3.
    """
    a = A.copy()
    for i in range(3):
        for j in range(3):
            V[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(30):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-34 * diag or off == 0.0:
            break
        for pq in range(3):
            p = 0 if pq < 2 else 1
            q = 1 if pq == 0 else 2
            apq = a[p, q]
            if apq == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * apq)
            if abs(theta) > 1e150:
                t = 0.5 / theta
            else:
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):
                akp = a[k, p]
                akq = a[k, q]
                a[k, p] = c * akp - s * akq
                a[k, q] = s * akp + c * akq
            for k in range(3):
                apk = a[p, k]
                aqk = a[q, k]
                a[p, k] = c * apk - s * aqk
                a[q, k] = s * apk + c * aqk
            for k in range(3):
                vkp = V[k, p]
                vkq = V[k, q]
                V[k, p] = c * vkp - s * vkq
                V[k, q] = s * vkp + c * vkq
    for i in range(3):
        w[i] = a[i, i]


@njit(cache=True)
def isochoric_principal(s, poly, og_mu, og_al, ex_c, ex_k, psi, dpsi):
    """Energy, ``psi_a = l_a dW/dl_a`` and ``psi_ab = d psi_a / d ln l_b`` of the isochoric law.

    ``s`` are the squared isochoric stretches; the law is the sum of the
    polynomial ``sum cij (I1 - 3)^i (I2 - 3)^j`` (``poly = c10, c01, c11,
    c20, c30, c02``), the Ogden terms ``mu_p / alpha_p (sum_a l_a^alpha_p - 3)``
    and the exponential terms ``c (exp(k (I1 - 3)) - 1)``. Returns W (Pa).
    """
    I1 = s[0] + s[1] + s[2]
    I2 = s[0] * s[1] + s[0] * s[2] + s[1] * s[2]
    A = I1 - 3.0
    B = I2 - 3.0
    c10, c01, c11, c20, c30, c02 = poly[0], poly[1], poly[2], poly[3], poly[4], poly[5]
    W = c10 * A + c01 * B + c11 * A * B + c20 * A * A + c30 * A * A * A + c02 * B * B
    W1 = c10 + c11 * B + 2.0 * c20 * A + 3.0 * c30 * A * A
    W2 = c01 + c11 * A + 2.0 * c02 * B
    W11 = 2.0 * c20 + 6.0 * c30 * A
    W12 = c11
    W22 = 2.0 * c02
    for t in range(ex_c.shape[0]):
        c = ex_c[t]
        if c == 0.0:
            continue
        k = ex_k[t]
        ek = np.exp(k * A)
        W += c * (ek - 1.0)
        W1 += c * k * ek
        W11 += c * k * k * ek
    for a in range(3):
        ra = I1 - s[a]
        psi[a] = 2.0 * s[a] * W1 + 2.0 * s[a] * ra * W2
        for b in range(3):
            rb = I1 - s[b]
            v = 4.0 * s[a] * s[b] * (W11 + W12 * (ra + rb) + W22 * ra * rb + W2)
            if a == b:
                v += 4.0 * s[a] * W1 + 4.0 * s[a] * ra * W2 - 4.0 * s[a] * s[a] * W2
            dpsi[a, b] = v
    for t in range(og_mu.shape[0]):
        mu = og_mu[t]
        if mu == 0.0:
            continue
        al = og_al[t]
        tot = 0.0
        for a in range(3):
            la = s[a] ** (0.5 * al)
            tot += la
            psi[a] += mu * la
            dpsi[a, a] += mu * al * la
        W += mu / al * (tot - 3.0)
    return W


@njit(cache=True, parallel=True)
def assemble_hyperelastic(x, conn, dNdX, w0, poly, og_mu, og_al, ex_c, ex_k, kappa, mean_dilatation,  # noqa: C901
                          order, color_ptr, blk, node_rowptr, want_tangent, rint, kdata, energy, inverted,
                          p_tangent):
    """Internal forces, tangent and strain energy for the laws of ``materials.LAWS``.

    As :func:`assemble_neo_hookean` (same arguments and outputs), with the
    isochoric law per Gauss point given by ``poly`` (n_el, ng, 6), the Ogden
    terms ``og_mu, og_al`` (n_el, ng, m) and the exponential terms
    ``ex_c, ex_k`` (n_el, ng, k); see :func:`isochoric_principal`.
    """
    ng = dNdX.shape[1]
    nn = dNdX.shape[2]
    n_colors = color_ptr.shape[0] - 1
    for col in range(n_colors):
        for q in prange(color_ptr[col], color_ptr[col + 1]):
            e = order[q]
            F = np.empty((3, 3))
            Finv = np.empty((3, 3))
            g = np.empty((ng, nn, 3))
            Js = np.empty(ng)
            bs = np.empty((ng, 3, 3))
            Fs = np.empty((ng, 3, 3))
            vol, vol0, kap_e, bad = _kinematics(x, conn, dNdX, w0, kappa, e, F, Finv, Fs, g, Js, bs)
            if bad:
                inverted[e] = 1
                energy[e] = np.inf
                continue
            kap_e /= vol0
            theta = vol / vol0
            p_el = kap_e * (theta - 1.0)
            Ke = np.zeros((3 * nn, 3 * nn))
            sig = np.empty((3, 3))
            bbar = np.empty((3, 3))
            sv = np.empty(3)
            nv = np.empty((3, 3))
            psi = np.empty(3)
            dpsi = np.empty((3, 3))
            tau = np.empty(3)
            D = np.empty((3, 3))
            M = np.empty((3, 3))
            G = np.zeros((3, 3))
            rm = np.empty(3)
            cm = np.empty(3)
            c4 = np.empty((3, 3, 3, 3))
            T = np.empty((nn, 3, 3, 3))
            Gv = np.zeros((nn, 3))
            fe = np.zeros((nn, 3))
            en = 0.0
            for gp in range(ng):
                J = Js[gp]
                Jm23 = J ** (-2.0 / 3.0)
                for i in range(3):
                    for j in range(3):
                        bbar[i, j] = Jm23 * bs[gp, i, j]
                eig_sym3(bbar, sv, nv)
                en += isochoric_principal(sv, poly[e, gp], og_mu[e, gp], og_al[e, gp], ex_c[e, gp],
                                          ex_k[e, gp], psi, dpsi) * w0[e, gp]
                if mean_dilatation:
                    p = p_el
                else:
                    p = kappa[e, gp] * (J - 1.0)
                    en += 0.5 * kappa[e, gp] * (J - 1.0) ** 2 * w0[e, gp]
                mpsi = (psi[0] + psi[1] + psi[2]) / 3.0
                for a in range(3):
                    tau[a] = psi[a] - mpsi
                for i in range(3):
                    for j in range(3):
                        v = 0.0
                        for a in range(3):
                            v += tau[a] * nv[i, a] * nv[j, a]
                        sig[i, j] = v / J
                    sig[i, i] += p
                dv = J * w0[e, gp]
                for a in range(nn):
                    for i in range(3):
                        fe[a, i] += (sig[i, 0] * g[gp, a, 0] + sig[i, 1] * g[gp, a, 1]
                                     + sig[i, 2] * g[gp, a, 2]) * dv
                        Gv[a, i] += g[gp, a, i] * dv
                if not want_tangent:
                    continue
                if p_tangent.shape[0] > 0:
                    for i in range(3):
                        sig[i, i] += p_tangent[e] - p
                    p = p_tangent[e]
                # D = P dpsi P
                for a in range(3):
                    rm[a] = (dpsi[a, 0] + dpsi[a, 1] + dpsi[a, 2]) / 3.0
                for b in range(3):
                    cm[b] = (dpsi[0, b] + dpsi[1, b] + dpsi[2, b]) / 3.0
                am = (rm[0] + rm[1] + rm[2]) / 3.0
                for a in range(3):
                    for b in range(3):
                        D[a, b] = dpsi[a, b] - rm[a] - cm[b] + am
                for a in range(3):
                    for b in range(3):
                        M[a, b] = D[a, b] - (2.0 * tau[a] if a == b else 0.0)
                for a in range(3):
                    for b in range(a + 1, 3):
                        gap = abs(sv[a] - sv[b])
                        if gap <= EQUAL_STRETCH_GAP * (sv[a] + sv[b]):
                            gab = 0.25 * (D[a, a] - D[b, a] + D[b, b] - D[a, b]) - 0.5 * (tau[a] + tau[b])
                        else:
                            gab = (tau[a] * sv[b] - tau[b] * sv[a]) / (sv[a] - sv[b])
                        G[a, b] = gab
                        G[b, a] = gab
                iJ = 1.0 / J
                for i in range(3):
                    for j in range(3):
                        for k in range(3):
                            for l in range(3):
                                v = 0.0
                                for a in range(3):
                                    na_ij = nv[i, a] * nv[j, a]
                                    for b in range(3):
                                        v += M[a, b] * na_ij * nv[k, b] * nv[l, b]
                                        if a != b:
                                            v += G[a, b] * nv[i, a] * nv[j, b] * (nv[k, a] * nv[l, b]
                                                                                  + nv[k, b] * nv[l, a])
                                v *= iJ
                                if i == j and k == l:
                                    v += p
                                    if not mean_dilatation:
                                        v += J * kappa[e, gp]
                                if i == k and j == l:
                                    v -= p
                                if i == l and j == k:
                                    v -= p
                                c4[i, j, k, l] = v
                for a in range(nn):
                    for i in range(3):
                        for k in range(3):
                            for l in range(3):
                                T[a, i, k, l] = (g[gp, a, 0] * c4[i, 0, k, l] + g[gp, a, 1] * c4[i, 1, k, l]
                                                 + g[gp, a, 2] * c4[i, 2, k, l])
                for a in range(nn):
                    ga0, ga1, ga2 = g[gp, a, 0], g[gp, a, 1], g[gp, a, 2]
                    sa0 = sig[0, 0] * ga0 + sig[0, 1] * ga1 + sig[0, 2] * ga2
                    sa1 = sig[1, 0] * ga0 + sig[1, 1] * ga1 + sig[1, 2] * ga2
                    sa2 = sig[2, 0] * ga0 + sig[2, 1] * ga1 + sig[2, 2] * ga2
                    for bb in range(a, nn):
                        gb0, gb1, gb2 = g[gp, bb, 0], g[gp, bb, 1], g[gp, bb, 2]
                        geo = (sa0 * gb0 + sa1 * gb1 + sa2 * gb2) * dv
                        for i in range(3):
                            for k in range(3):
                                Ke[3 * a + i, 3 * bb + k] += (T[a, i, k, 0] * gb0 + T[a, i, k, 1] * gb1
                                                              + T[a, i, k, 2] * gb2) * dv
                            Ke[3 * a + i, 3 * bb + i] += geo
            if mean_dilatation:
                en += 0.5 * kap_e * (theta - 1.0) ** 2 * vol0
            energy[e] = en
            for a in range(nn):
                r = conn[e, a]
                for i in range(3):
                    rint[3 * r + i] += fe[a, i]
            if not want_tangent:
                continue
            _finish_and_scatter(Ke, Gv, kap_e / vol0, mean_dilatation, conn, e, blk, node_rowptr, kdata)
