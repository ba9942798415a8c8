r"""How far a velocity-action policy moves under each latency schedule, and what a speed gain alone does.

For a task whose actions are end-effector velocities (the mobile tasks: every vector field named
``*lin_vel``), executing each chunk from its start under an injected latency of ``k`` periods
(no rule) plays the previous chunk's last ``k`` actions *and then* the new chunk's first ``k``,
which plan the same stretch of motion again from an observation taken before it was done; the
latency rule skips those ``k``. So without the rule the arm travels further than the policy
planned. This plays episodes of one policy through the deployment runtime (lockstep, as
``run_latency.py``) and records, per episode, the score and the commanded path length of the
linear velocities (sum over arms and commands of ``|v| · dt``), for each condition
``k:rule|no_rule:GAIN`` — ``GAIN`` multiplies every commanded linear velocity before the robot
executes it (1 = the policy as it is), a direct test of "the policy moves too little".

    python experiments/deploy/diagnostics/executed_motion.py --task fold --policy runs/fold/equibot_s0 \
        --episodes 10 --conditions 0:rule:1 2:rule:1 2:no_rule:1 0:rule:1.25 \
        --out experiments/deploy/diagnostics/executed_motion_fold_equibot.json

Episode seeds 100000, ... as ``run_latency.py`` (so the ``:1`` conditions replay its episodes).
Writes JSON (read first: finished episodes are kept): every episode, and per condition the mean
score and mean path length.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def parse_condition(text: str) -> tuple[int, bool, float]:
    try:
        k, rule, gain = text.split(":")
        if rule not in ("rule", "no_rule"):
            raise ValueError
        return int(k), rule == "rule", float(gain)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a condition is K:rule|no_rule:GAIN, e.g. 2:no_rule:1; got {text!r}") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", required=True)
    ap.add_argument("--policy", required=True, help="run or checkpoint directory")
    ap.add_argument("--setup", default="original")
    ap.add_argument("--conditions", nargs="+", type=parse_condition, required=True, metavar="K:RULE:GAIN")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=100000)
    ap.add_argument("--sample-seed", type=int, default=0, help="the runtime's diffusion noise seed (run_latency.py's default)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--backend", default="fewcol")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()

    from equibot.deploy.robot import SimRobot
    from equibot.deploy.runtime import Runtime
    from equibot.io import atomic_write_text
    from equibot.cli import resolve_policy_dir
    from equibot.tasks import get_task

    task = get_task(a.task)
    lin = [task.action_layout.slices[f.name] for f in task.action_layout.fields if f.kind == "vector" and f.name.endswith("lin_vel")]
    if not lin:
        raise SystemExit(f"executed_motion.py: error: task {a.task!r} has no *lin_vel action fields; this check is for velocity actions")

    class GainRobot(SimRobot):
        gain = 1.0

        def act(self, action, time):
            action = np.array(action, dtype=np.float64)
            for s in lin:
                action[s] *= self.gain
            super().act(action, time)

    record = json.loads(a.out.read_text()) if a.out.exists() else {"episodes": []}
    record.update(command="python " + " ".join(sys.argv), task=a.task, policy=a.policy, setup=a.setup)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    name_of = lambda k, rule, gain: f"{k}:{'rule' if rule else 'no_rule'}:{gain:g}"  # noqa: E731
    done = {(e["condition"], e["seed"]) for e in record["episodes"]}
    with Runtime(policy=str(resolve_policy_dir(a.policy)), sample_seed=a.sample_seed, threads=a.threads, inference_backend=a.backend) as rt:
        for k, rule, gain in a.conditions:
            name = name_of(k, rule, gain)
            for seed in range(a.first_seed, a.first_seed + a.episodes):
                if (name, seed) in done:
                    continue
                robot = GainRobot(task, a.setup, seed)
                robot.gain = gain
                try:
                    r = rt.run_episode(robot, seed, latency_periods=k, latency_rule=rule)
                    # what the robot was commanded to do (after the gain), from its log
                    path = sum(float(np.linalg.norm(cmd[s])) * robot.control_period
                               for _, kind, cmd in robot.log for s in lin)
                finally:
                    robot.close()
                if r["error"]:
                    raise SystemExit(f"executed_motion.py: error: {name} seed {seed}: {r['error']}")
                record["episodes"].append({"condition": name, "seed": seed, "score": float(r["score"]),
                                           "success": bool(r["success"]), "path_m": path, "steps": int(r["steps"])})
                conds = sorted({e["condition"] for e in record["episodes"]})
                record["summary"] = {c: {"n": len(es), "score": float(np.mean([e["score"] for e in es])),
                                         "path_m": float(np.mean([e["path_m"] for e in es]))}
                                     for c in conds for es in [[e for e in record["episodes"] if e["condition"] == c]]}
                atomic_write_text(a.out, json.dumps(record, indent=2) + "\n")
            s = record["summary"][name]
            print(f"{a.task} {a.setup} {name}: score {s['score']:.3f}, commanded path {s['path_m']:.3f} m (n={s['n']})", flush=True)


if __name__ == "__main__":
    main()
