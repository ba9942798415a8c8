"""Running a policy on a robot.

* :mod:`equibot.deploy.controller` — the clock-driven receding-horizon controller shared by
  evaluation and deployment (observation history, chunk scheduling, the skip-then-execute-Ha
  latency rule);
* :mod:`equibot.deploy.server` — ``equibot serve``: a policy's ``predict_action_chunk`` over
  ZeroMQ, one observation history per client session (:mod:`equibot.deploy.protocol` is the wire
  format);
* :mod:`equibot.deploy.client` — :class:`~equibot.deploy.client.PolicyClient`, what the robot's
  computer imports;
* :mod:`equibot.deploy.robot` — the robot interface (observe, act, stop, reset), its frame
  conventions, and :class:`~equibot.deploy.robot.SimRobot`, a simulated task as a robot;
* :mod:`equibot.deploy.runtime` — :class:`~equibot.deploy.runtime.Runtime`: observation,
  inference and execution processes, the latency rule at the control rate, the safe hold, and
  stopping the robot when inference fails (``equibot deploy`` runs it on the simulated tasks).

See docs/deployment.md for connecting a real robot.
"""

from .controller import ChunkController, Frame, ObservationHistory, actions_to_skip

__all__ = ["ChunkController", "Frame", "ObservationHistory", "actions_to_skip"]
