"""Camera-info service: stored masks served as CameraInfo, errors per camera, and the
controller getting its mask from the queryable."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest
from support import Signal, eventually

from operators.camera_info import CameraInfoService, CameraInfoSettings, QueryError
from operators.controller import Controller, ControllerOperatorSettings
from relay import messages as m
from relay.drivable import decode_mask_png, encode_mask_png, load_mask, save_mask
from relay.fakebus import OperatorHarness
from relay.keys import Keys
from relay.runtime import Runner

K = Keys()


def room_mask(h: int = 120, w: int = 160) -> np.ndarray:
    mask = np.zeros((h, w), np.uint8)
    mask[10:h - 10, 10:w - 10] = 255
    return mask


@pytest.fixture
def mask_dir(tmp_path):
    save_mask(tmp_path / "3.png", room_mask(), {"cam": "3", "prompt": [80, 60],
                                                "backend": "region"})
    save_mask(tmp_path / "4.png", room_mask(), {"cam": "4", "prompt": [80, 60],
                                                "backend": "region"})
    (tmp_path / "4.png").write_bytes(b"not a png")  # corrupt: camera 4 only
    save_mask(tmp_path / "5.png", room_mask(), {"cam": "6", "prompt": [1, 2],
                                                "backend": "region"})  # wrong camera
    (tmp_path / "not a camera!.png").write_bytes(b"")  # not a valid camera id: ignored
    return tmp_path


def service(mask_dir) -> tuple[CameraInfoService, OperatorHarness]:
    op = CameraInfoService(CameraInfoSettings(mask_dir=str(mask_dir), detector_version="d1"))
    return op, OperatorHarness(op)


def test_serves_a_stored_mask_as_camera_info(mask_dir):
    op, h = service(mask_dir)
    [(key, payload)] = op.answer(K.info("3"))
    assert key == K.info("3")
    info = m.decode(payload, m.CameraInfo)
    assert (info.cam, info.width, info.height) == ("3", 160, 120)
    assert info.prompt == (80.0, 60.0) and info.detector_version == "d1"
    assert np.array_equal(decode_mask_png(info.drivable_png), room_mask())
    # The harness path answers the same through the runner's queryable.
    [(key, info2)] = h.ask(K.info("3"))
    assert m.decode(info2, m.CameraInfo) == info


def test_wildcard_serves_every_good_camera_only(mask_dir):
    op, _ = service(mask_dir)
    assert [k for k, _ in op.answer(K.info("*"))] == [K.info("3")]


@pytest.mark.parametrize(("cam", "text"), [
    ("4", "corrupt"), ("5", "is for camera '6'"), ("9", "unknown camera"),
])
def test_bad_or_unknown_camera_gets_a_clear_error(mask_dir, cam, text):
    op, _ = service(mask_dir)
    with pytest.raises(QueryError, match=text):
        op.answer(K.info(cam))


def test_rescan_picks_up_new_changed_and_removed_masks(mask_dir):
    op, h = service(mask_dir)
    save_mask(mask_dir / "7.png", room_mask(60, 80), {"cam": "7", "prompt": [40, 30]})
    changed = room_mask()
    changed[:, :80] = 0
    save_mask(mask_dir / "3.png", changed, {"cam": "3", "prompt": [120, 60]})
    st = os.stat(mask_dir / "3.png")  # make the change visible on coarse-mtime filesystems
    os.utime(mask_dir / "3.png", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    h.tick("rescan")
    info7 = m.decode(op.answer(K.info("7"))[0][1], m.CameraInfo)
    assert (info7.width, info7.height) == (80, 60)
    info3 = m.decode(op.answer(K.info("3"))[0][1], m.CameraInfo)
    assert np.array_equal(decode_mask_png(info3.drivable_png), changed)
    (mask_dir / "7.png").unlink()
    h.tick("rescan")
    with pytest.raises(QueryError, match="unknown camera"):
        op.answer(K.info("7"))


def test_published_camera_info_is_stored_and_served(tmp_path):
    op, h = service(tmp_path / "masks")  # the directory does not exist yet
    mask = room_mask(60, 80)
    info = m.CameraInfo("8", 80, 60, prompt=(40.0, 30.0), drivable_png=encode_mask_png(mask))
    h.send(K.info("8"), info)
    loaded, meta = load_mask(tmp_path / "masks" / "8.png")
    assert np.array_equal(loaded, mask) and meta["prompt"] == [40.0, 30.0]
    served = m.decode(op.answer(K.info("8"))[0][1], m.CameraInfo)
    assert np.array_equal(decode_mask_png(served.drivable_png), mask)
    # On the wrong key, or with a mask of another size: counted, nothing stored.
    h.send(K.info("9"), m.CameraInfo("8", 80, 60, drivable_png=encode_mask_png(mask)))
    h.send(K.info("9"), m.CameraInfo("9", 81, 60, drivable_png=encode_mask_png(mask)))
    assert h.ctx.stats.total("handler_errors") == 2
    assert not (tmp_path / "masks" / "9.png").exists()


def test_missing_directory_serves_nothing_but_runs(tmp_path):
    op, _ = service(tmp_path / "absent")
    with pytest.raises(QueryError, match="cameras served: none"):
        op.answer(K.info("3"))


def test_settings_are_validated():
    with pytest.raises(ValueError, match="rescan_period_s"):
        CameraInfoSettings(rescan_period_s=0)
    with pytest.raises(ValueError, match="masks_from"):
        ControllerOperatorSettings(cam=("3",), masks_from="web")


def test_controller_without_bus_or_mask_fails_the_goal_clearly(tmp_path):
    op = Controller(ControllerOperatorSettings(cam=("3",), mask_dir=str(tmp_path / "none"),
                                               masks_from="query"))
    h = OperatorHarness(op)
    [(_key, status)] = h.send(K.goal("tb2"), m.Goal("tb2", "3", 80, 60, "g", stamp_ns=1))
    assert status.state == "failed" and "no network to query" in status.detail


@pytest.mark.integration
def test_controller_takes_its_mask_from_the_queryable(make_bus, mask_dir, tmp_path):
    info_runner = Runner(CameraInfoService(CameraInfoSettings(mask_dir=str(mask_dir))),
                         make_bus(), keys=K, ident="ci", install_signals=False)
    threads = [threading.Thread(target=info_runner.run, daemon=True)]
    threads[0].start()
    client = make_bus()
    ctrl_runner = None
    try:
        assert info_runner.started.wait(10)
        # The queryable reaches the router asynchronously: wait until a query gets it.
        [(_k, payload)] = eventually(lambda: client.query(K.info("3"), timeout_s=1.0))
        assert m.decode(payload, m.CameraInfo).cam == "3"
        assert client.query(K.info("9"), timeout_s=1.0) == []  # error reply, no value
        statuses: list[m.Status] = []
        got = Signal()

        def on_status(_key, payload):
            statuses.append(m.decode(payload, m.Status))
            got.update()

        client.subscribe(K.status("tb2"), on_status)
        ctrl = Controller(ControllerOperatorSettings(
            robot="tb2", cam=("3", "4"), mask_dir=str(tmp_path / "no-such-dir")))
        ctrl_runner = Runner(ctrl, make_bus(), keys=K, ident="ct", install_signals=False)
        threads.append(threading.Thread(target=ctrl_runner.run, daemon=True))
        threads[1].start()
        assert ctrl_runner.started.wait(10)
        assert ctrl.cams["3"].mask is not None  # loaded at setup from the queryable
        assert np.array_equal(ctrl.cams["3"].mask, room_mask())
        assert ctrl.cams["4"].mask is None  # its stored mask is corrupt: this camera only
        assert client.wait_for_subscribers(K.goal("tb2"), 10)
        client.publish(K.goal("tb2"), m.encode(m.Goal("tb2", "3", 80, 60, "g3", stamp_ns=1)),
                       latest_only=False)
        client.publish(K.goal("tb2"), m.encode(m.Goal("tb2", "4", 80, 60, "g4", stamp_ns=2)),
                       latest_only=False)
        assert got.wait(lambda: len(statuses) >= 2)
        assert (statuses[0].goal_id, statuses[0].state) == ("g3", "driving")
        assert (statuses[1].goal_id, statuses[1].state) == ("g4", "failed")
        assert "no CameraInfo reply" in statuses[1].detail
    finally:
        for runner in (info_runner, ctrl_runner):
            if runner is not None:
                runner.request_stop()
        for t in threads:
            t.join(10)
            assert not t.is_alive()
