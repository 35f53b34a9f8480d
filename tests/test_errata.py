"""Paper errata that no other test pins down, demonstrated on the bundled measured data."""

import numpy as np
import pytest

import tendon_jax as tj
from conftest import DATA


@pytest.fixture(scope="module")
def steady():
    cal, _ = tj.io.fit_calibration(DATA)
    runs = [tj.io.read_run(p) for p in sorted((DATA / "closed_loop").glob("regulation_*.csv"))]
    return tj.steady_states(runs, cal)


def test_alpha2_sign_is_not_identifiable_from_the_runs(steady):
    """The text states both alpha2 < 0 and alpha2 > 0; the data cannot decide.

    Free (c1 fixed), the fit puts alpha2 far below 0, perfectly correlated with alpha1; with the
    paper's signs alpha2 sits on its bound 0. The unphysical free fit even balances the
    torques better (two equilibria, four parameters): the data cannot fix alpha2's sign.
    """
    i1, i2 = 0, 1  # STATIC_NAMES = (alpha1, alpha2, c1, c2)
    free = tj.fit_static(steady)
    con = tj.fit_static(steady, constrained=True)
    assert free.param("alpha2") < -10.0
    assert abs(free.corr[i1, i2]) > 0.999
    assert con.param("alpha2") == 0.0 and bool(con.at_bound[i2])
    # torque balance residual grad U - G u [N m]: the free fit (alpha2 << 0) is the better fit
    assert np.max(np.abs(free.residual)) < np.max(np.abs(con.residual))


def test_paper_values_need_the_paper_difference_calibration(steady):
    """The published (alpha1, c2) follow from the runs only through the controller's own difference fit.

    With the per-cable calibration (the tensions the cables actually carry) and the same
    assumptions (c1, alpha2 fixed) the fit is ~9 % (alpha1) / ~18 % (c2) away from the paper's values.
    """
    fix = {"c1": 1.2143, "alpha2": 0.001}
    per_cable = tj.fit_static(steady, fix=fix)
    assert abs(per_cable.param("alpha1") / 8.6114 - 1) > 0.05
    assert abs(per_cable.param("c2") / -2.9015 - 1) > 0.15
