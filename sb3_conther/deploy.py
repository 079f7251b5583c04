"""
A trained model on a control loop: ONNX export, the streaming controller on torch, and a real-time rehearsal::

    python -m sb3_conther.deploy export MODEL --out policy.onnx     # policy.onnx + policy.json
    python -m sb3_conther.deploy run --model policy.onnx --env UR3Reach-v0 --rate 125

``MODEL`` is a saved zip, or an RL Zoo run folder (its ``<env>.zip``, ``config.yml`` and ``vecnormalize.pkl``).
The window's settings come from the model: ``ContextWindowWrapper`` saves ``context_len`` and
``past_actions`` in the observation space SB3 stores with the model; for a model saved before that
(sb3_conther 0.3.x, and 0.4.0 development builds before this module) K from the window's length and
``past_actions`` from the run folder's ``config.yml``, else from ``--past-actions`` / ``--no-past-actions``.
The torch-free side, for the control computer, is :mod:`conther_runtime`.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import io
import json
import pickle
import sys
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml
from gymnasium import spaces
from sb3_contrib import TQC
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy

import conther_envs  # noqa: F401  (registers the UR3 tasks that run rehearses on)
from conther_runtime import CURRENT_ONLY, ContextController, Layout, LayoutError, Normalization, layout_path, percentiles
from sb3_conther.conther import CONTHER
from sb3_conther.core.wrappers import window_len_of

__all__ = ["controller", "export", "layout_of", "load", "run"]

#: What a loaded model's buffer would need (its env): prediction does without.
NO_BUFFER: dict[str, Any] = {"replay_buffer_class": None, "replay_buffer_kwargs": {}}


def _settings_folder(run: Path) -> Path | None:
    """An RL Zoo run's settings folder: ``<run>/<env>/`` with config.yml (and vecnormalize.pkl), if there is one."""
    found = sorted(folder for folder in run.iterdir() if (folder / "config.yml").is_file()) if run.is_dir() else []
    return found[0] if len(found) == 1 else None


def _model_files(model: str | Path) -> tuple[Path, Path | None]:
    """
    The zip of ``model`` (a zip, or an RL Zoo run folder) and its run's settings folder if any.

    RL Zoo writes ``<run>/<env>.zip`` (the final model), ``<run>/best_model.zip`` and ``rl_model_*_steps.zip``
    beside ``<run>/<env>/config.yml`` and ``vecnormalize.pkl``: a run folder gives its final model, any of its
    zips the same settings.
    """
    path = Path(model)
    if path.is_dir():
        settings = _settings_folder(path)
        final = path / f"{settings.name}.zip" if settings is not None else None
        zips = sorted(z for z in path.glob("*.zip") if zipfile.is_zipfile(z))
        if final is not None and final in zips:
            return final, settings
        if len(zips) != 1:
            raise ValueError(
                f"{path} holds {len(zips)} model zips ({[z.name for z in zips]}) and no RL Zoo <env>/config.yml that "
                "names the final one: give the zip itself"
            )
        return zips[0], settings
    if not path.is_file():
        raise FileNotFoundError(f"no model at {path}: give a saved zip or an RL Zoo run folder")
    return path, _settings_folder(path.parent)


def load(model: str | Path) -> tuple[BaseAlgorithm, Path, Path | None]:
    """The model saved at ``model`` (a zip or an RL Zoo run folder), on the CPU, without its replay buffer."""
    path, settings = _model_files(model)
    data, _, _ = load_from_zip_file(path, device="cpu", load_data=True, custom_objects=NO_BUFFER, print_system_info=False)
    data = data or {}
    policy = data.get("policy_class")
    if not isinstance(policy, type) or not issubclass(policy, BasePolicy):
        raise ValueError(f"{path} holds no SB3 policy (policy_class {policy!r}); save the model with model.save()")
    if issubclass(policy, TD3Policy):
        algo: type[BaseAlgorithm] = CONTHER if "action_l2" in data else TD3
    elif issubclass(policy, SACPolicy):
        algo = SAC
    else:
        if not issubclass(policy, TQCPolicy):
            raise ValueError(
                f"{path} holds a {policy.__name__}; deploy takes the deterministic actors of TD3, CONTHER, SAC and TQC"
            )
        algo = TQC
    loaded = algo.load(path, device="cpu", custom_objects=NO_BUFFER)
    return loaded, path, settings


def _zoo_window(settings: Path | None) -> dict[str, Any] | None:
    """ContextWindowWrapper's kwargs in an RL Zoo run's config.yml (None: no such wrapper, or no config)."""
    if settings is None:
        return None
    config = dict(yaml.load((settings / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    wrappers = config.get("env_wrapper") or []
    for entry in wrappers if isinstance(wrappers, list) else [wrappers]:
        name, kwargs = next(iter(entry.items())) if isinstance(entry, dict) else (str(entry), {})
        if name.endswith("ContextWindowWrapper"):
            return {"context_len": 6, "past_actions": False, **(kwargs or {})}
    return None


def _statistics(normalizer: VecNormalize, space: spaces.Dict) -> dict[str, Any] | None:
    """A VecNormalize's observation statistics, as :class:`Layout` keeps them (None if it leaves them raw)."""
    if not normalizer.norm_obs:
        return None
    if not isinstance(normalizer.obs_rms, dict):
        raise ValueError("the model's VecNormalize keeps one statistic for the whole observation; deploy takes Dict ones")
    keys = normalizer.norm_obs_keys or list(space.spaces)
    return {
        "clip": float(normalizer.clip_obs),
        "epsilon": float(normalizer.epsilon),
        "keys": {
            key: {"mean": rms.mean.tolist(), "var": rms.var.tolist()} for key, rms in normalizer.obs_rms.items() if key in keys
        },
    }


def _normalization(model: BaseAlgorithm, settings: Path | None, source: str) -> dict[str, Any] | None:
    """
    The observation statistics the model was trained under: its own VecNormalize if it has one, else its RL Zoo
    run's vecnormalize.pkl; a run whose config.yml asks for ``normalize`` without the file is refused.
    """
    space = model.observation_space
    assert isinstance(space, spaces.Dict)
    own = model.get_vec_normalize_env()
    if own is not None:
        return _statistics(own, space)
    if settings is None:
        return None
    if (settings / "vecnormalize.pkl").is_file():
        with open(settings / "vecnormalize.pkl", "rb") as file:
            return _statistics(pickle.load(file), space)
    config = dict(yaml.load((settings / "config.yml").read_text(), Loader=yaml.UnsafeLoader))
    if config.get("normalize") not in (None, False, "false", "False"):
        raise ValueError(
            f"{source}: its run trained with normalize ({settings / 'config.yml'}) but {settings / 'vecnormalize.pkl'} "
            "is missing; without its statistics the policy would read unnormalised observations"
        )
    return None


def layout_of(
    model: BaseAlgorithm, settings: Path | None = None, past_actions: bool | None = None, source: str = ""
) -> Layout:
    """
    The :class:`Layout` of a loaded model: its window from its observation space, else from the run's config.

    :param settings: An RL Zoo run's settings folder (``config.yml``, ``vecnormalize.pkl``), if the model came from one.
    :param past_actions: For a model that saved no window settings and has no config: whether it trained with
        ``past_actions=True`` (None: False). A model that saved them rejects a contradicting value.
    """
    source = source or "the model"
    space = model.observation_space
    if not isinstance(space, spaces.Dict) or not all(isinstance(sub, spaces.Box) for sub in space.spaces.values()):
        raise ValueError(
            f"{source} reads {space}; deploy takes goal-env Dict observations of Box spaces "
            "(a ContextWindowWrapper window or one step)"
        )
    if not isinstance(model.action_space, spaces.Box):
        raise ValueError(f"{source} acts in {model.action_space}; deploy takes Box actions")
    window_len = window_len_of(space)
    saved = getattr(space, "past_actions", None)
    config = _zoo_window(settings)
    if saved is not None:
        if past_actions is not None and past_actions != saved:
            raise ValueError(f"{source} trained with past_actions={saved}; drop --past-actions or match it")
        with_actions = bool(saved)
    elif config is not None:
        with_actions = bool(config["past_actions"])
    elif past_actions is not None or window_len is None:
        with_actions = bool(past_actions)
    else:
        raise ValueError(
            f"{source} was saved before sb3_conther recorded its window's settings in the model, and no RL Zoo "
            "config.yml beside it says them: say whether it trained with ContextWindowWrapper(past_actions=True) "
            "(--past-actions or --no-past-actions; past_actions= in Python)"
        )
    action_dim = int(model.action_space.shape[0])
    raw_shapes, input_shapes = {}, {}
    for key, sub in space.spaces.items():
        shape = tuple(int(n) for n in sub.shape or ())
        input_shapes[key] = shape
        step = shape[1:] if window_len is not None and key != CURRENT_ONLY else shape
        if key == "observation" and with_actions:
            if step[0] <= action_dim:
                raise ValueError(f"{source}: an observation of {step[0]} values cannot end with {action_dim} past actions")
            step = (step[0] - action_dim,)
        raw_shapes[key] = step
    layout = Layout(
        context_len=0 if window_len is None else window_len - 1,
        past_actions=with_actions,
        windowed=window_len is not None,
        keys=tuple(space.spaces),
        raw_shapes=raw_shapes,
        input_shapes=input_shapes,
        input_dtypes={key: str(sub.dtype) for key, sub in space.spaces.items()},
        action_low=tuple(float(x) for x in model.action_space.low),
        action_high=tuple(float(x) for x in model.action_space.high),
        normalization=_normalization(model, settings, source),
        action_dtype=str(model.action_space.dtype),
        source=source,
    )
    if with_actions and not layout.windowed:
        raise ValueError(f"{source}: past_actions needs a ContextWindowWrapper window, and the model reads single steps")
    layout.check()
    return layout


class DeterministicActor(th.nn.Module):
    """A policy's deterministic action in [-1, 1] (TD3's actor, SAC's and TQC's squashed mean) of named inputs."""

    def __init__(self, policy: BasePolicy, keys: tuple[str, ...]) -> None:
        super().__init__()
        self.policy = policy
        self.keys = keys

    def forward(self, *inputs: th.Tensor) -> th.Tensor:
        obs = dict(zip(self.keys, inputs, strict=True))
        actor = getattr(self.policy, "actor", None)
        if hasattr(actor, "get_action_dist_params"):
            # SAC's and TQC's deterministic action, the squashed Gaussian's mode tanh(mean), without building the
            # distribution (its argument checks depend on the data, which torch.export cannot trace).
            mean, _, _ = actor.get_action_dist_params(obs)  # type: ignore[union-attr]
            return th.tanh(mean)
        return self.policy._predict(obs, deterministic=True)


def export(
    model: str | Path, out: str | Path, past_actions: bool | None = None, opset: int = 18, dynamo: bool = True
) -> tuple[Path, Path]:
    """
    Export the deterministic actor of ``model`` to ONNX at ``out``, its :class:`Layout` beside it; check both.

    The graph's inputs are named after the model's observation keys, each shaped as ``ContextWindowWrapper``
    gives it with a batch axis in front (the TorchScript exporter leaves out a key the actor does not read, such
    as ``achieved_goal`` for the context policies); its output ``action`` is the actor's, in [-1, 1].

    :param dynamo: torch's ``torch.export``-based exporter (its default since 2.9, with onnxscript), whose graph
        of CONTHER-v1 has a third of the nodes of the TorchScript exporter's and runs about 1.5x faster on ONNX
        Runtime; False: the TorchScript exporter, which exports in about a twentieth of the time.
    """
    import onnx

    loaded, path, settings = load(model)
    layout = layout_of(loaded, settings, past_actions, source=str(path))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    actor = DeterministicActor(loaded.policy.eval(), layout.keys)
    space = loaded.observation_space
    assert isinstance(space, spaces.Dict)
    # A batch of two: torch.export would fix a batch axis of one to the size 1.
    example = tuple(th.as_tensor(np.stack([space[key].sample(), space[key].sample()])) for key in layout.keys)
    temporary = out.with_name(out.name + ".part")
    inputs = list(layout.keys)
    # The exporters' progress lines and notes (onnxscript's optimizer prints to both streams); failures still raise.
    with (
        th.no_grad(),
        warnings.catch_warnings(),
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        if dynamo:
            warnings.simplefilter("ignore")  # torch.export's notes on its own internals, nothing a user can act on
            batch = th.export.Dim("batch", min=1, max=4096)
            shapes = (tuple({0: batch} for _ in layout.keys),)
            program = th.onnx.export(
                actor, example, input_names=inputs, output_names=["action"], opset_version=opset, dynamic_shapes=shapes
            )
            assert program is not None
            program.save(str(temporary), external_data=False)
        else:
            # torch deprecates the TorchScript exporter in favour of torch.export's; it still ships and is tested here.
            warnings.simplefilter("ignore", DeprecationWarning)
            # The tracer notes each branch on a shape it fixes: the critics' stack size, a constant of the model.
            warnings.simplefilter("ignore", th.jit.TracerWarning)
            axes = {name: {0: "batch"} for name in (*layout.keys, "action")}
            th.onnx.export(
                actor,
                example,
                str(temporary),
                input_names=inputs,
                output_names=["action"],
                opset_version=opset,
                dynamic_axes=axes,
                dynamo=False,
            )
    onnx.checker.check_model(onnx.load(str(temporary)), full_check=True)
    json_path = layout_path(out)
    json_part = json_path.with_name(json_path.name + ".part")
    json_part.write_text(layout.to_json())
    temporary.replace(out)
    json_part.replace(json_path)
    return out, json_path


def controller(model: str | Path | BaseAlgorithm, past_actions: bool | None = None) -> ContextController:
    """
    The streaming controller on the model's torch policy: SB3's ``predict`` of the window it builds.

    Its actions equal ``model.predict`` through ``ContextWindowWrapper``, bit for bit.
    """
    if isinstance(model, BaseAlgorithm):
        loaded, settings, source = model, None, type(model).__name__
    else:
        loaded, path, settings = load(model)
        source = str(path)
    layout = layout_of(loaded, settings, past_actions, source=source)
    normalize = Normalization(layout)

    def act(inputs: dict[str, np.ndarray]) -> np.ndarray:
        return loaded.policy.predict(normalize(inputs), deterministic=True)[0]

    return ContextController(layout, act, scaled=True)


def _literal(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def make_env(env_id: str, env_kwargs: dict[str, Any] | None = None) -> gym.Env:
    """The unwrapped task env (the one the controller reads raw): ``conther_envs`` registers the UR3 tasks."""
    if env_id.startswith("Fetch"):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    return gym.make(env_id, **(env_kwargs or {}))


def run(
    control: ContextController,
    env: gym.Env,
    rate: float,
    episodes: int = 5,
    seed: int = 0,
    pace: bool = True,
) -> dict[str, Any]:
    """
    Rehearse ``control`` on ``env`` in real time, under a servo loop of ``rate`` ticks a second.

    The policy acts once an env step (``env.unwrapped.dt``: 40 ms, 25 Hz, on the UR3 tasks), in the first tick
    of the step; the action is then held for the step's other ticks, as a UR controller holds a ``speedj``.
    Each policy tick reads the raw observation, asks the controller for an action and steps the simulated arm;
    the controller's time counts against the tick's budget (1 / rate: a miss when it takes longer), the
    simulated step stands in for the arm's I/O and is timed apart. ``pace=False`` runs as fast as it can.
    """
    period = 1.0 / rate
    ticks_per_step = max(1, round(float(getattr(env.unwrapped, "dt", period)) / period))
    act_s, step_s, misses, successes, steps = [], [], 0, [], 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        control.reset()
        done, info = False, dict[str, Any]()
        deadline = time.perf_counter()
        while not done:
            start = time.perf_counter()
            action = control.act(obs)
            acted = time.perf_counter()
            obs, _, terminated, truncated, info = env.step(action)
            act_s.append(acted - start)
            step_s.append(time.perf_counter() - acted)
            misses += int(acted - start > period)
            done, steps = terminated or truncated, steps + 1
            if pace:  # the step's other ticks hold the action
                deadline += ticks_per_step * period
                wait = deadline - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    deadline = time.perf_counter()  # late: the next step starts now, not in a burst
        successes.append(float(info.get("is_success", 0.0)))
    return {
        "rate": rate,
        "budget_ms": 1e3 * period,
        "ticks_per_step": ticks_per_step,
        "policy_steps": steps,
        "ticks": steps * ticks_per_step,
        "controller_ms": percentiles(np.array(act_s)),
        "env_step_ms": percentiles(np.array(step_s)),
        "deadline_misses": misses,
        "final_success": float(np.mean(successes)) if successes else float("nan"),
        "episodes": episodes,
    }


def _run_command(args: argparse.Namespace) -> int:
    if str(args.model).endswith(".onnx"):
        control = ContextController.from_onnx(args.model, threads=1)
        backend = "ONNX Runtime"
    else:
        th.set_num_threads(1)
        control = controller(args.model, args.past_actions)
        backend = "torch"
    env_kwargs = {key: _literal(value) for key, value in (item.split(":", 1) for item in args.env_kwargs or [])}
    env = make_env(args.env, env_kwargs)
    layout = control.layout
    print(
        f"{args.model} on {backend}: K={layout.context_len}, past_actions={layout.past_actions}, "
        f"{args.episodes} episodes of {args.env} under a {args.rate:g} Hz loop ({1e3 / args.rate:.1f} ms a tick)",
        flush=True,
    )
    result = run(control, env, args.rate, args.episodes, args.seed, pace=not args.no_pace)
    c, e = result["controller_ms"], result["env_step_ms"]
    print(
        f"the policy once every {result['ticks_per_step']} ticks ({result['policy_steps']} of {result['ticks']} ticks); "
        f"controller: p50 {c['p50']:.3f} ms, p99 {c['p99']:.3f} ms, max {c['max']:.3f} ms against the tick's "
        f"{result['budget_ms']:.1f} ms; deadline misses {result['deadline_misses']} of {result['policy_steps']}"
    )
    print(f"simulated arm step: p50 {e['p50']:.3f} ms, p99 {e['p99']:.3f} ms (stands in for the arm's I/O)")
    print(f"final-step success: {result['final_success']:.2f} over {result['episodes']} episodes")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    description = "A trained model on a control loop: ONNX export and a real-time rehearsal against the simulated arm."
    parser = argparse.ArgumentParser(prog="python -m sb3_conther.deploy", description=description)
    commands = parser.add_subparsers(dest="command", required=True)
    exporting = commands.add_parser("export", help="the deterministic actor as ONNX, with its JSON layout beside it")
    exporting.add_argument("model", help="a saved zip, or an RL Zoo run folder")
    exporting.add_argument("--out", required=True, type=Path, help="the .onnx file to write (its .json goes beside it)")
    exporting.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    exporting.add_argument(
        "--exporter",
        choices=["dynamo", "torchscript"],
        default="dynamo",
        help="torch.export's exporter (default; the faster graph) or TorchScript's (the faster export)",
    )
    running = commands.add_parser("run", help="rehearse the controller against the simulated arm at wall-clock pace")
    running.add_argument("--model", required=True, help="an exported .onnx (ONNX Runtime), or a zip / run folder (torch)")
    running.add_argument("--env", required=True, help="the task, e.g. UR3Reach-v0")
    running.add_argument("--env-kwargs", nargs="*", metavar="KEY:VALUE", help="the task's settings, as rl_zoo3's")
    running.add_argument(
        "--rate", type=float, default=125.0, help="the servo loop's ticks a second (125: UR CB3, 500: e-Series)"
    )
    running.add_argument("--episodes", type=int, default=5)
    running.add_argument("--seed", type=int, default=0)
    running.add_argument("--no-pace", action="store_true", help="tick as fast as possible (latency only)")
    running.add_argument("--json", help="also write the figures to this file")
    for sub in (exporting, running):
        sub.add_argument(
            "--past-actions",
            action=argparse.BooleanOptionalAction,
            default=None,
            help="only for a windowed model saved before sb3_conther recorded its window's settings (0.3.x), without "
            "its run's config.yml: whether it trained with ContextWindowWrapper(past_actions=True)",
        )
    args = parser.parse_args(argv)
    try:
        if args.command == "export":
            onnx_path, json_path = export(args.model, args.out, args.past_actions, args.opset, args.exporter == "dynamo")
            layout = Layout.from_json(json_path.read_text())
            print(
                f"wrote {onnx_path} (checked with onnx.checker) and {json_path}: inputs "
                + ", ".join(f"{key} {('batch', *layout.input_shapes[key])}" for key in layout.keys)
                + f"; action (batch, {layout.action_dim}) in [-1, 1]; K={layout.context_len}, "
                f"past_actions={layout.past_actions}"
            )
            return 0
        if args.command == "run" and str(args.model).endswith(".onnx") and args.past_actions is not None:
            raise ValueError("an exported .onnx carries its past_actions in its .json: drop --past-actions")
        return _run_command(args)
    except (ValueError, FileNotFoundError, LayoutError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
