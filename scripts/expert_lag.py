"""How much input lag a task's scripted expert tolerates, in the simulator (no browser).

The expert's action for frame k is executed at frame k + LAG (zeros before), with the
demonstrations' executed-action noise; prints the success rate per lag. It says how quiet the
machine must be for ``disco bench demos``, where the expert drives the demonstrator page's
gamepad and a loaded machine delivers its actions a frame or two late (docs/demonstrations.md).

    .venv/bin/python scripts/expert_lag.py block-choice --episodes 20 --noise 0.25
"""

from __future__ import annotations

import argparse

import numpy as np

from sim.tasks import make_env, make_expert, task_spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--noise", type=float, default=0.25)
    parser.add_argument("--lags", default="0,1,2,3")
    args = parser.parse_args()
    spec = task_spec(args.task)
    for lag in (int(x) for x in args.lags.split(",")):
        env, expert = make_env(args.task), make_expert(args.task)
        rng = np.random.default_rng(0)
        wins, frames = 0, []
        for ep in range(args.episodes):
            goal = spec.goals[ep % len(spec.goals)]
            obs, _ = env.reset(seed=ep, options={"goal": goal})
            expert.reset(goal, obs)
            queue = [np.zeros(spec.action_dim)] * lag
            info: dict = {}
            n = 0
            while n < spec.max_frames:
                n += 1
                queue.append(expert.act(obs))
                a = np.clip(queue.pop(0) + rng.normal(0, args.noise, spec.action_dim), -1, 1)
                obs, _, terminated, truncated, info = env.step(a)
                if terminated or truncated:
                    break
            wins += info.get("outcome") == "success"
            frames.append(n)
        print(f"lag {lag}: success {wins / args.episodes:.2f}, mean frames {np.mean(frames):.1f}")
        env.close()


if __name__ == "__main__":
    main()
