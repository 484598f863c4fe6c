"""What one fault scenario measured in one episode, and how episodes add up to a row of the table."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Outcome:
    """One scenario in one episode.

    ``injected``: what was done; ``happened``: what the graph did; ``recovery_s``: from the end of
    the injection (a restart, the relay turned clean, the last garbage message) to the first step
    the controller then finished (None: the scenario has no recovery to time, e.g. a file fault);
    ``problems``: every broken pass condition (empty: passed); ``trajectories``: how many
    JointTrajectory messages the limit checker saw.
    """

    scenario: str
    injected: str
    happened: str
    recovery_s: float | None = None
    problems: list[str] = field(default_factory=list)
    trajectories: int = 0

    @property
    def passed(self) -> bool:
        return not self.problems

    def require(self, condition: bool, problem: str) -> bool:
        if not condition:
            self.problems.append(problem)
        return bool(condition)


@dataclass
class Row:
    """A scenario over several episodes (a line of docs/faults.md)."""

    scenario: str
    outcomes: list[Outcome]

    @property
    def passed(self) -> bool:
        return all(o.passed for o in self.outcomes)

    def recovery(self) -> str:
        times = [o.recovery_s for o in self.outcomes if o.recovery_s is not None]
        if not times:
            return "n/a"

        def fmt(t: float) -> str:
            return f"{t:.2f}" if t >= 0.01 else "< 0.01"
        if len(times) == 1:
            return fmt(times[0])
        return f"{fmt(float(np.median(times)))} ({fmt(min(times))} - {fmt(max(times))})"

    def markdown(self) -> str:
        first = self.outcomes[0]
        n_traj = sum(o.trajectories for o in self.outcomes)
        verdict = "pass" if self.passed else "FAIL: " + "; ".join(p for o in self.outcomes for p in o.problems)[:300]
        cells = [self.scenario, first.injected, first.happened, self.recovery(), str(len(self.outcomes)),
                 str(n_traj), verdict]
        return "| " + " | ".join(c.replace("|", "/").replace("\n", " ") for c in cells) + " |"


HEADER = ("| scenario | injected | what happened (first episode) | time to recover, s: median (min-max) | "
          "episodes | trajectories checked | result |\n| --- | --- | --- | --- | --- | --- | --- |")
