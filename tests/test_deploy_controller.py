"""The receding-horizon controller and its latency rule, with a fake clock."""

from __future__ import annotations

import numpy as np
import pytest

from equibot.deploy import ChunkController, Frame, ObservationHistory, actions_to_skip

DT = 0.1  # control period, seconds
HO, HP, HA = 2, 16, 8


def frame(t: float, value: float = 0.0) -> Frame:
    return Frame(time=t, pc=np.full((4, 3), value), state=np.array([value, t]))


def chunk(offset: float = 0.0) -> np.ndarray:
    """A chunk whose action i is [offset + i]: which actions ran tells which were skipped."""
    return offset + np.arange(HP, dtype=np.float64)[:, None]


@pytest.mark.parametrize(
    "latency_periods, expected_skip",
    [(0.0, 0), (0.4, 1), (1.0, 1), (1.001, 2), (2.0, 2), (2.5, 3), (3.0, 3), (7.9, 8), (8.0, 8)],
)
def test_skip_is_the_number_of_action_instants_already_past(latency_periods, expected_skip):
    observed = 12.3
    skip, late = actions_to_skip(observed, observed + latency_periods * DT, DT, HP, HA)
    assert (skip, late) == (expected_skip, False)


def test_a_chunk_later_than_hp_minus_ha_periods_still_executes_ha_actions():
    skip, late = actions_to_skip(0.0, 11 * DT, DT, HP, HA)
    assert (skip, late) == (HP - HA, True)
    ctl = ChunkController(HO, HP, HA, DT)
    ctl.observe(frame(0.0))
    ctl.accept_chunk(chunk(), observed_at=0.0, ready_at=11 * DT)
    assert ctl.queued == HA and ctl.late_chunks == 1


@pytest.mark.parametrize("latency_periods", [0, 1, 2, 3, 5])
def test_fake_clock_loop_executes_ha_actions_after_the_skipped_ones(latency_periods):
    """A synchronous loop: observe, predict (taking ``latency`` on the fake clock), execute. Each
    chunk runs actions [skip, skip + Ha); without the rule it runs [0, Ha)."""
    for rule in (True, False):
        ctl = ChunkController(HO, HP, HA, DT, latency_rule=rule)
        now, executed = 0.0, []
        for c in range(3):
            ctl.observe(frame(now))
            assert ctl.needs_chunk()
            observed = ctl.observed_at
            now += latency_periods * DT  # inference time on the fake clock
            skip = ctl.accept_chunk(chunk(100 * c), observed, ready_at=now)
            assert skip == (latency_periods if rule else 0)
            while (a := ctl.next_action()) is not None:
                executed.append(float(a[0]))
                now += DT
        first = latency_periods if rule else 0
        assert executed == [100 * c + i for c in range(3) for i in range(first, first + HA)]
        assert ctl.chunks == 3 and ctl.skipped == [first] * 3


def test_history_pads_with_the_first_frame_and_keeps_timestamps():
    h = ObservationHistory(3)
    with pytest.raises(RuntimeError, match="no observation"):
        h.window()
    h.append(frame(1.0, 5.0))
    w = h.window()
    assert w["pc"].shape == (3, 4, 3) and w["state"].shape == (3, 2)
    assert w["time"].tolist() == [1.0, 1.0, 1.0] and np.all(w["pc"] == 5.0)
    h.append(frame(1.1, 6.0))
    h.append(frame(1.2, 7.0))
    h.append(frame(1.3, 8.0))
    w = h.window()
    assert w["time"].tolist() == [1.1, 1.2, 1.3] and w["state"][:, 0].tolist() == [6.0, 7.0, 8.0]
    with pytest.raises(ValueError, match="must not decrease"):
        h.append(frame(1.0))
    h.reset()
    assert len(h) == 0


def test_replanning_early_replaces_the_queue():
    ctl = ChunkController(HO, HP, HA, DT, replan_at=3)
    ctl.observe(frame(0.0))
    ctl.accept_chunk(chunk(), 0.0, 0.0)
    for _ in range(HA - 3):
        assert not ctl.needs_chunk()
        ctl.next_action()
    assert ctl.needs_chunk() and ctl.queued == 3
    ctl.observe(frame(0.5))
    ctl.accept_chunk(chunk(100), 0.5, 0.5 + 2 * DT)
    assert [float(ctl.next_action()[0]) for _ in range(HA)] == [100 + i for i in range(2, 2 + HA)]
    assert ctl.next_action() is None


def test_bad_chunks_and_settings_are_refused():
    ctl = ChunkController(HO, HP, HA, DT)
    ctl.observe(frame(0.0))
    with pytest.raises(ValueError, match="pred_horizon=16"):
        ctl.accept_chunk(np.zeros((8, 1)), 0.0, 0.0)
    bad = chunk()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ctl.accept_chunk(bad, 0.0, 0.0)
    assert ctl.queued == 0  # nothing from the refused chunk is executed
    with pytest.raises(ValueError, match="action_horizon"):
        ChunkController(HO, 8, 9, DT)
    with pytest.raises(ValueError, match="control_period"):
        ChunkController(HO, HP, HA, 0.0)
    with pytest.raises(ValueError, match="replan_at"):
        ChunkController(HO, HP, HA, DT, replan_at=HA)
