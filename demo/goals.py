"""
How many goals the committed agent reaches that its training never validated on (``make demo`` prints it).

    python demo/goals.py            # 20 goals, env seeds 100-119; one deterministic 50-step episode each

A goal counts as reached when the episode's last step is within the task's 0.1 m of it (``is_success``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym

import conther_envs  # noqa: F401  (registers UR3Reach-v0)
from sb3_conther import CONTHER, ContextWindowWrapper

MODEL = Path(__file__).resolve().parent / "conther" / "UR3Reach-v0_1" / "UR3Reach-v0.zip"
#: Env seeds of goals the training never validated on (its validation stream starts at seed 10,000).
UNSEEN = range(100, 120)


def reached(model_path: Path = MODEL, seeds: range = UNSEEN) -> list[bool]:
    """Per seed, whether the agent's deterministic episode ends within the success radius of its goal."""
    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=6)
    model = CONTHER.load(model_path, env=env, buffer_size=1)  # a buffer of one row: playing needs none
    ends = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])
            done = terminated or truncated
        ends.append(bool(info["is_success"]))
    env.close()
    return ends


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=MODEL)
    args = parser.parse_args()
    ends = reached(args.model)
    print(f"the agent reached {sum(ends)} of {len(ends)} goals it never trained on (last step within 0.1 m)")


if __name__ == "__main__":
    main()
