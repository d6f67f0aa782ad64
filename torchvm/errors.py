"""Errors shared across layers: the rollouts' divergence (below both the eager and the fast rollout, so
neither imports the other for it) and an unusable checkpoint."""

from __future__ import annotations

__all__ = ["DivergenceError", "CheckpointError"]


class DivergenceError(RuntimeError):
    """A rollout left the admissible state region.

    Attributes:
        scenario: batch index of the first offending scenario.
        time: simulation time [s] at which it was detected.
        detail: what was wrong; context: where it happened (e.g. the tuning step).
    """

    def __init__(self, scenario: int, time: float, detail: str, context: str = ""):
        self.scenario = scenario
        self.time = time
        self.detail = detail
        self.context = context
        where = f" ({context})" if context else ""
        super().__init__(f"rollout diverged in scenario {scenario} at t = {time:.6g} s{where}: {detail}")

    def with_context(self, context: str) -> DivergenceError:
        """The same error with a description of where it happened."""
        return DivergenceError(self.scenario, self.time, self.detail, context)


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed from: unreadable (truncated, not a checkpoint), of another
    version, written with other settings or for other parameters. The message names the file."""
