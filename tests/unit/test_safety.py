"""The shared safety primitives: e-stop latch, command deadline, stream freshness from seq +
stamp, presence, insertion jam."""

from __future__ import annotations

import pytest

from bris.shared.safety import (
    ESTOP_RESET_SOURCES,
    Arrival,
    CommandDeadline,
    EStopLatch,
    InsertionJam,
    Presence,
    StreamTracker,
    reset_refused,
)

MS = 1_000_000


@pytest.mark.parametrize(
    ("engaged", "source", "refused"),
    [
        (True, "mallory", False),  # anyone engages
        (False, "mallory", True),  # not anyone resets
        (False, "launcher", True),
        (False, "console", False),
        (False, "estop", False),
    ],
)
def test_only_the_reset_sources_may_reset(engaged: bool, source: str, refused: bool) -> None:
    assert reset_refused(engaged, source, ESTOP_RESET_SOURCES) is refused


def test_estop_latches_until_an_explicit_reset() -> None:
    latch = EStopLatch()
    assert latch.apply(True, "pedal", "b") is True
    assert latch.latched and latch.reason == "pedal"
    assert latch.apply(True, "again", "a") is False  # a repeat keeps the first reason
    assert latch.reason == "pedal" and latch.engagements == 1
    assert latch.apply(False, "reset", "b") is True
    assert not latch.latched
    assert latch.reset("b") is False


#: (engaged, reason) steps → (changed, latched, reason) after each, for both reason policies.
LATCH_STEPS = [
    ((True, "pedal"), (True, True, "pedal"), (True, True, "pedal")),
    ((True, "button"), (False, True, "pedal"), (False, True, "button")),  # a repeat
    ((False, ""), (True, False, ""), (True, False, "")),  # the explicit reset
    ((False, ""), (False, False, ""), (False, False, "")),  # nothing to reset
    ((True, "again"), (True, True, "again"), (True, True, "again")),  # latches anew
]


@pytest.mark.parametrize("restate", [False, True])
def test_estop_latch_table(restate: bool) -> None:
    latch = EStopLatch(restate_reason=restate)
    for index, ((engaged, reason), keep_first, keep_latest) in enumerate(LATCH_STEPS):
        changed = latch.apply(engaged, reason, f"op{index}")
        assert (changed, latch.latched, latch.reason) == (keep_latest if restate else keep_first), (
            f"step {index}"
        )
    assert latch.engagements == 2  # a repeat is not a new engagement


def test_estop_latch_never_releases_by_itself() -> None:
    """Only ``reset`` releases: engaging again, however often, keeps it latched."""
    latch = EStopLatch()
    latch.engage("pedal", "b")
    for _ in range(100):
        latch.engage("pedal", "b")
    assert latch.latched and latch.operator == "b"
    assert latch.reset("console") and latch.operator == "console"


D_NS = 100 * MS

#: (action, time in ms) → (fresh, holding, lapsed) after it; one deadline of 100 ms.
DEADLINE_STEPS: list[tuple[str, int, tuple[bool, bool, bool]]] = [
    ("check", 0, (False, False, False)),  # nothing received yet: not fresh, nothing lapsed
    ("expire", 500, (False, False, False)),  # nothing in force: nothing to expire
    ("start", 1000, (True, True, False)),
    ("expire", 1100, (True, True, False)),  # exactly at the deadline: still holds
    ("expire", 1101, (False, False, True)),  # past it: stale, cancelled and lapsed
    ("expire", 1200, (False, False, True)),  # lapsed once; stays reported
    ("start", 1300, (True, True, False)),  # the next command clears the lapse
    ("cancel", 1350, (False, False, False)),  # stopped on purpose: no lapse
    ("expire", 2000, (False, False, False)),
    ("start", 3000, (True, True, False)),
    ("expire", 3200, (False, False, True)),
    ("clear_lapse", 3300, (False, False, False)),  # another kind of command (a waypoint)
]


def test_command_deadline_table() -> None:
    deadline = CommandDeadline(D_NS)
    for index, (action, t_ms, expected) in enumerate(DEADLINE_STEPS):
        now = t_ms * MS
        if action == "start":
            deadline.start(now)
        elif action == "cancel":
            deadline.cancel()
        elif action == "clear_lapse":
            deadline.clear_lapse()
        elif action == "expire":
            deadline.expire(now)
        got = (deadline.fresh(now), deadline.holding, deadline.lapsed)
        assert got == expected, f"step {index}: {action} at {t_ms} ms"


@pytest.mark.parametrize(
    ("age_ns", "fresh"), [(0, True), (D_NS - 1, True), (D_NS, True), (D_NS + 1, False)]
)
def test_command_deadline_boundary(age_ns: int, fresh: bool) -> None:
    deadline = CommandDeadline(D_NS)
    deadline.start(5 * MS)
    assert deadline.age_ns(5 * MS + age_ns) == age_ns
    assert deadline.fresh(5 * MS + age_ns) is fresh
    assert deadline.expire(5 * MS + age_ns) is not fresh


def test_command_deadline_expires_once() -> None:
    deadline = CommandDeadline(D_NS)
    deadline.start(0)
    assert deadline.expire(D_NS + 1) is True
    assert deadline.expire(D_NS + 2) is False  # already expired: reported once
    assert deadline.age_ns(D_NS + 2) is None


@pytest.mark.parametrize("bad_ns", [0, -1])
def test_command_deadline_must_be_positive(bad_ns: int) -> None:
    with pytest.raises(ValueError, match="the command deadline must be positive"):
        CommandDeadline(bad_ns)


def tracker(**kwargs: int) -> StreamTracker:
    return StreamTracker("backbone", deadline_ns=100 * MS, max_age_ns=500 * MS, **kwargs)


def test_fresh_within_the_deadline_of_the_last_accepted_sample() -> None:
    t = tracker()
    assert t.state(0) == "missing" and not t.fresh(0)
    assert t.observe(0, 1_000, 10 * MS, 1_000) == Arrival.ACCEPTED
    assert t.fresh(110 * MS)
    assert not t.fresh(111 * MS)
    assert t.state(111 * MS) == "stale"


@pytest.mark.parametrize(
    ("seqs", "expected", "counts"),
    [
        ((0, 1, 2), [Arrival.ACCEPTED] * 3, {"gaps": 0, "duplicates": 0}),
        ((0, 3), [Arrival.ACCEPTED] * 2, {"gaps": 1, "lost": 2}),
        ((5, 5), [Arrival.ACCEPTED, Arrival.DUPLICATE], {"duplicates": 1}),
        ((5, 4), [Arrival.ACCEPTED, Arrival.DUPLICATE], {"duplicates": 1}),
        ((5, 0), [Arrival.ACCEPTED, Arrival.RESTART], {"restarts": 1}),
    ],
)
def test_sequence_numbers(
    seqs: tuple[int, ...], expected: list[str], counts: dict[str, int]
) -> None:
    t = tracker()
    got = [t.observe(s, 1_000, i * MS, 1_000) for i, s in enumerate(seqs)]  # one stamp
    assert got == expected
    for name, value in counts.items():
        assert getattr(t, name) == value


def test_a_restart_whose_first_samples_were_lost_is_a_restart() -> None:
    t = tracker()
    t.observe(300, 1_000, 0, 1_000)
    assert t.observe(2, 2_000, MS, 2_000) == Arrival.RESTART  # lower seq, newer stamp
    assert t.observe(3, 3_000, 2 * MS, 3_000) == Arrival.ACCEPTED
    assert t.observe(1, 500, 3 * MS, 3_000) == Arrival.DUPLICATE  # old stamp: a replay


def test_a_repeating_publisher_goes_stale() -> None:
    """A stuck loop re-sending the same seq does not keep the stream fresh."""
    t = tracker()
    t.observe(7, 0, 0, 0)
    for i in range(1, 20):
        assert t.observe(7, 0, i * 10 * MS, 0) == Arrival.DUPLICATE
    assert not t.fresh(190 * MS)


def test_an_old_stamp_is_not_fresh() -> None:
    t = tracker()
    assert t.observe(0, stamp_ns=0, recv_mono_ns=0, recv_wall_ns=600 * MS) == Arrival.TOO_OLD
    assert t.state(0) == "missing" and t.too_old == 1


def test_a_new_source_restarts_the_sequence() -> None:
    t = tracker()
    t.observe(50, 0, 0, 0, source="a")
    assert t.observe(0, 0, MS, 0, source="b") == Arrival.ACCEPTED


def test_bad_deadlines_are_refused() -> None:
    with pytest.raises(ValueError, match="deadline"):
        StreamTracker("x", 0)
    with pytest.raises(ValueError, match="max age"):
        StreamTracker("x", 1, max_age_ns=0)


def test_presence_arms_once_all_were_there_together() -> None:
    p = Presence(frozenset({"a", "b"}))
    p.update("a", True)
    assert p.missing() == ("b",) and not p.armed_once
    p.update("b", True)
    assert p.armed_once and p.missing() == ()
    p.update("a", False)
    assert p.armed_once and p.missing() == ("a",)


def feed(jam: InsertionJam, axis_mm: list[float], tip_mm: list[float]) -> list[bool]:
    """Axis positions and the tip's distance along a straight line, both in mm."""
    return [
        jam.update(a / 1000, (t / 1000, 0.0, 0.0)) for a, t in zip(axis_mm, tip_mm, strict=True)
    ]


def test_a_tip_that_follows_the_axis_is_no_jam() -> None:
    jam = InsertionJam(window_m=0.01, min_ratio=0.4, release_m=0.005)
    axis = [float(k) for k in range(60)]
    assert not any(feed(jam, axis, [0.95 * a for a in axis]))  # a little lost in a bend


def test_feeding_the_axis_while_the_tip_stays_is_a_jam_until_withdrawn() -> None:
    jam = InsertionJam(window_m=0.01, min_ratio=0.4, release_m=0.005)
    assert not any(feed(jam, [0.0, 5.0, 9.0], [0.0, 5.0, 9.0]))
    # the tip is caught at 10 mm: the next full window sees it move 1 of 10 mm
    out = feed(jam, [10.0, 15.0, 20.0, 25.0], [10.0, 10.5, 11.0, 11.0])
    assert out == [False, False, True, True]
    assert jam.jammed_at_m == pytest.approx(0.020)
    assert feed(jam, [18.0], [11.0]) == [True]  # 2 mm back: not yet released
    assert feed(jam, [15.0], [10.0]) == [False]  # 5 mm back below where it jammed


def test_steering_sideways_counts_as_the_tip_moving() -> None:
    jam = InsertionJam(window_m=0.01, min_ratio=0.4, release_m=0.005)
    assert not jam.update(0.0, (0.0, 0.0, 0.0))
    assert not jam.update(0.010, (0.002, 0.005, 0.0))  # 5.4 mm of 10: moving
