"""`vservo bench`: every row timed on the same recorded states, in the documented JSON shape."""

from __future__ import annotations

import json

import pytest

from vservo.bench import DEFAULT_BENCH_PROBLEM, record_states, time_controllers
from vservo.cli import main
from vservo.problem import load_problem


def test_bench_json_shape(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--steps", "15", "--controllers", "ibvs,qp,pbvs", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["problem"] == "panda-bench" and out["states"] == 15
    assert set(out["controllers"]) == {"ibvs", "qp", "pbvs"}
    for row in out["controllers"].values():
        assert row["steps"] == 15 and 0 < row["median_us"] <= row["p99_us"]
    assert out["controllers"]["ibvs"]["ratio_to_ibvs"] == pytest.approx(1.0)


def test_a_failing_row_reports_its_error_and_the_others_still_run() -> None:
    problem = load_problem(DEFAULT_BENCH_PROBLEM)
    states = record_states(problem, 10)
    rows = time_controllers(problem, {"ibvs": ("ibvs", {}), "broken": ("qp", {"solver": "no-such-solver"})},
                            states, block=4)
    assert rows["ibvs"]["steps"] == 10
    assert "error" in rows["broken"] and "no-such-solver" in rows["broken"]["error"]


def test_bench_params_apply_to_every_row_of_a_controller(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--steps", "4", "--controllers", "ibvs,mpc,mpc-rti", "--param", "mpc.horizon=3",
                 "--param", "mpc.compile=false", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["params"] == {"mpc": {"horizon": 3, "compile": False}}
    assert set(out["controllers"]) == {"ibvs", "mpc", "mpc-rti"}
    assert all(r["steps"] == 4 for r in out["controllers"].values())


def test_bench_horizons_prints_the_scaling_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--steps", "3", "--horizons", "2,4", "--controllers", "mpc-rti",
                 "--param", "mpc.compile=false", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["horizons"] == [2, 4]
    assert set(out["controllers"]) == {"ibvs", "mpc-rti@2", "mpc-rti@4"}
    assert out["controllers"]["mpc-rti@2"]["ratio_to_first_horizon"] == pytest.approx(1.0)
    assert out["controllers"]["mpc-rti@4"]["ratio_to_first_horizon"] > 0
    assert main(["bench", "--steps", "3", "--horizons", "2,4", "--controllers", "mpc-rti",
                 "--param", "mpc.compile=false"]) == 0
    assert "x h2" in capsys.readouterr().out


@pytest.mark.parametrize("args", [["--param", "nosuch.gain=1"], ["--param", "mpc"], ["--horizons", "10,x"],
                                  ["--horizons", "0"]])
def test_bad_bench_arguments_exit_2(args: list[str]) -> None:
    assert main(["bench", "--steps", "2", "--controllers", "ibvs", *args]) == 2


def test_bench_perception_rows_appear_next_to_the_controller_rows(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("cv2")
    assert main(["bench", "--steps", "4", "--controllers", "ibvs", "--perception", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["controllers"]) == {"ibvs"} and out["controllers"]["ibvs"]["steps"] == 4  # shape unchanged
    rows = out["perception"]
    assert [r["detector"] for r in rows] == ["aruco", "corners", "dots"]
    for r in rows:
        assert r["image"] == "640x480" and r["frames"] == 4
        for part in ("render", "detect", "total"):
            assert 0 < r[part]["median_us"] <= r[part]["p99_us"]
        assert r["total"]["median_us"] >= r["render"]["median_us"]
    assert main(["bench", "--steps", "4", "--controllers", "ibvs", "--perception"]) == 0
    text = capsys.readouterr().out
    assert "perception on rotz-90-rendered" in text and "640x480" in text and "aruco" in text


def test_bench_without_perception_has_no_perception_rows(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--steps", "3", "--controllers", "ibvs", "--json"]) == 0
    assert "perception" not in json.loads(capsys.readouterr().out)


def test_closed_loop_cost_interleaves_ideal_and_each_rendered_sensor() -> None:
    from vservo.perception import RenderedSensor
    from vservo.perception_bench import closed_loop_cost

    made: list[str] = []

    def fresh(problem):  # a second rendered kind: the sensor without its noise bank
        made.append(problem.perception.mode)
        return RenderedSensor(problem, noise_bank=False)

    cost = closed_loop_cost(repeat=2, sensors={"bank": None, "fresh": fresh})
    assert made == ["rendered", "rendered"]  # built once per repetition, for a rendered problem
    assert set(cost["ms_per_step"]) == {"ideal", "bank", "fresh"} and set(cost["ratio"]) == {"bank", "fresh"}
    for kind, runs in cost["runs"].items():
        assert len(runs) == 2 and all(r["status"] == "converged" and r["steps"] > 10 for r in runs), kind
    ideal = [r["ms_per_step"] for r in cost["runs"]["ideal"]]
    for kind in ("bank", "fresh"):  # the median of the per-repetition ratios (of two: their mean)
        ratios = [r["ms_per_step"] / i for r, i in zip(cost["runs"][kind], ideal, strict=True)]
        assert abs(cost["ratio"][kind] - sum(ratios) / 2) < 1e-9 * cost["ratio"][kind]


def test_closed_loop_cost_times_the_detector_asked_for() -> None:
    from vservo.perception_bench import closed_loop_cost, detector_overrides

    cost = closed_loop_cost(repeat=1, overrides=detector_overrides("dots"))
    assert cost["detector"] == "dots" and cost["runs"]["rendered"][0]["status"] == "converged"
    with pytest.raises(ValueError, match="detector: expected one of aruco, corners, dots"):
        detector_overrides("blobs")
