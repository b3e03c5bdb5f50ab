"""Sensitivities from the factorised tangent against closed forms and central differences of re-solves."""

import numpy as np
import pytest

from itkbiomech.errors import InputError
from itkbiomech.mechanics import NeoHookean, Problem, fixed, solve
from itkbiomech.mesh.generators import box_mesh
from itkbiomech.verification import sensitivity as vs


@pytest.mark.parametrize("name", list(vs.CASES))
def test_sensitivity_case_passes(name):
    r = vs.CASES[name]()
    assert r.passed, r
    assert r.reference != 0


def test_friction_case_reports_the_path_share():
    """Four increments: every node sticks at the end, so the last increment's d x / d mu is zero
    while the re-solves (which re-live the slip of the earlier increments) move."""
    r = vs.friction_last_increment()
    assert r.details["slipping_nodes"] > 0
    assert r.details["four_increments_tangent_mm"] < 1e-9
    assert r.details["four_increments_re_solved_mm"] > 1.0
    assert r.details["path_rel_difference"] == pytest.approx(1.0)


def test_a_closed_tangent_and_a_changed_support_are_refused():
    mesh = box_mesh((1, 1, 1), (1.0, 1.0, 1.0))

    def prob(th):
        nodes = "zmin" if th[0] == 0 else "xmin"
        return Problem(mesh, NeoHookean(c1=1e3), [fixed(nodes)])

    sol = solve(prob(np.zeros(1)), n_steps=1, keep_tangent=True)
    with pytest.raises(InputError, match="prescribed"):
        sol.tangent.sensitivities(prob, [0.0], [1e-3])
    sol.tangent.close()
    with pytest.raises(InputError, match="closed"):
        sol.tangent.back_substitute(np.zeros(3))
