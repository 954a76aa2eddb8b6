"""The smoke dataflow's operators, driven without a network."""

from operators.detection_sink import DetectionSink, DetectionSinkSettings
from relay import messages as m
from relay.fakebus import OperatorHarness
from relay.keys import Keys

K = Keys()


def det(seq):
    return m.Detection("smoke", seq, 0, seen=True, bbox=(0, 0, 2, 2), center=(1, 1), score=1)


def test_sink_finishes_on_the_last_frame():
    h = OperatorHarness(DetectionSink(DetectionSinkSettings(cam="smoke", last_seq=3)))
    for seq in range(3):
        h.send(K.detection("smoke"), det(seq))
    assert h.stop_code is None
    h.send(K.detection("smoke"), det(3))
    assert h.stop_code == 0


def test_sink_fails_when_too_few_frames_arrived():
    h = OperatorHarness(DetectionSink(DetectionSinkSettings(cam="smoke", last_seq=9,
                                                            min_fraction=0.5)))
    h.send(K.detection("smoke"), det(9))
    assert h.stop_code == 1


def test_sink_stops_even_if_its_report_cannot_be_written(tmp_path):
    settings = DetectionSinkSettings(cam="smoke", last_seq=0,
                                     report=str(tmp_path / "missing" / "report.json"))
    h = OperatorHarness(DetectionSink(settings))
    h.send(K.detection("smoke"), det(0))
    assert h.stop_code == 1
