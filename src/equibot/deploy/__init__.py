"""Running a policy on a robot: receding-horizon chunk execution with the latency rule.

:mod:`equibot.deploy.controller` holds the clock-driven controller shared by evaluation and
deployment (observation history, chunk scheduling, the skip-then-execute-Ha latency rule).
"""

from .controller import ChunkController, Frame, ObservationHistory, actions_to_skip

__all__ = ["ChunkController", "Frame", "ObservationHistory", "actions_to_skip"]
