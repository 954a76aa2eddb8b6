"""benchmarks/plot_paths.py: an experiment's traversals drawn on the floor plan."""

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np

from relay.experiment import Destination, ExperimentResult, TraversalRecord, thin_path

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "plot_paths.py"
_spec = importlib.util.spec_from_file_location("plot_paths", _PATH)
plot_paths = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(plot_paths)

# two_rooms' living room: from (1.5, 1.0) along the floor to (4.5, 1.0), then to (4.5, 3.0)
A, B = (1.5, 1.0), (4.5, 3.0)


def result_file(tmp_path, path) -> Path:
    dests = [Destination(0, "A", 100.0, 200.0, A), Destination(1, "B", 300.0, 200.0, B)]
    recs = [TraversalRecord(1, 0, "A", "B", "succeeded", 12.0, final_error_px=1.0,
                            path=path, human_path_m=3.6),
            TraversalRecord(1, 1, "B", "A", "succeeded", 12.0, final_error_px=1.0)]
    out = tmp_path / "result.json"
    ExperimentResult(dests, 1, recs, [10.0, 10.0]).write(json_path=out)
    return out


def test_each_traversal_with_a_path_is_drawn_in_red_over_the_plan(tmp_path, capsys):
    path = thin_path([(1.5 + 0.01 * i, 1.0) for i in range(301)]
                     + [(4.5, 1.0 + 0.01 * i) for i in range(201)])
    out = tmp_path / "png"
    assert plot_paths.main([str(result_file(tmp_path, path)), "--out", str(out),
                            "--scenario", "two_rooms"]) == 0
    assert [p.name for p in out.iterdir()] == ["r1_0_A_B.png"]  # B->A has no path
    img = cv2.imread(str(out / "r1_0_A_B.png"))
    red = (img[:, :, 2] > 180) & (img[:, :, 1] < 80) & (img[:, :, 0] < 80)
    ys, xs = np.nonzero(red)
    # The red line spans the path's 3 m across and 2 m up at 60 px per metre.
    assert 170 <= xs.max() - xs.min() <= 190 and 110 <= ys.max() - ys.min() <= 130
    # 5 m, less the few mm the 2 cm thinning cuts off the corner
    assert "true path 4.99 m vs the human's 3.60 m" in capsys.readouterr().out


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    not_json = tmp_path / "x.json"
    not_json.write_text("{")
    assert plot_paths.main([str(not_json), "--out", str(tmp_path / "o")]) == 2
    other = tmp_path / "y.json"
    other.write_text(json.dumps({"format": "something else"}))
    assert plot_paths.main([str(other), "--out", str(tmp_path / "o")]) == 2
    no_paths = result_file(tmp_path, ())
    assert plot_paths.main([str(no_paths), "--out", str(tmp_path / "o"),
                            "--scenario", "two_rooms"]) == 1
    err = capsys.readouterr().err
    assert "cannot read" in err and "not an experiment's result" in err and "no record" in err
