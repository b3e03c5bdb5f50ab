"""The model-error floor of the claim rule (:func:`itkbiomech.diagnosis.run.model_error_floor`)."""

from types import SimpleNamespace

import numpy as np
import pytest

from itkbiomech.diagnosis.run import DiagnosisSettings, model_error_floor
from itkbiomech.errors import InputError


def _corr(name, n, independent):
    return SimpleNamespace(target=name, independent=independent)


def _fit(residuals, error=None):
    return SimpleNamespace(error=error, residuals=residuals)


def test_the_floor_is_the_residual_beyond_the_candidates_span():
    """The residual built as two candidates' move fields plus a field orthogonal to both: the floor is
    that field's mean block length less the floors in quadrature, whatever the amplitudes, and a
    sweep of one candidate (parallel moves), a failed fit and the dependent blocks change nothing."""
    rng = np.random.default_rng(0)
    n = 400
    ind = np.ones(2 * n, bool)
    ind[::7] = False                                  # dependent blocks are left out
    m1, m2 = rng.normal(size=(2 * n, 3)), rng.normal(size=(2 * n, 3))
    other = rng.normal(size=(2 * n, 3))
    # the part of `other` orthogonal to both moves on the independent blocks, by Gram-Schmidt
    a, b, o = (v[ind].ravel() for v in (m1, m2, other))
    q1 = a / np.linalg.norm(a)
    q2 = b - q1 * (q1 @ b)
    q2 /= np.linalg.norm(q2)
    o_perp = o - q1 * (q1 @ o) - q2 * (q2 @ o)
    orth = other.copy()
    orth[ind] = o_perp.reshape(-1, 3)
    r = 2.0 * m1 - 0.7 * m2 + orth
    split = {"ap": slice(0, n), "cc": slice(n, 2 * n)}
    res = {k: r[s] for k, s in split.items()}
    corr = [_corr("ap", n, ind[:n]), _corr("cc", n, ind[n:])]
    fits = [_fit({k: (r + 0.3 * m1)[s] for k, s in split.items()}),
            _fit({k: (r - 1.1 * m1)[s] for k, s in split.items()}),     # a sweep: the same direction
            _fit({k: (r + 0.2 * m2)[s] for k, s in split.items()}),
            _fit({}, error="Newton failed")]
    noise, disc = 0.1, 0.4
    out = model_error_floor(res, fits, corr, ind, noise, disc)
    beyond = np.linalg.norm(o_perp.reshape(-1, 3), axis=1).mean()
    assert out["directions"] == 2 and out["blocks"] == ind.sum()
    assert out["beyond_candidates_mm"] == pytest.approx(beyond, rel=1e-9)
    assert out["mm"] == pytest.approx(np.sqrt(beyond ** 2 - noise ** 2 - disc ** 2), rel=1e-9)
    assert out["current_mm"] == pytest.approx(np.linalg.norm(r[ind], axis=1).mean())
    # a residual that the candidates describe entirely leaves no floor
    exact = {k: (2.0 * m1 - 0.7 * m2)[s] for k, s in split.items()}
    assert model_error_floor(exact, fits, corr, ind, noise, disc)["mm"] == pytest.approx(0.0, abs=1e-9)


def test_the_floor_says_why_it_is_not_measured():
    corr = [_corr("cc", 5, np.ones(5, bool))]
    res = {"cc": np.ones((5, 3))}
    out = model_error_floor(res, [_fit({"cc": np.zeros((5, 3))})], corr, np.ones(5, bool), 0.1, 0.2)
    assert out["mm"] is None and "5 independent blocks" in out["why"]
    corr = [_corr("cc", 50, np.ones(50, bool))]
    out = model_error_floor({"cc": np.ones((50, 3))}, [_fit({}, error="failed")], corr, np.ones(50, bool), 0.1, 0.2)
    assert out["mm"] is None and "no candidate" in out["why"]


def test_the_fraction_is_checked():
    with pytest.raises(InputError, match="model_error_fraction"):
        DiagnosisSettings(model_error_fraction=1.5)
