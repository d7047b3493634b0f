"""The input channel: every kind of bad frame is dropped and counted (never raised), floods are
rate-limited, ``latest()`` is the newest valid sample; the device → action maps; the websocket
endpoint through a real uvicorn server."""

from __future__ import annotations

import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from app.input.channel import KEYBOARD_KEYS, InputChannel, InputMessage, keyboard_buttons
from app.input.mapping import BrowserInput, action_for, arm_action, car_action, held_bits
from app.input.websocket import input_router

STATIC = Path(__file__).resolve().parents[1] / "app" / "static"
WAIT_S = 20.0


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def frame(seq: Any = 0, **overrides: Any) -> str:
    msg: dict[str, Any] = {
        "seq": seq,
        "t": 1000.0 + (seq if isinstance(seq, int) else 0),
        "axes": [0.1, -0.2],
        "buttons": [False, 0.5],
        "device": "gamepad",
    }
    msg.update(overrides)
    return json.dumps(msg)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def chan(clock: FakeClock) -> InputChannel:
    return InputChannel(clock=clock)


def test_valid_frame_becomes_latest(chan: InputChannel) -> None:
    assert chan.latest() is None
    conn = chan.connect()
    assert chan.submit(frame(0), conn) is None
    s = chan.latest()
    assert s is not None and s.seq == 0 and s.axes == (0.1, -0.2) and s.buttons == (0.0, 0.5)
    assert s.device == "gamepad" and s.t == 1000.0
    assert chan.stats().received == 1


BAD_VALIDATION = [
    '{"seq": 1, "t": NaN, "axes": [], "buttons": [], "device": "gamepad"}',
    '{"seq": 1, "t": 1, "axes": [Infinity], "buttons": [], "device": "gamepad"}',
    '{"seq": 1, "t": 1e999, "axes": [], "buttons": [], "device": "gamepad"}',
    '{"seq": 1, "t": 1, "axes": [-Infinity], "buttons": [], "device": "gamepad"}',
    frame("1"),
    frame(1.0),
    frame(True),
    frame(-1),
    frame(1, t="now"),
    frame(1, axes=["0.5"]),
    frame(1, axes=[1.5]),
    frame(1, axes=[0.0] * 17),
    frame(1, buttons=[0.0] * 33),
    frame(1, buttons=["pressed"]),
    frame(1, buttons=[2.0]),
    frame(1, device="joystick"),
    frame(1, extra=1),
    json.dumps({"seq": 1, "t": 1.0, "axes": [], "buttons": []}),  # no device
    "[1, 2, 3]",
    "42",
]


@pytest.mark.parametrize("bad", BAD_VALIDATION)
def test_bad_frames_are_dropped_as_validation(chan: InputChannel, bad: str) -> None:
    conn = chan.connect()
    assert chan.submit(frame(0), conn) is None
    assert chan.submit(bad, conn) == "validation"
    st = chan.stats()
    assert st.dropped["validation"] == 1 and st.received == 1 and st.frames == 2
    assert chan.latest().seq == 0  # the earlier valid sample is still the latest
    assert st.last_error.startswith("validation")


@pytest.mark.parametrize("bad", ["{", "not json", b"\xff\xfe", "", None, "[" * 3000 + "]" * 1000])
def test_invalid_json_is_dropped(chan: InputChannel, bad: Any) -> None:
    assert chan.submit(bad, chan.connect()) in ("invalid_json", "oversize")
    st = chan.stats()
    assert st.received == 0 and st.dropped["invalid_json"] + st.dropped["oversize"] == 1


def test_oversize_is_dropped_before_parsing(chan: InputChannel) -> None:
    big = frame(0, device="gamepad", pad="x" * 5000)
    assert chan.submit(big, chan.connect()) == "oversize"
    assert chan.submit(big.encode(), chan.connect()) == "oversize"
    assert chan.submit("é" * 2100, chan.connect()) == "oversize"  # > 4096 bytes in UTF-8
    assert chan.stats().dropped["oversize"] == 3 and chan.stats().dropped["validation"] == 0


def test_sequence_order_and_gaps(chan: InputChannel) -> None:
    conn = chan.connect()
    for seq in (0, 1, 2, 5, 6):
        assert chan.submit(frame(seq), conn) is None
    assert chan.submit(frame(6), conn) == "out_of_order"  # duplicate
    assert chan.submit(frame(3), conn) == "out_of_order"  # late
    st = chan.stats()
    assert st.gaps == 2 and st.gap_events == 1 and st.dropped["out_of_order"] == 2
    assert chan.latest().seq == 6
    # a new connection (page reload) starts its own sequence
    conn2 = chan.connect()
    assert chan.submit(frame(0, axes=[0.9]), conn2) is None
    assert chan.latest().axes == (0.9,)
    assert chan.stats().connections == 2
    chan.disconnect(conn)
    chan.disconnect(conn)
    assert chan.connections == 1


def test_rate_limit_token_bucket(clock: FakeClock) -> None:
    chan = InputChannel(rate_hz=100.0, burst=10, clock=clock)
    conn = chan.connect()
    results = [chan.submit(frame(i), conn) for i in range(25)]  # all at one instant
    assert results.count(None) == 10 and results.count("rate_limit") == 15
    clock.t += 0.0501  # refills 5 tokens (and a bit)
    results = [chan.submit(frame(100 + i), conn) for i in range(8)]
    assert results.count(None) == 5 and results.count("rate_limit") == 3
    st = chan.stats()
    assert st.received == 15 and st.dropped["rate_limit"] == 18 and st.frames == 33


def test_latest_max_age_and_rate(clock: FakeClock, chan: InputChannel) -> None:
    conn = chan.connect()
    for i in range(50):
        chan.submit(frame(i), conn)
        clock.t += 0.01  # 100 Hz
    assert chan.stats().rate_hz == pytest.approx(100.0, abs=1.0)
    assert chan.latest(max_age_s=0.05) is not None
    clock.t += 1.0
    assert chan.latest(max_age_s=0.05) is None and chan.latest() is not None
    assert chan.stats().rate_hz == 0.0
    chan.clear()
    assert chan.latest() is None
    assert [x.seq for x in chan.recent()][-3:] == [47, 48, 49]
    small = InputChannel(history=3, clock=clock)
    c = small.connect()
    for i in range(5):
        small.submit(frame(i), c)
    assert [x.seq for x in small.recent()] == [2, 3, 4]


def test_channel_arguments_are_checked() -> None:
    for kwargs in ({"rate_hz": 0}, {"burst": 0}, {"max_bytes": 1}, {"rate_window_s": 0}):
        with pytest.raises(ValueError):
            InputChannel(**kwargs)


def test_model_is_strict() -> None:
    m = InputMessage.model_validate_json(frame(3, buttons=[True, 0.25, 1]))
    assert m.buttons == [True, 0.25, 1.0]
    assert InputMessage.model_config["extra"] == "forbid"


# ----------------------------------------------------------------------------- action maps
def sample(device: str, axes: list[float] | None = None, buttons: list[Any] | None = None) -> Any:
    chan = InputChannel()
    conn = chan.connect()
    assert (
        chan.submit(frame(0, device=device, axes=axes or [], buttons=buttons or []), conn) is None
    )
    return chan.latest()


def keys(*held: str) -> Any:
    return sample("keyboard", buttons=keyboard_buttons(held))


def test_keyboard_maps() -> None:
    np.testing.assert_array_equal(car_action(keys("KeyW")), [0.0, 1.0])
    np.testing.assert_array_equal(car_action(keys("ArrowDown", "KeyA")), [1.0, -1.0])
    np.testing.assert_array_equal(car_action(keys("KeyD", "ArrowRight")), [-1.0, 0.0])
    np.testing.assert_array_equal(arm_action(keys("KeyW", "KeyR", "Space")), [1, 0, 1, 0, 0, 0, 1])
    np.testing.assert_array_equal(
        arm_action(keys("KeyD", "KeyE", "ShiftRight")), [0, -1, 0, 0, 0, -1, -1]
    )
    np.testing.assert_array_equal(arm_action(keys("ArrowUp", "ArrowRight")), [0, 0, 0, 1, -1, 0, 0])
    with pytest.raises(ValueError, match="unknown key"):
        keyboard_buttons(["KeyZ"])


def test_arm_maps_turn_with_the_view() -> None:
    # the Panda view looks along +y: forward is +y, left is -x; yaw, z and gripper stay
    side = 90.0
    np.testing.assert_array_equal(arm_action(keys("KeyW"), side), [0, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(arm_action(keys("KeyA", "KeyR"), side), [-1, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(
        arm_action(keys("ArrowRight", "KeyQ", "Space"), side), [0, 0, 0, 0, 1, 1, 1]
    )
    np.testing.assert_array_equal(action_for(7, keys("KeyW"), side), [0, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(action_for(2, keys("KeyW"), side), [0, 1])  # the car: as is
    diagonal = arm_action(keys("KeyW"), 45.0)
    np.testing.assert_allclose(diagonal[:2], [np.sqrt(0.5), np.sqrt(0.5)])


def test_gamepad_maps() -> None:
    # left stick pushed right, right stick pushed up, RT half
    buttons = [0.0] * 17
    buttons[7] = 0.5
    s = sample("gamepad", axes=[1.0, 0.0, 0.0, -1.0], buttons=buttons)
    steer, throttle = car_action(s)
    assert steer == -1.0 and throttle == 1.0  # 1 + 0.5, clipped
    a = arm_action(s)
    assert a[1] == -1.0 and a[2] == 1.0 and a[6] == 0.5
    # inside the deadzone: nothing
    np.testing.assert_array_equal(car_action(sample("gamepad", axes=[0.05, 0, 0, -0.1])), [0, 0])


def test_spacemouse_maps() -> None:
    # push the cap forward (HID y toward the user is +) and twist it left (rz about down is -)
    s = sample("spacemouse", axes=[0.0, -0.8, 0.0, 0.0, 0.0, -0.5], buttons=[True, False])
    a = arm_action(s)
    assert a[0] > 0.7 and a[5] > 0.4 and a[6] == 1.0 and a[1] == 0.0
    assert car_action(s)[1] > 0.7


def test_maps_of_nothing_and_bad_dims() -> None:
    np.testing.assert_array_equal(action_for(2, None), np.zeros(2))
    np.testing.assert_array_equal(action_for(7, None), np.zeros(7))
    with pytest.raises(ValueError, match="3-D"):
        action_for(3, None)
    assert held_bits(keys("KeyW", "KeyS")) == 0b101


def test_browser_input_feeds_the_runner(clock: FakeClock, chan: InputChannel) -> None:
    from study.runner import InputSample as RunnerSample

    src = BrowserInput(chan, 2, max_age_s=0.5, grace_s=3.0)
    src.begin(None, np.zeros(6))
    assert src.connected()  # within the grace period
    conn = chan.connect()
    chan.submit(frame(0, device="keyboard", axes=[], buttons=keyboard_buttons(["KeyW"])), conn)
    out = src.latest(np.zeros(6))
    assert isinstance(out, RunnerSample) and out.seq == 0
    np.testing.assert_array_equal(out.action, [0.0, 1.0])
    clock.t += 1.0  # stale input → no action
    np.testing.assert_array_equal(src.latest(np.zeros(6)).action, [0.0, 0.0])
    chan.disconnect(conn)
    assert src.connected()
    clock.t += 5.0
    assert not src.connected()


def test_browser_input_maps_the_arm_for_the_view_heading(chan: InputChannel) -> None:
    src = BrowserInput(chan, 7, heading_deg=90.0)
    src.begin(None, np.zeros(3))
    conn = chan.connect()
    chan.submit(frame(0, device="keyboard", axes=[], buttons=keyboard_buttons(["KeyW"])), conn)
    np.testing.assert_array_equal(src.latest(np.zeros(3)).action, [0, 1, 0, 0, 0, 0, 0])


def test_keyboard_keys_match_input_js() -> None:
    js = (STATIC / "input.js").read_text()
    block = re.search(r"const KEYBOARD_KEYS = \[(.*?)\];", js, re.S)
    assert block, "KEYBOARD_KEYS not found in input.js"
    assert tuple(re.findall(r'"([A-Za-z]+)"', block.group(1))) == KEYBOARD_KEYS


# ----------------------------------------------------------------------------- websocket
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[str, dict[str, InputChannel]]]:
    channels = {"tok": InputChannel(rate_hz=50.0, burst=10)}
    app = FastAPI()
    app.include_router(input_router(lambda t: channels.get(t)))
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    deadline = time.monotonic() + WAIT_S
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    yield f"ws://127.0.0.1:{port}", channels
    server.should_exit = True
    th.join(10)


def test_websocket_drops_and_counts_but_stays_open(
    served: tuple[str, dict[str, InputChannel]],
) -> None:
    url, channels = served
    chan = channels["tok"]
    with connect(url + "/input/tok") as ws:
        ws.send(frame(0))
        ack = json.loads(ws.recv(timeout=WAIT_S))  # the first accepted frame is acknowledged
        assert ack["type"] == "stats" and ack["seq"] == 0 and ack["received"] >= 1
        ws.send("x" * 5000)
        ws.send(b"{not json")
        ws.send(frame(1, axes=[float("nan")]))
        ws.send(frame(2, sneaky=True))
        ws.send(frame(0))  # out of order
        n_flood = 400
        for i in range(n_flood):
            ws.send(frame(10 + i))
        ws.send(json.dumps({"probe": 1}))
        deadline = time.monotonic() + WAIT_S
        while chan.stats().frames < 6 + n_flood + 1 and time.monotonic() < deadline:
            time.sleep(0.02)
    st = chan.stats()
    assert st.frames == 6 + n_flood + 1
    d = st.dropped
    assert d["oversize"] == 1 and d["invalid_json"] == 1 and d["out_of_order"] == 1
    assert d["rate_limit"] > 0, "a 400-frame burst must hit a 50/s, burst-10 bucket"
    assert st.received + sum(d.values()) == st.frames
    assert st.received >= 2 and chan.latest().seq >= 10
    deadline = time.monotonic() + WAIT_S
    while chan.connections and time.monotonic() < deadline:
        time.sleep(0.02)
    assert chan.connections == 0


def test_websocket_unknown_token_is_refused(served: tuple[str, dict[str, InputChannel]]) -> None:
    url, _ = served
    with pytest.raises(InvalidStatus) as exc:
        connect(url + "/input/nope")
    assert exc.value.response.status_code == 403


def test_input_router_path_must_have_token() -> None:
    with pytest.raises(ValueError, match="token"):
        input_router(lambda t: None, path="/input")
