"""The fuser's LoadShedder as a state machine, driven by a queue model (no clock, no services).

The model: LiDAR frames every ``INTERVAL`` s; the stage spends ``CPU[level]`` s of CPU on a frame and gets a
``share`` of a core, so its wall time per frame is ``CPU[level] / share`` and the backlog behind each fused
frame grows by ``wall / INTERVAL - 1`` frames (never below 0). The shedder sees the backlog (counted) and the
stage's measured wall and CPU time per frame, as the fuser gives them.
"""

from __future__ import annotations

import pytest

from freecap_core.shedding import MAX_LEVEL, RECOVER_FRAMES, STEP_FRAMES, LoadShedder

INTERVAL = 0.1  # s: 10 Hz LiDAR
#: CPU s per frame at levels 0..4 (the measured fuser ratios: 31, 28, 25, 23, 16 ms at 10 x 4)
CPU = (0.031, 0.028, 0.025, 0.023, 0.016)


class Stage:
    """A fuser-like stage: ``run(share, frames, hidden_s)`` fuses frames and returns their levels."""

    def __init__(self, shedder: LoadShedder):
        self.s, self.backlog, self.t = shedder, 0.0, 0.0
        self.backlogs: list[int] = []  # the backlog each frame was observed with

    def run(self, share: float, frames: int, hidden_s: float = 0.0) -> list[int]:
        levels = []
        for _ in range(frames):
            self.backlogs.append(int(self.backlog))
            level = self.s.observe(self.backlogs[-1], t=self.t)
            cpu = CPU[level]
            wall = cpu / share
            self.s.record_cost(level, wall, cpu)
            # hidden_s: wall time per frame outside the measured frame (the prediction cannot see it)
            self.backlog = max(0.0, self.backlog + (wall + hidden_s) / INTERVAL - 1.0)
            self.t += INTERVAL
            levels.append(level)
        return levels


def changes(levels: list[int]) -> int:
    return sum(a != b for a, b in zip(levels, levels[1:]))


def test_levels_up_under_overload_and_back_down_within_frames_when_the_load_falls():
    st = Stage(LoadShedder())
    assert st.run(1.0, 20) == [0] * 20  # 31 ms of a 100 ms interval: nothing shed
    over = st.run(0.15, 60)  # a sixth of a core: 107-207 ms per frame, more than the interval at every level
    assert over[-1] == MAX_LEVEL and over == sorted(over)
    assert st.backlog >= 3
    start = len(st.backlogs)
    calm = st.run(1.0, 60)  # the load falls: everything fits again
    drained = st.backlogs.index(0, start) - start  # the queue built under overload drains first (~17 frames)
    back = calm.index(0) - drained
    # then one level per STEP_FRAMES fused frames, where the counted rule took RECOVER_FRAMES a level
    assert back <= MAX_LEVEL * STEP_FRAMES < MAX_LEVEL * RECOVER_FRAMES, (drained, calm)
    assert calm == sorted(calm, reverse=True) and set(calm[drained + back:]) == {0}


def test_a_steady_borderline_load_holds_its_level():
    # share 0.24: level 4 takes 67 ms (fits), level 3 96 ms (under the interval but over 0.7 of it): hold at 4
    st = Stage(LoadShedder())
    levels = st.run(0.24, 600)
    settled = levels[100:]
    assert changes(settled) == 0 and set(settled) == {MAX_LEVEL}, sorted(set(settled))


def test_a_wrong_prediction_backs_off_instead_of_oscillating():
    # hidden work the measurement cannot see: level 3 predicted 62 ms (fits 0.7 x 100) but really 112 ms;
    # each failed step down doubles the wait for that level: the level changes grow with log(frames)
    st = Stage(LoadShedder())
    levels = st.run(0.37, 2000, hidden_s=0.05)
    downs = [i for i, (a, b) in enumerate(zip(levels, levels[1:])) if b < a and i > 50]
    assert len(downs) >= 3  # it keeps probing (the load may have fallen) ...
    gaps = [b - a for a, b in zip(downs[1:], downs[2:])]
    assert gaps == sorted(gaps) and gaps[-1] > 8 * RECOVER_FRAMES, downs  # ... ever less often
    assert changes(levels[1000:]) <= 2  # a steady oscillation (period 25-90 frames) would change it > 20 times


def test_without_costs_it_is_the_counted_rule():
    a, b = LoadShedder(step_frames=1), LoadShedder(step_frames=1)
    seq = [5] * 6 + [0] * (MAX_LEVEL * RECOVER_FRAMES + 5)
    la = [a.observe(x) for x in seq]
    lb = [b.observe(x, t=0.1 * i) for i, x in enumerate(seq)]  # timestamps alone do not change it
    assert la == lb and la[5] == MAX_LEVEL and la[-1] == 0
    assert la.index(0, 6) == 6 + MAX_LEVEL * RECOVER_FRAMES - 1


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        LoadShedder(fit_margin=0.0)
    with pytest.raises(ValueError):
        LoadShedder(recover_frames=0)
