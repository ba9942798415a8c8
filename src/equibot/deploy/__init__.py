"""Running a policy on a robot.

* :mod:`equibot.deploy.controller` — the clock-driven receding-horizon controller shared by
  evaluation and deployment (observation history, chunk scheduling, the skip-then-execute-Ha
  latency rule);
* :mod:`equibot.deploy.server` — ``equibot serve``: a policy's ``predict_action_chunk`` over
  ZeroMQ, one observation history per client session (:mod:`equibot.deploy.protocol` is the wire
  format);
* :mod:`equibot.deploy.client` — :class:`~equibot.deploy.client.PolicyClient`, what the robot's
  computer imports.
"""

from .controller import ChunkController, Frame, ObservationHistory, actions_to_skip

__all__ = ["ChunkController", "Frame", "ObservationHistory", "actions_to_skip"]
