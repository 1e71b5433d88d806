"""SimClock: lockstep time and callbacks scheduled in simulated time (call_at, call_every)."""

from __future__ import annotations

import threading

import pytest

from depthservo.hal.clock import SimClock


def test_call_at_fires_at_its_time_in_order_with_now_at_the_due_time() -> None:
    clock = SimClock()
    seen: list[tuple[str, float]] = []
    clock.call_at(0.3, lambda: seen.append(("b", clock.now())))
    clock.call_at(0.1, lambda: seen.append(("a", clock.now())))
    clock.call_at(0.3, lambda: seen.append(("c", clock.now())))  # a tie: in scheduling order
    clock.advance(0.2)
    assert seen == [("a", 0.1)] and clock.now() == pytest.approx(0.2)
    clock.set(1.0)
    assert seen == [("a", 0.1), ("b", 0.3), ("c", 0.3)]
    assert clock.now() == 1.0 and clock.pending == 0


def test_call_every_keeps_its_grid_and_cancel_stops_it() -> None:
    clock = SimClock()
    times: list[float] = []
    timer = clock.call_every(0.1, lambda: times.append(clock.now()))
    clock.advance(0.35)  # one jump fires every due time, each at its own time
    assert times == pytest.approx([0.1, 0.2, 0.3])
    for _ in range(70):  # many small steps: no drift of the grid
        clock.advance(0.01)
    assert times[-1] == pytest.approx(1.0) and len(times) == 10
    timer.cancel()
    clock.advance(1.0)
    assert len(times) == 10 and not timer.active


def test_first_due_now_runs_at_the_next_advance_or_sleep_until_now() -> None:
    clock = SimClock(5.0)
    seen: list[float] = []
    clock.call_every(0.5, lambda: seen.append(clock.now()), first=clock.now())
    clock.sleep_until(clock.now())  # fires what is due now, time does not move
    assert seen == [5.0] and clock.now() == 5.0
    clock.sleep_until(6.0)
    assert seen == [5.0, 5.5, 6.0]


def test_sleep_until_runs_what_is_due_now_before_the_stepper_moves_the_world() -> None:
    clock = SimClock()
    log: list[str] = []

    def stepper(t: float) -> None:  # a world: sub-steps of 0.1 s, setting the clock at each
        while clock.now() < t - 1e-12:
            log.append(f"world {clock.now() + 0.1:.1f}")
            clock.set(round(clock.now() + 0.1, 10))

    clock.set_stepper(stepper)
    clock.call_at(0.0, lambda: log.append(f"now {clock.now():.1f}"))
    clock.call_at(0.2, lambda: log.append(f"due {clock.now():.1f}"))
    clock.sleep_until(0.3)
    assert log == ["now 0.0", "world 0.1", "world 0.2", "due 0.2", "world 0.3"]


def test_callbacks_may_schedule_at_the_current_instant_but_not_move_the_clock() -> None:
    clock = SimClock()
    seen: list[str] = []

    def first() -> None:
        seen.append("first")
        clock.call_at(clock.now(), lambda: seen.append("same instant"))
        assert clock.in_callback
        clock.sleep_until(clock.now())  # nothing to wait for: allowed
        with pytest.raises(RuntimeError, match="cannot advance"):
            clock.sleep_until(clock.now() + 1.0)
        with pytest.raises(RuntimeError, match="cannot advance"):
            clock.advance(0.1)

    clock.call_at(0.5, first)
    clock.advance(1.0)
    assert seen == ["first", "same instant"] and clock.now() == 1.0 and not clock.in_callback


def test_a_failing_callback_propagates_and_a_periodic_one_stays_scheduled() -> None:
    clock = SimClock()
    calls: list[float] = []

    def boom() -> None:
        calls.append(clock.now())
        if len(calls) == 1:
            raise ValueError("boom")

    clock.call_every(0.1, boom)
    with pytest.raises(ValueError, match="boom"):
        clock.advance(0.25)
    assert not clock.in_callback and clock.now() == pytest.approx(0.1)
    clock.advance(0.15)
    assert calls == pytest.approx([0.1, 0.2])


def test_bad_arguments() -> None:
    clock = SimClock()
    with pytest.raises(ValueError):
        clock.call_every(0.0, lambda: None)
    with pytest.raises(ValueError):
        clock.advance(-1.0)
    clock.set(1.0)
    with pytest.raises(ValueError):
        clock.set(0.5)


def test_in_callback_is_per_thread_and_plain_advances_need_no_callbacks() -> None:
    clock = SimClock()
    seen: list[bool] = []

    def callback() -> None:
        seen.append(clock.in_callback)
        other = threading.Thread(target=lambda: seen.append(clock.in_callback))
        other.start()
        other.join()

    clock.call_at(0.1, callback)
    clock.advance(0.2)
    assert seen == [True, False]
    # without callbacks, time moves from any thread exactly as set/advance say
    worker = threading.Thread(target=lambda: [clock.advance(0.001) for _ in range(100)])
    worker.start()
    worker.join()
    assert clock.now() == pytest.approx(0.3) and not clock.in_callback
