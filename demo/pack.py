"""
Pack a finished CONTHER-v1 run into ``demo/`` as rl_zoo3's trained agents are laid out (``<algo>/<env>_1/``).

    python demo/pack.py runs/demo_train/UR3Reach-v0/conther_v1/seed_0 demo

The model is saved again without its optimisers' moments (the half of the zip that only training
needs), so that it stays a few MB; its networks are the run's, bit for bit. ``config.yml`` and
``args.yml`` are the run's, less the epoch callback and with no path of the machine that trained it.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import gymnasium as gym
import torch as th
import yaml

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextWindowWrapper

ENV_ID = "UR3Reach-v0"


def pack(run: Path, out: Path) -> Path:
    (source,) = sorted(run.glob(f"conther/{ENV_ID}_*"))[-1:]
    target = out / "conther" / f"{ENV_ID}_1"
    if target.exists():
        shutil.rmtree(target)
    (target / ENV_ID).mkdir(parents=True)
    env = ContextWindowWrapper(gym.make(ENV_ID), context_len=6)
    model = CONTHER.load(source / f"{ENV_ID}.zip", env=env, buffer_size=1)
    before = {key: value.clone() for key, value in model.policy.state_dict().items()}
    for optimizer in (model.actor.optimizer, model.critic.optimizer):
        optimizer.state.clear()
    model.save(target / f"{ENV_ID}.zip")
    again = CONTHER.load(target / f"{ENV_ID}.zip", env=env, buffer_size=1)
    assert all(th.equal(before[key], value) for key, value in again.policy.state_dict().items())

    with open(source / ENV_ID / "config.yml") as file:
        config = yaml.load(file, Loader=yaml.UnsafeLoader)
    config.pop("callback", None)  # the epoch protocol's checkpoints: training only
    with open(target / ENV_ID / "config.yml", "w") as file:
        yaml.dump(config, file)
    with open(source / ENV_ID / "args.yml") as file:
        args = yaml.load(file, Loader=yaml.UnsafeLoader)
    args.update(log_folder=out.name, conf_file="conther_v1", hyperparams=None, tensorboard_log="")
    with open(target / ENV_ID / "args.yml", "w") as file:
        yaml.dump(args, file)
    for name in ("config.yml", "args.yml"):
        with open(target / ENV_ID / name) as file:
            values = yaml.load(file, Loader=yaml.UnsafeLoader).values()
        absolute = [value for value in values if isinstance(value, str) and Path(value).is_absolute()]
        assert not absolute, f"{name} still names paths of this machine: {absolute}"
    return target / f"{ENV_ID}.zip"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="the run folder (compare's <out>/<env>/conther_v1/seed_<s>)")
    parser.add_argument("out", type=Path, help="where to put <algo>/<env>_1/")
    args = parser.parse_args()
    path = pack(args.run, args.out)
    print(f"{path}: {path.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
