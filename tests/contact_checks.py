"""Shared check for contact tests: the tangent blocks against finite differences."""

import numpy as np


def assert_contact_tangent(st, x, lam, *, h, atol):
    """Each slave node's 3x3 block equals -d(contact force)/dx by central
    differences, and moving one node changes no other node's force."""
    _, blocks = st.evaluate(x, lam)
    assert st.last["active"].any()
    for k, node in enumerate(st.nodes):
        for j in range(3):
            xp, xm = x.copy(), x.copy()
            xp[3 * node + j] += h
            xm[3 * node + j] -= h
            col = -(st.evaluate(xp, lam)[0] - st.evaluate(xm, lam)[0]).reshape(-1, 3) / (2 * h)
            assert np.allclose(col[node], blocks[k][:, j], atol=atol)
            assert np.abs(np.delete(col, node, axis=0)).max() < atol
