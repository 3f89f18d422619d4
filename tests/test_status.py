"""The one status vocabulary (granjax.Status) and the typed parts of a scene result."""

import json

import numpy as np
import pandas as pd

import granjax
from granjax import Status
from granjax._status import of_fit
from granjax.scene import Cutoff, ErrorRule, Settings, SharedLambdaTest, TableSummary
from granjax.scene._build import STATUS_RANK
from granjax.scene._driver import STATUSES


def test_status_is_its_plain_value_everywhere():
    assert Status.AT_BOUND == "at_bound" and str(Status.NO_SOLUTION) == "no_solution"
    assert json.dumps({"s": Status.CONVERGED}) == '{"s": "converged"}'
    assert STATUSES == ("converged", "at_bound", "not_converged", "no_solution")
    assert STATUS_RANK == {"converged": 0, "at_bound": 1, "not_converged": 2, "no_solution": 3, "simulated": 0}
    assert [s.ok for s in Status] == [True, True, False, False, True]


def test_of_fit_orders_the_verdicts():
    assert of_fit(True, False) is Status.CONVERGED
    assert of_fit(True, True) is Status.AT_BOUND
    assert of_fit(False, True) is Status.NOT_CONVERGED
    assert of_fit(True, False, exists=False) is Status.NO_SOLUTION


def test_a_simulated_result_says_simulated():
    n = np.arange(10.0)
    res = granjax.simulate_scene({"scene": "couette", "fidelity": "one_sided", "data": {"velocity": {}},
                                  "parameters": {"log_v0": 0.0, "lam": 2.0, "lam_star": 1.0}},
                                 data={"velocity": pd.DataFrame({"n": n, "v": np.exp(-n)})})
    assert res.status == "simulated" and not res.failed


def test_typed_parts_read_like_their_json():
    t = SharedLambdaTest(statistic=1.5, p_value=0.2, method="f", p_value_chi2=0.22, p_value_f=0.2, dof_f=30,
                         scales_estimated=("velocity",), fidelity="one_sided", lam_shared={"value": 2.0},
                         lam_v={"value": 2.1}, lam_rho={"value": 1.9}, separate={"status": "converged"},
                         parameters_at_bounds=(), testable=True, verdict="do not reject")
    d = t.to_dict()
    assert "mc_error" not in d and d["scales_estimated"] == ["velocity"] and t["lam_v"]["value"] == 2.1
    assert "verdict" in t and t.get("chi2_size") is None
    assert dict(t) == d and len(t) == len(d) and list(t) == list(d) and dict(t.items()) == d
    c = Cutoff(constraints=3, weight=1.0, margin=0.01, active=(), unreconciled=())
    assert "scale_bracket" not in c.to_dict() and c["constraints"] == 3


def test_error_rules_tables_and_settings_read_like_their_json():
    one = ErrorRule("column v_err", absolute_sigma=True)
    assert one.to_dict() == {"rule": "column v_err", "absolute_sigma": True}
    per = ErrorRule("no v_err column", absolute_sigma=False, relative=0.05, floor=(0.1, 0.2), scale_range=(0.9, 1.3))
    d = per.to_dict()  # one scale per profile: "scale" is written as null beside the range
    assert d["scale"] is None and d["floor"] == [0.1, 0.2] and per["relative"] == 0.05 and "refine" not in per
    t = TableSummary(kind="couette_velocity", files=("v.csv",), n_rows=3, n_profiles=1, comment_lines=0,
                     notes=(), errors=per)
    assert json.loads(json.dumps(granjax.scene._result.jsonable(t)))["errors"]["scale_range"] == [0.9, 1.3]
    assert "stopped_runs" not in t and t.get("stopped_runs", []) == []
    s = Settings(units={"length": "mm"})
    assert s.to_dict() == {"units": {"length": "mm"}, "fidelity_requested": None, "fidelity": None,
                           "fidelity_reason": None}
