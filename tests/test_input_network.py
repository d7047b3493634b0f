"""The input channel's network quality (app/input/network.py): the server pings, the page's
pong gives the round trip and the clock offset, a malformed or unasked-for pong is dropped and
counted, late input frames are counted against the offset, and a trial's window gives the
stored columns; end to end over a real websocket (uvicorn)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import uvicorn
from fastapi import FastAPI
from websockets.sync.client import connect

from analysis.columns import NETWORK_COLUMNS
from app.input.channel import InputChannel
from app.input.network import MAX_OUTSTANDING, OFFSET_SAMPLES, PING_TIMEOUT_S
from app.input.websocket import input_router
from tests.harness import free_ports

WALL_S = 1_700_000_000.0  # the server's wall clock when the channel is made
MONO_S = 100.0
WAIT_S = 20.0


class FakeClock:
    def __init__(self) -> None:
        self.t = MONO_S

    def __call__(self) -> float:
        return self.t


def frame(seq: int, t: float) -> str:
    return json.dumps({"seq": seq, "t": t, "axes": [0.0], "buttons": [], "device": "gamepad"})


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def chan(clock: FakeClock) -> InputChannel:
    return InputChannel(clock=clock, wall_clock=lambda: WALL_S)


def server_ms(mono: float) -> float:
    """The server's wall clock in ms at monotonic ``mono`` (what the channel computes)."""
    return (WALL_S + mono - MONO_S) * 1000.0


def _ping(chan: InputChannel, conn: Any) -> int:
    msg = chan.ping(conn)
    assert msg is not None
    ping = json.loads(msg)
    assert set(ping) == {"type", "n"} and ping["type"] == "ping"
    return int(ping["n"])


def test_a_pong_gives_the_round_trip_and_the_clock_offset(
    chan: InputChannel, clock: FakeClock
) -> None:
    conn = chan.connect()
    n = _ping(chan, conn)
    assert chan.ping(conn) is None  # not due again before the interval
    sent = clock.t
    clock.t += 0.040  # a 40 ms round trip; the browser's clock is 250 ms ahead
    t_page = server_ms(sent) + 20.0 + 250.0
    assert chan.submit(json.dumps({"pong": n, "t": t_page}), conn) is None
    st = chan.stats()
    assert st.pongs == 1 and st.received == 0 and chan.latest() is None  # a pong is no input
    net = chan.network.recent(10.0)
    assert net.rtt_samples == 1
    assert net.rtt_p50_ms == pytest.approx(40.0) and net.rtt_p95_ms == pytest.approx(40.0)
    assert net.clock_offset_ms == pytest.approx(250.0, abs=0.1)
    clock.t += 0.5
    assert _ping(chan, conn) == n + 1  # due again after the interval


def test_malformed_and_unasked_pongs_are_dropped_and_counted(
    chan: InputChannel, clock: FakeClock
) -> None:
    conn = chan.connect()
    n = _ping(chan, conn)
    bad = [
        json.dumps({"pong": n, "t": "soon"}),  # wrong type
        json.dumps({"pong": n, "t": 1.0, "extra": 1}),  # unknown field
        json.dumps({"pong": -1, "t": 1.0}),  # out of range
        json.dumps({"pong": str(n), "t": 1.0}),  # no coercion
        '{"pong": 0, "t": NaN}',  # not finite
        json.dumps({"pong": n + 7, "t": 1.0}),  # never sent
    ]
    for text in bad:
        assert chan.submit(text, conn) == "validation", text
    assert chan.stats().dropped["validation"] == len(bad) and chan.stats().pongs == 0
    assert chan.submit(json.dumps({"pong": n, "t": 1.0}), conn) is None
    assert chan.submit(json.dumps({"pong": n, "t": 1.0}), conn) == "validation"  # answered
    assert chan.submit(json.dumps({"pong": n}), None) == "validation"  # outside a connection
    clock.t += 1.0
    late = _ping(chan, conn)
    clock.t += PING_TIMEOUT_S + 1.0
    assert chan.submit(json.dumps({"pong": late, "t": 1.0}), conn) == "validation"
    st = chan.stats()
    assert st.pongs == 1 and st.dropped["validation"] == len(bad) + 3
    assert "pong" in st.last_error
    assert chan.network.recent(60.0).rtt_samples == 1


def test_only_the_latest_pings_await_an_answer(chan: InputChannel, clock: FakeClock) -> None:
    conn = chan.connect()
    first = _ping(chan, conn)
    for _ in range(MAX_OUTSTANDING):
        clock.t += 0.5
        _ping(chan, conn)
    assert chan.submit(json.dumps({"pong": first, "t": 1.0}), conn) == "validation"


def test_the_offset_comes_from_the_least_delayed_exchange(
    chan: InputChannel, clock: FakeClock
) -> None:
    conn = chan.connect()
    for rtt_ms, offset in ((200.0, 900.0), (10.0, 100.0), (120.0, -300.0)):
        clock.t += 0.5
        n = _ping(chan, conn)
        sent = clock.t
        clock.t += rtt_ms / 1000.0
        t_page = server_ms(sent) + rtt_ms / 2 + offset
        assert chan.submit(json.dumps({"pong": n, "t": t_page}), conn) is None
    assert chan.network.recent(60.0).clock_offset_ms == pytest.approx(100.0, abs=0.1)
    assert OFFSET_SAMPLES >= 3


def test_a_trial_window_counts_messages_and_late_frames(
    chan: InputChannel, clock: FakeClock
) -> None:
    conn = chan.connect()
    chan.network.begin_window(late_after_ms=100.0)
    assert chan.submit(frame(0, 5.0), conn) is None  # before any pong: not classified
    n = _ping(chan, conn)
    sent = clock.t
    clock.t += 0.020
    offset = 1234.0  # the browser's clock minus the server's
    assert chan.submit(json.dumps({"pong": n, "t": server_ms(sent) + 10.0 + offset}), conn) is None
    # three frames: 30 ms, 99 ms and 160 ms between the page's stamp and the server's receipt
    for seq, delay_ms in ((1, 30.0), (2, 99.0), (3, 160.0)):
        clock.t += 0.25
        stamp = server_ms(clock.t) - delay_ms + offset
        assert chan.submit(frame(seq, stamp), conn) is None
    live = chan.network.window()
    assert live is not None and live.late_frames == 1 and live.input_frames == 4
    stats = chan.network.end_window()
    assert stats is not None and chan.network.window() is None
    assert chan.network.end_window() is None  # closed
    assert stats.late_frames == 1 and stats.input_frames == 4 and stats.rtt_samples == 1
    assert stats.seconds == pytest.approx(0.77) and stats.late_after_ms == 100.0
    assert stats.msgs_per_s == pytest.approx(4 / 0.77, abs=0.05)
    cols = stats.columns()
    assert tuple(cols) == NETWORK_COLUMNS
    assert cols["input_late_frames"] == 1 and cols["input_rtt_p50_ms"] == pytest.approx(20.0)
    with pytest.raises(ValueError):
        chan.network.begin_window(late_after_ms=0.0)


# ----------------------------------------------------------------------------- websocket
@pytest.fixture
def served() -> Iterator[tuple[str, InputChannel]]:
    chan = InputChannel()
    app = FastAPI()
    app.include_router(input_router(lambda t: chan if t == "tok" else None))
    (port,) = free_ports(1)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    deadline = time.monotonic() + WAIT_S
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    yield f"ws://127.0.0.1:{port}/input/tok", chan
    server.should_exit = True
    th.join(10)


def test_the_websocket_pings_and_times_the_pages_answers(
    served: tuple[str, InputChannel],
) -> None:
    url, chan = served
    pongs = 0
    acks: list[dict[str, Any]] = []
    with connect(url) as ws:
        seq = 0
        deadline = time.monotonic() + WAIT_S
        while pongs < 3 and time.monotonic() < deadline:
            ws.send(frame(seq, time.time() * 1000.0))
            seq += 1
            try:
                msg = json.loads(ws.recv(timeout=0.05))
            except TimeoutError:
                continue
            if msg["type"] == "ping":
                ws.send(json.dumps({"pong": msg["n"], "t": time.time() * 1000.0}))
                pongs += 1
            else:
                acks.append(msg)
        ws.send(json.dumps({"pong": 10_000, "t": 1.0}))  # never asked: dropped, socket stays
        ws.send(frame(seq, time.time() * 1000.0))
        deadline = time.monotonic() + WAIT_S
        while chan.stats().pongs < 3 or chan.stats().dropped["validation"] < 1:
            assert time.monotonic() < deadline, chan.stats()
            time.sleep(0.02)
        while not any(a.get("rtt_samples") for a in acks):
            assert time.monotonic() < deadline, acks[-1:]
            ws.send(frame(seq := seq + 1, time.time() * 1000.0))
            msg = json.loads(ws.recv(timeout=WAIT_S))
            if msg["type"] == "stats":
                acks.append(msg)
        while chan.stats().received < seq + 1:  # every frame sent is accepted
            assert time.monotonic() < deadline, chan.stats()
            time.sleep(0.02)
    st = chan.stats()
    assert st.pongs == 3 and st.dropped["validation"] == 1 and st.received == seq + 1
    net = chan.network.recent(60.0)
    assert net.rtt_samples == 3 and net.rtt_p50_ms is not None and net.rtt_p50_ms >= 0.0
    assert net.clock_offset_ms is not None
    ack = next(a for a in acks if a.get("rtt_samples"))
    assert {"rtt_p50_ms", "rtt_p95_ms", "clock_offset_ms", "pongs"} <= set(ack)
