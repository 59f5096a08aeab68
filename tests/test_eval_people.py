"""The human-likeness metrics: curvature of the pen path, leave-one-writer-out scoring, the report section."""

from __future__ import annotations

import numpy as np

from runtime.curve import Curve
from trainer.evaluate import human
from trainer.evaluate.order import nearest, pen_path, strokes_from_trajectory
from trainer.evaluate.report_people import section


def _ring(n: int, r: float = 8.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n + 1)
    return np.c_[14 + r * np.cos(t), 14 + r * np.sin(t)]


def test_a_polygon_turns_harder_than_a_round_curve_of_the_same_size() -> None:
    circle, pentagon = human.turning_rms([_ring(200)]), human.turning_rms([_ring(5)])
    assert circle < 15 < pentagon  # the circle turns ~11 deg per 1/16 of its size everywhere, the pentagon 72 at 5
    assert human.turning_rms([np.array([[0.0, 0.0], [10.0, 0.0]])]) == 0.0  # a straight stroke does not turn
    assert np.isnan(human.turning_rms([]))


def test_written_curvature_follows_the_curve_of_the_model() -> None:
    pts = np.c_[_ring(6), np.full(7, 2.0)]
    pts[0, 2] = 5.0  # the first point only places the brush
    poly = human.written_turning(pts[None], 4.0)["turning_rms_median"]
    round_ = human.written_turning(pts[None], 4.0, Curve("catmull-rom", 8))["turning_rms_median"]
    assert round_ < 0.6 * poly
    st = strokes_from_trajectory(pts, 4.0, Curve("catmull-rom", 8))
    assert len(st) == 1 and len(st[0]) == 6 * 8 + 1  # one stroke, 8 sub-chords per segment


def test_leave_one_writer_out_excludes_the_writer_itself() -> None:
    rng = np.random.default_rng(0)
    paths = np.stack([pen_path([np.cumsum(rng.normal(0, 1, (20, 2)), 0)]) for _ in range(12)])
    f_all, _, s_all = nearest(paths, paths)
    writers = np.repeat(np.arange(4), 3)
    f_lowo, _, s_lowo = nearest(paths, paths, exclude=writers[:, None] == writers[None, :])
    assert np.all(f_lowo > f_all) and np.all(s_lowo >= 0)


def test_the_people_section_states_each_goal_from_the_numbers() -> None:
    def digit(rec, var, turn):
        return {"recognisability": rec, "recognisability_pen": rec, "diversity": {"variance": var},
                "quality": {"fid": 30.0},
                "curvature": {"turning_rms_median": turn, "humans": {"turning_rms_median": 12.0}},
                "order": {"human_direction": 1.0, "start_error": 0.05, "dtw": 0.02, "stroke_agreement": 1.0,
                          "writers": {"start_error": 0.09, "dtw": 0.027}}}
    res = {"digits": {"0": digit(0.99, 0.05, 11.0), "3": digit(0.9, 0.02, 20.0)},
           "baseline": {d: {"diversity": {"variance": 0.06}, "quality": {"fid": 12.0}} for d in ("0", "3")},
           "gan_train": {"accuracy": 0.8}, "gan_train_real": {"accuracy": 0.91}}
    text = "\n".join(section(res))
    assert "Recognisability >= 97% (both classifiers): not met on digits [3]" in text
    assert "Variance >= 0.8x real: not met on digits [3]" in text
    assert "Curvature within 25% of the writers': not met on digits [3]" in text
    assert "FID <= 3x real: met on every digit" in text and "ours 80.0%" in text and "91.0%" in text


def test_only_a_watchdog_trip_is_retried_in_the_hil_evaluation() -> None:
    from firmware_proto.control_table import StatusWord
    from runtime.arm import DeviceFault
    from trainer.evaluate.hil import _watchdog_trip

    assert _watchdog_trip(DeviceFault("device fault: watchdog", {"status_word": int(StatusWord.WATCHDOG)}))
    assert not _watchdog_trip(DeviceFault("device fault: e-stop latched", {"status_word": int(StatusWord.ESTOP)}))
    assert not _watchdog_trip(RuntimeError("watchdog"))
