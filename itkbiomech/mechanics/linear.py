"""Sparse direct solvers for the Newton systems.

The linear solve dominates FE time. Measured on this project's 2-core
machine (``itkbiomech bench mechanics``), MKL PARDISO through pypardiso is
the fastest installable choice; SuperLU with a METIS nested-dissection
ordering is the fallback when MKL is unavailable, and scipy's default
SuperLU (COLAMD) is kept only as the benchmark baseline.

All solvers take the *full* CSR matrix. The symmetric PARDISO mode factors
only the upper triangle, whose positions are computed once per sparsity
pattern; the symbolic analysis is also done once per pattern.
"""

from __future__ import annotations

import ctypes
import logging
import os
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import SingularSystemError

log = logging.getLogger(__name__)


class LinearSolver:
    """Factor-then-solve interface: ``factorize(A)``, then ``solve(b)``."""

    name = "abstract"

    def factorize(self, A: sp.csr_matrix) -> None:
        raise NotImplementedError

    def solve(self, b: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        """Release the factors now; the solver stays usable (the next factorisation starts afresh)."""

    def info(self) -> dict:
        """Diagnostics of the last factorisation (solver specific)."""
        return {}


def _free_mkl(ps) -> None:
    """Release all of PARDISO's internal memory of one pypardiso solver (phase -1)."""
    try:
        ps.free_memory(everything=True)
    except Exception as exc:  # at interpreter exit MKL may be gone already
        log.debug("PARDISO memory release failed: %s", exc)


class PardisoSolver(LinearSolver):
    """MKL PARDISO (pypardiso) for real symmetric indefinite (default) or unsymmetric matrices.

    Parameters
    ----------
    symmetric : bool
        Use the symmetric indefinite mode (mtype -2, upper triangle only).
        Set False for unsymmetric tangents (frictional contact).
    precision : {"double", "single"}
        ``"single"`` factorises in float32 (PARDISO's ``iparm[27] = 1``):
        half the time of the double factorisation on NiftySim's breast
        tangent (1.16 s against 2.3-2.5 s, 52,785 DOF, 2 cores), whose
        solution alone is accurate to about 1e-5. :meth:`solve` then
        refines it in double precision (residual ``b - A x`` in float64,
        corrected with the float32 factors) to ``refine_rtol``; where the
        refinement stalls (condition number above about 1e7) that system
        is factorised and solved in double precision (``fallbacks``).
    refine_rtol : float
        Relative residual the single-precision solve is refined to.
    """

    def __init__(self, symmetric: bool = True, *, precision: str = "double", refine_rtol: float = 1e-10):
        import pypardiso  # noqa: F401  (fails early if MKL is missing)
        from pypardiso.pardiso_wrapper import PyPardisoSolver

        if precision not in ("double", "single"):
            raise ValueError(f"precision must be 'double' or 'single', got {precision!r}")
        self.symmetric = bool(symmetric)
        self.single = precision == "single"
        self.refine_rtol = float(refine_rtol)
        self.refinements = 0          # refinement solves of the last solve()
        self.fallbacks = 0            # solves redone in double precision (refinement stalled)
        self._double = None
        self.name = "pardiso" + ("-sym" if symmetric else "") + ("-single" if self.single else "")
        self._ps = PyPardisoSolver(mtype=-2 if symmetric else 11)
        if self.single:
            # explicit parameters: MKL's defaults for this matrix type, then single precision

            self._ps.libmkl.pardisoinit(self._ps.pt.ctypes.data_as(ctypes.POINTER(self._ps._pt_type[0])),
                                        ctypes.byref(ctypes.c_int32(self._ps.mtype)),
                                        self._ps.iparm.ctypes.data_as(ctypes.POINTER(ctypes.c_int32)))
            self._ps.iparm[27] = 1
        # pypardiso finds MKL by walking sys.prefix with glob (~2 s each time
        # here); its own environment variable skips the walk for the next
        # solver of this process and of the worker processes it starts.
        lib = getattr(getattr(self._ps, "libmkl", None), "_name", None)
        if lib and "PYPARDISO_MKL_RT" not in os.environ:
            os.environ["PYPARDISO_MKL_RT"] = str(lib)
        self._pattern = None
        self._upper = None
        self._A = None
        self._full = None
        # MKL keeps the factors in memory of its own, out of Python's sight:
        # a solver dropped without phase -1 leaks them (75 MB for each
        # factorised 64k-DOF Laplacian here), and a diagnosis that makes one
        # solver per FE solve grew its workers to 10 GB
        self._release = weakref.finalize(self, _free_mkl, self._ps)

    def close(self):
        if self._double is not None:
            self._double.close()
        if self._pattern is not None:
            self._release()
            self._release = weakref.finalize(self, _free_mkl, self._ps)
        self._pattern = self._upper = self._A = self._full = None

    def _same_pattern(self, A):
        p = self._pattern
        return (p is not None and p[0] is A.indptr and p[1] is A.indices) or (
            p is not None and p[2] == A.shape and p[3].shape == A.indptr.shape
            and np.array_equal(p[3], A.indptr) and np.array_equal(p[4], A.indices))

    def factorize(self, A):
        A = sp.csr_matrix(A)
        A.sort_indices()
        if not self._same_pattern(A):
            if self._pattern is not None:
                self._ps.free_memory(everything=True)
            if self.symmetric:
                rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr))
                self._upper = np.flatnonzero(A.indices >= rows)
                U = sp.csr_matrix((A.data[self._upper], A.indices[self._upper],
                                   np.concatenate([[0], np.cumsum(np.bincount(
                                       rows[self._upper], minlength=A.shape[0]))])),
                                  shape=A.shape)
            else:
                U = A
            self._pattern = (A.indptr, A.indices, A.shape, A.indptr.copy(), A.indices.copy())
            if self.single:
                U = sp.csr_matrix((U.data.astype(np.float32), U.indices, U.indptr), shape=U.shape)
            self._A = U
            self._ps.set_phase(11)
            self._ps._call_pardiso(U, self._zeros(A.shape[0]))
        if self.symmetric:
            self._A.data[:] = A.data[self._upper]
        elif self.single:
            self._A = sp.csr_matrix((A.data.astype(np.float32), A.indices, A.indptr), shape=A.shape)
        else:
            self._A = A
        self._full = A
        self._ps.set_phase(22)
        try:
            self._ps._call_pardiso(self._A, self._zeros(A.shape[0]))
        except Exception as exc:  # PyPardisoError carries MKL's code
            raise SingularSystemError(f"PARDISO factorisation failed: {exc}") from exc

    def _zeros(self, n):
        return np.zeros(n, dtype=np.float32 if self.single else np.float64)

    def _solve_once(self, b):
        self._ps.set_phase(33)
        return self._ps._call_pardiso(self._A, np.asfortranarray(b, dtype=np.float32 if self.single
                                                                 else np.float64)).astype(np.float64)

    def solve(self, b):
        x = self._solve_once(b)
        self.refinements = 0
        if not self.single:
            return x
        # iterative refinement in double precision with the float32 factors;
        # it contracts by about cond(A) * 6e-8 per step, so an ill-conditioned
        # matrix (cond > ~1e7) stalls: then factorise in double once
        b = np.asarray(b, dtype=np.float64)
        nb = np.linalg.norm(b)
        rn_prev = np.inf
        for _ in range(10):
            r = b - self._full @ x
            rn = np.linalg.norm(r)
            if not rn > self.refine_rtol * nb:
                return x
            if not rn < 0.5 * rn_prev:
                break
            rn_prev = rn
            x += self._solve_once(r)
            self.refinements += 1
        self.fallbacks += 1
        log.info("single-precision PARDISO: refinement stalled at %.1e relative residual; "
                 "solving in double precision", rn / max(nb, 1e-300))
        if self._double is None:
            self._double = PardisoSolver(self.symmetric)
        self._double.factorize(self._full)
        return self._double.solve(b)

    def info(self):
        ip = self._ps.iparm
        # iparm(14): perturbed pivots, iparm(22/23): positive/negative eigenvalues (symmetric)
        return {"perturbed_pivots": int(ip[13]), "positive_eigenvalues": int(ip[21]),
                "negative_eigenvalues": int(ip[22])}


def metis_node_ordering(A: sp.csr_matrix, block: int = 3) -> np.ndarray:
    """Nested-dissection permutation of the DOFs from METIS on the node graph."""
    import pymetis

    n = A.shape[0] // block
    # node graph: collapse 3x3 blocks (the pattern is block-regular)
    rows = np.repeat(np.arange(A.shape[0]), np.diff(A.indptr)) // block
    cols = A.indices // block
    G = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    G.setdiag(0)
    G.eliminate_zeros()
    G.sort_indices()
    # pymetis returns (perm, iperm); perm[i] = old node at new position i
    perm_nodes, _ = pymetis.nested_dissection(xadj=G.indptr.astype(np.int32), adjncy=G.indices.astype(np.int32))
    perm_nodes = np.asarray(perm_nodes)
    return (block * perm_nodes[:, None] + np.arange(block)[None, :]).ravel()


class SuperLUSolver(LinearSolver):
    """scipy's SuperLU, optionally with a METIS nested-dissection ordering.

    Parameters
    ----------
    ordering : {"metis", "colamd", "mmd_at_plus_a"}
        ``"colamd"`` is scipy's default (the benchmark baseline).
    """

    def __init__(self, ordering: str = "metis", *, symmetric: bool = True):
        if ordering not in ("metis", "colamd", "mmd_at_plus_a"):
            raise ValueError(f"SuperLU ordering {ordering!r} is not known; expected metis, colamd or mmd_at_plus_a")
        self.ordering = ordering
        self.symmetric = bool(symmetric)
        self.name = f"superlu-{ordering}"
        self._lu = None
        self._perm = None
        self._pattern_key = None

    def factorize(self, A):
        A = sp.csc_matrix(A)
        if self.ordering == "metis":
            key = (A.shape, A.nnz)
            if self._perm is None or self._pattern_key != key:
                self._perm = metis_node_ordering(sp.csr_matrix(A))
                self._pattern_key = key
            p = self._perm
            Ap = A[p][:, p]
            # symmetric tangents: keep the METIS order (no pivoting away from
            # the diagonal); unsymmetric (frictional) ones pivot as usual
            opts = dict(diag_pivot_thresh=0.0, options={"SymmetricMode": True}) if self.symmetric else {}
            try:
                self._lu = spla.splu(Ap.tocsc(), permc_spec="NATURAL", **opts)
            except RuntimeError as exc:
                raise SingularSystemError(f"SuperLU factorisation failed: {exc}") from exc
        else:
            try:
                self._lu = spla.splu(A, permc_spec=self.ordering.upper())
            except RuntimeError as exc:
                raise SingularSystemError(f"SuperLU factorisation failed: {exc}") from exc

    def solve(self, b):
        if self.ordering == "metis":
            p = self._perm
            y = self._lu.solve(np.asarray(b)[p])
            x = np.empty_like(y)
            x[p] = y
            return x
        return self._lu.solve(np.asarray(b))

    def close(self):
        self._lu = None


def make_linear_solver(name: str = "auto", *, symmetric: bool = True) -> LinearSolver:
    """Create a linear solver by name.

    Parameters
    ----------
    name : {"auto", "pardiso", "pardiso-single", "superlu-metis", "superlu"}
        ``"auto"`` takes PARDISO when MKL loads, otherwise SuperLU with METIS.
        ``"pardiso-single"``: float32 factors refined to double accuracy
        (:class:`PardisoSolver`, ``precision="single"``).
    symmetric : bool
        Whether the tangent is symmetric (frictionless problems).
    """
    if name == "pardiso-single":
        return PardisoSolver(symmetric=symmetric, precision="single")
    if name in ("auto", "pardiso"):
        try:
            return PardisoSolver(symmetric=symmetric)
        except Exception as exc:  # MKL missing or failing to load
            if name == "pardiso":
                raise
            log.warning("PARDISO unavailable (%s); falling back to SuperLU with METIS ordering", exc)
            name = "superlu-metis"
    if name == "superlu-metis":
        return SuperLUSolver("metis", symmetric=symmetric)
    if name == "superlu":
        return SuperLUSolver("colamd", symmetric=symmetric)
    raise ValueError(f"linear solver {name!r} is not known; expected auto, pardiso, pardiso-single, "
                     f"superlu-metis or superlu")
