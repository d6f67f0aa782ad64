"""Errors shared across layers: the rollouts' divergence (below both the eager and the fast rollout, so
neither imports the other for it), an unusable checkpoint, a weights file that does not match its
digest and a run file that cannot be loaded."""

from __future__ import annotations

__all__ = ["DivergenceError", "CheckpointError", "WeightFileError", "RunFileError"]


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


class WeightFileError(ValueError):
    """The weights file of a tuned run (network weights of learned elements, beside its
    ``tuned_params.json``) is missing, unreadable, or does not match the SHA-256 digest the JSON
    records: it is refused. The message names the file and the digests."""


class RunFileError(ValueError):
    """A run file (``tuned_params.json``) that cannot be loaded: not UTF-8, not JSON, or a key of
    the wrong type, shape or value. The message starts with the file and names the key."""
