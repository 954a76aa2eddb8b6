"""benchmarks/eval_margin.py: the planning region scored against the centre region."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from relay.drivable import RobotWidth, save_mask

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "eval_margin.py"
_spec = importlib.util.spec_from_file_location("eval_margin", _PATH)
eval_margin = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(eval_margin)


def test_score_counts_missed_and_beyond_with_their_distance():
    truth = np.zeros((40, 60), np.uint8)
    truth[10:30, 10:50] = 255  # 20 x 40 = 800 px
    region = np.zeros_like(truth)
    region[10:30, 20:55] = 255  # misses columns 10-19, reaches 5 columns beyond
    s = eval_margin.score(region, truth)
    assert s["missed"] == pytest.approx(200 / 800)
    assert s["beyond"] == 20 * 5
    assert 4.0 <= s["beyond_max"] <= 5.5 and s["beyond_p99"] <= s["beyond_max"]
    # Counted only where asked: the right-hand part left out, nothing is beyond.
    where = np.zeros(truth.shape, bool)
    where[:, :50] = True
    s = eval_margin.score(region, truth, where)
    assert s["beyond"] == 0 and s["beyond_max"] == 0.0
    assert s["missed"] == pytest.approx(200 / 800)


def test_in_view_keeps_a_half_width_from_the_border():
    inside = eval_margin.in_view((100, 200), RobotWidth(10.0, 0.0))
    assert inside[50, 10] and not inside[50, 9] and not inside[50, 190]
    assert not inside[9, 100] and inside[89, 100] and not inside[90, 100]
    assert eval_margin.in_view((5, 5), None).all()


def test_planning_region_is_the_controllers_erosion():
    mask = np.zeros((60, 80), np.uint8)
    mask[10:50, 10:70] = 255
    width = RobotWidth(4.0, 0.0)
    assert (eval_margin.planning_region(mask, width, 0.0, 3.0) == (mask > 0)).all()
    half = eval_margin.planning_region(mask, width, 0.5, 3.0)  # 2 + 3 px
    full = eval_margin.planning_region(mask, width, 1.0, 3.0)  # 4 + 3 px
    assert full.sum() < half.sum() < (mask > 0).sum()
    # distance to the nearest non-mask pixel (column 9) >= margin
    assert half[30, 14] and not half[30, 13] and full[30, 16] and not full[30, 15]


def test_main_scores_every_camera_and_share(tmp_path, default_world, capsys):
    for cam in default_world.camera_ids:
        save_mask(tmp_path / f"{cam}.png", default_world.floor_mask(cam),
                  {"cam": cam, "prompt": [320, 400], "backend": "truth",
                   "robot_width": [4.0, 0.04]})
    assert eval_margin.main(["--masks", str(tmp_path), "--share", "0", "1"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.splitlines()[1:]]
    assert [r[0] for r in rows] == [c for c in default_world.camera_ids for _ in range(2)]
    for none, full in zip(rows[::2], rows[1::2], strict=True):
        # The visible floor lets the centre over walls' feet nowhere and beside them
        # everywhere: without a margin it reaches beyond, with the full width far less.
        assert int(none[3]) > int(full[3]) and float(none[2]) <= float(full[2])


def test_main_reports_a_missing_mask(tmp_path, capsys):
    assert eval_margin.main(["--masks", str(tmp_path)]) == 1
    assert "does not exist" in capsys.readouterr().err
