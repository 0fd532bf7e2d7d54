"""The paper's stop rule: the mean reward of the last 50 finished episodes reaches 0.94.

With many fish finishing on the same step, "last" is ordered by the step they finished on, then
by env index: `add` takes each step's finished episodes in env-index order.
"""

from __future__ import annotations

from collections import deque


class StopRule:
    def __init__(self, threshold: float = 0.94, window: int = 50):
        self.threshold, self.window = threshold, window
        self.last: deque[float] = deque(maxlen=window)
        self.episodes = 0
        self.history: list[float] = []  # every finished episode's reward, in order
        self.reached_at: int | None = None  # episodes when the bar was first reached
        self.mean_at_reach: float | None = None  # the window's mean then

    def add(self, rewards) -> None:
        """Episode rewards of the runs that finished on one step, in env-index order."""
        for r in rewards:
            self.last.append(float(r))
            self.history.append(float(r))
            self.episodes += 1
            if self.reached_at is None and self.full and self.mean >= self.threshold:
                self.reached_at, self.mean_at_reach = self.episodes, self.mean

    @property
    def full(self) -> bool:
        return len(self.last) == self.window

    @property
    def mean(self) -> float:
        return sum(self.last) / len(self.last) if self.last else float("nan")

    @property
    def reached(self) -> bool:
        return self.reached_at is not None
