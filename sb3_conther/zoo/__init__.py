"""RL Zoo integration: ``--algo conther``, Optuna over context/transformer/HER, trial reloads, videos.

``register()`` is idempotent and must run before rl_zoo3 parses its arguments (``--algo`` choices
are fixed then). ``main()`` is what ``zoo_plugin.py`` calls::

    python zoo_plugin.py train --algo conther --env UR3Reach-v0 -conf hyperparams/conther_v1.yml
    python zoo_plugin.py enjoy --algo conther --env UR3Reach-v0 -f logs/ --no-render
    python zoo_plugin.py record_video --algo conther --env UR3Reach-v0 -f logs/ -n 100

YAML files name sb3_conther's classes by dotted path, which rl_zoo3 resolves; the rest is :mod:`sb3_conther.zoo.patches`.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import io
import os
import runpy
import signal
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import optuna
import rl_zoo3
from rl_zoo3 import exp_manager
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import ALGOS, get_class_by_name, get_wrapper_class
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import ProgressBarCallback

import sb3_conther
from sb3_conther.conther import CONTHER
from sb3_conther.core.buffers import ContextHerReplayBuffer, check_replay_buffer
from sb3_conther.core.policies import POLICY_ALIAS
from sb3_conther.core.wrappers import window_len_of
from sb3_conther.data import HYPERPARAMS
from sb3_conther.protocol.callbacks import EpochEvalCallback, ResumedProgressBar
from sb3_conther.zoo import patches as zoo_patches

CONTEXT_LENS = (2, 4, 6, 8, 10)
#: CONTHER's own constructor arguments; a YAML run with ``--algo td3`` (or ddpg) leaves them out.
CONTHER_ONLY_KEYS = ("action_l2", "actor_q", "target_update", "exploration_noise")
HEAD_ARCHS = {"small": [64, 64, 64], "medium": [128, 128, 128], "big": [256, 256, 256], "verybig": [512, 512, 512]}
#: The transformer settings the search tunes (policy_kwargs of TransformerTD3Policy).
TUNED_TRANSFORMER_SETTINGS = ("d_model", "n_heads", "n_layers", "ff_dim", "gated")
#: Trial parameters that only a context trial has: they tell its params from rl_zoo3's own samplers'.
TRANSFORMER_KEYS = frozenset({*TUNED_TRANSFORMER_SETTINGS, "context_len"})
#: The nested settings a trial refines rather than replaces (rl_zoo3 would replace them whole).
NESTED_KEYS = ("policy_kwargs", "replay_buffer_kwargs")
#: zoo_plugin.py's commands: the rl_zoo3 module of each, whose function of the command's name runs it.
COMMANDS = {name: f"rl_zoo3.{name}" for name in ("train", "enjoy", "record_video")}
COMMANDS |= {name: f"rl_zoo3.plots.{name}" for name in ("plot_train", "all_plots", "plot_from_file")}


def register(command: str | None = None) -> None:
    """Make ``--algo conther`` and the context YAMLs work in rl_zoo3 for ``command`` (see :mod:`sb3_conther.zoo.patches`)."""
    import conther_envs  # noqa: F401  (registers the UR3 envs; --gym-packages conther_envs does the same)

    plugin = zoo_patches.Plugin(CONTHER, ContextExperimentManager, convert_context_params, TRANSFORMER_KEYS)
    zoo_patches.install(plugin, command)


def sample_context_params(trial: optuna.Trial, algo: str, windowed: bool, relabels: bool) -> dict[str, Any]:
    """Suggest the TD3, transformer, context and HER parameters of one trial (raw trial values)."""
    params: dict[str, Any] = {
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 0.005, 0.1, log=True),
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 3e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 6, 9),
        "tau": trial.suggest_float("tau", 0.002, 0.08, log=True),
        "head": trial.suggest_categorical("head", list(HEAD_ARCHS)),
        "d_model": trial.suggest_categorical("d_model", [32, 64, 128]),
        "n_heads": trial.suggest_categorical("n_heads", [1, 2, 4]),
        "n_layers": trial.suggest_int("n_layers", 1, 2),
        "ff_dim": trial.suggest_categorical("ff_dim", [64, 128, 256]),
        "gated": trial.suggest_categorical("gated", [False, True]),
    }
    if algo == "conther":
        params["action_l2"] = trial.suggest_categorical("action_l2", [0.0, 0.1, 1.0])
    if windowed:
        params["context_len"] = trial.suggest_categorical("context_len", list(CONTEXT_LENS))
    if relabels:
        params["n_sampled_goal"] = trial.suggest_int("n_sampled_goal", 1, 8)
        params["goal_selection_strategy"] = trial.suggest_categorical(
            "goal_selection_strategy", ["future", "final", "episode", "next"]
        )
    return params


def convert_context_params(params: dict[str, Any]) -> dict[str, Any]:
    """Trial values -> model hyperparameters (``context_len`` stays a key: it configures the env wrapper)."""
    out: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {key: {} for key in NESTED_KEYS}
    for key, value in params.items():
        if key == "one_minus_gamma":
            out["gamma"] = 1 - value
        elif key == "batch_size_pow":
            out["batch_size"] = 2**value
        elif key == "head":
            nested["policy_kwargs"]["net_arch"] = HEAD_ARCHS[value]
        elif key in TUNED_TRANSFORMER_SETTINGS:
            nested["policy_kwargs"][key] = value
        elif key in ("n_sampled_goal", "goal_selection_strategy"):
            nested["replay_buffer_kwargs"][key] = value
        else:
            out[key] = value
    return {**out, **{key: kwargs for key, kwargs in nested.items() if kwargs}}


def _context_wrapper_spec(spec: Any, context_len: int) -> list[dict[str, dict[str, Any]]]:
    """A YAML ``env_wrapper`` value (a name, a {name: kwargs} dict, or a list of them) as a list of {name: kwargs},
    with ContextWindowWrapper's context_len replaced."""
    if spec is None:
        return []
    out = []
    for entry in spec if isinstance(spec, list) else [spec]:
        name, kwargs = next(iter(entry.items())) if isinstance(entry, dict) else (str(entry), None)
        kwargs = dict(kwargs or {})
        if name.endswith("ContextWindowWrapper"):
            kwargs["context_len"] = context_len
        out.append({name: kwargs})
    return out


def _resolve_buffer_class(value: Any) -> Any:
    """
    A YAML ``replay_buffer_class`` string as a class, where rl_zoo3 would ``eval`` it in exp_manager's globals
    (exp_manager.py:480), which know only its own imports: a dotted path (``sb3_conther.ContextHerReplayBuffer``)
    goes through its ``get_class_by_name``, a bare sb3_conther name (YAML files before 0.2.0) through the package's
    ``__all__``. Anything else is left to rl_zoo3 (``HerReplayBuffer``, ``dict(...)``).
    """
    if not isinstance(value, str):
        return value
    name = value.strip()
    if name.isidentifier() and name in sb3_conther.__all__:
        return getattr(sb3_conther, name)
    if "." in name and "(" not in name:
        return get_class_by_name(name)
    return value


def _uses_context(hyperparams: dict[str, Any]) -> bool:
    """Whether a YAML entry (after rl_zoo3's pre-processing) uses sb3_conther's policy or buffer."""
    policy = hyperparams.get("policy", "")
    buffer_class = hyperparams.get("replay_buffer_class")
    return (
        policy == POLICY_ALIAS
        or (isinstance(policy, type) and policy.__module__.startswith("sb3_conther."))
        or (isinstance(buffer_class, type) and issubclass(buffer_class, ContextHerReplayBuffer))
    )


def packaged_config(config: str, algo: str) -> str:
    """
    rl_zoo3's ``-conf`` value, understanding the names of the YAML files shipped in :data:`sb3_conther.data.HYPERPARAMS`.

    An existing file or a Python module name is taken as it is; a bare ``name`` is ``name.yml`` here if there is one,
    else (like a bare ``name.yml`` that is no file here) the package's ``name.yml``; a bare name that is none of these
    and no importable module is refused in one line that lists the shipped names. rl_zoo3's default,
    ``<rl_zoo3>/hyperparams/<algo>.yml``, becomes the package's ``conther_v1.yml`` for ``--algo conther``.
    """
    path = Path(config)
    if path.is_file():
        return config
    zoo_root = Path(rl_zoo3.__file__).parent
    if algo == "conther" and path in (zoo_root / "hyperparams/conther.yml", zoo_root.parent / "hyperparams/conther.yml"):
        return str(HYPERPARAMS / "conther_v1.yml")
    if path.parent == Path(".") and path.suffix in ("", ".yml", ".yaml") and not config.startswith("."):
        if not path.suffix and Path(f"{config}.yml").is_file():
            return f"{config}.yml"  # a file here comes first
        shipped = HYPERPARAMS / f"{path.stem}.yml"
        if shipped.is_file():
            return str(shipped)
        # rl_zoo3 imports any other -conf value as a Python module: a bare name that is none is a typo, said in one line.
        if path.suffix or importlib.util.find_spec(config) is None:
            names = sorted(p.stem for p in HYPERPARAMS.glob("*.yml"))
            raise SystemExit(f"-conf {config}: no such file here, and the package ships none by that name; its files: {names}")
    return config


#: The line before which rl_zoo3's ``read_hyperparameters`` prints the whole set (exp_manager.py, 2.9.2).
_HYPERPARAMETER_DUMP = "Default hyperparameters for environment"


class ContextExperimentManager(ExperimentManager):
    """
    rl_zoo3's ExperimentManager, for YAML files that use sb3_conther's policy and buffer.

    - ``--algo td3`` (or any algorithm but CONTHER) runs a CONTHER YAML without CONTHER's own keys.
    - ``-optimize`` samples the TD3, transformer, window and HER parameters (:func:`sample_context_params`) and
      merges them into the YAML's ``policy_kwargs`` and ``replay_buffer_kwargs`` (rl_zoo3's own sampler recognises
      HER only by ``== HerReplayBuffer`` and replaces ``policy_kwargs`` with ``{net_arch}``); ``train_freq`` and
      ``gradient_steps`` stay as the YAML states them.
    - ``--storage/--study-name/--trial-id`` reloads such a trial with the YAML's own settings kept
      (``concat_last_step``, the buffer class) and the trial's window length on the env wrapper.
    - ``EpochEvalCallback`` writes next to the run's model, with resumable checkpoints per (env, seed), deleted only
      once the model is saved.
    - ``-conf`` also names the YAML files shipped in the package (:func:`packaged_config`).
    """

    config: str
    env_wrapper: Callable | None
    env_kwargs: dict[str, Any]
    eval_env_kwargs: dict[str, Any]
    _env_wrapper_spec: Any = None
    _trial_nested: dict[str, dict[str, Any]] | None = None
    _windowed: bool | None = None

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        self.config = packaged_config(self.config, self.algo)
        self._trial_nested = {}
        # rl_zoo3 pretty-prints every hyperparameter at each start (30 lines and more); they all go to the run's
        # config.yml anyway: one line here instead, and rl_zoo3's other lines as they were.
        printed = io.StringIO()
        try:
            with contextlib.redirect_stdout(printed):
                hyperparams, saved = super().read_hyperparameters()
        finally:
            sys.stdout.write(printed.getvalue().split(_HYPERPARAMETER_DUMP)[0])
        print(f"{len(saved)} hyperparameters for {self.env_name.gym_id} (all in the run's config.yml)", flush=True)
        # rl_zoo3 merges a reloaded trial with dict.update (exp_manager.py:362): the trial's policy_kwargs
        # would replace the YAML's whole, concat_last_step included. Merge them one level down instead,
        # unless --hyperparams set the key (the command line wins, as in rl_zoo3).
        custom = self.custom_hyperparams or {}
        for key, trial_value in (self._trial_nested or {}).items():
            if key in custom:
                continue
            base = hyperparams.get(key) or {}
            if isinstance(base, str):
                base = eval(base, vars(exp_manager))  # as rl_zoo3 itself reads it (exp_manager.py:480)
            hyperparams[key] = saved[key] = {**base, **trial_value}
        # An OrderedDict sorted by key, as rl_zoo3 builds it: config.yml comes out as rl_zoo3 writes it.
        return hyperparams, OrderedDict(sorted(saved.items()))

    def load_trial(self, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True) -> dict[str, Any]:
        params = super().load_trial(storage, study_name, trial_id, convert)
        if convert and TRANSFORMER_KEYS & set(params.get("policy_kwargs", {})):
            self._trial_nested = {key: params.pop(key) for key in NESTED_KEYS if key in params}
        return params

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> Any:
        self._env_wrapper_spec = hyperparams.get("env_wrapper")
        if not issubclass(ALGOS[self.algo], CONTHER):
            # The same YAML runs with TD3's actor loss and target schedule: CONTHER's own keys would be a TypeError.
            dropped = {key: hyperparams.pop(key) for key in CONTHER_ONLY_KEYS if key in hyperparams}
            if dropped:
                print(f"sb3_conther: --algo {self.algo} has no {sorted(dropped)}; left out {dropped} (TD3's own behaviour)")
        if "replay_buffer_class" in hyperparams:
            hyperparams["replay_buffer_class"] = _resolve_buffer_class(hyperparams["replay_buffer_class"])
        # A reloaded context trial's window length configures the env wrapper, not the model.
        context_len = hyperparams.pop("context_len", None)
        processed, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if context_len is not None:
            env_wrapper = self._context_env(context_len)
        return processed, env_wrapper, callbacks, vec_env_wrapper

    def _context_env(self, context_len: int) -> Callable | None:
        """The YAML's env wrapper with a window of ``context_len``; the trajectory tasks' update period becomes K/2 steps
        too (tied to the context, as in the paper)."""
        if "update_every" in self.env_kwargs:
            self.env_kwargs = {**self.env_kwargs, "update_every": max(1, context_len // 2)}
            self.eval_env_kwargs = {**self.eval_env_kwargs, "update_every": max(1, context_len // 2)}
        return get_wrapper_class({"env_wrapper": _context_wrapper_spec(self._env_wrapper_spec, context_len)})

    def learn(self, model: BaseAlgorithm) -> None:
        check_replay_buffer(model)
        # The epoch metrics go next to the run's model and monitor files.
        for callback in self._epoch_callbacks():
            if callback.log_path is None:
                callback.log_path = self.save_path
            if callback.checkpoint_dir is None:
                # One place per (env, seed) that outlives the run folder: the same command started
                # again after a crash or a kill continues from its last epoch instead of restarting.
                callback.checkpoint_dir = os.path.join(self.log_path, f"{self.env_name}_seed{self.seed}.checkpoints")
            callback.remove_checkpoints_after_save = True  # rl_zoo3's train saves the model after learn: see below
        super().learn(model)

    def create_callbacks(self) -> None:
        super().create_callbacks()
        # rl_zoo3's progress bar (--progress) counts what is left; ours the whole budget, from a resumed run's steps.
        self.callbacks = [ResumedProgressBar() if type(item) is ProgressBarCallback else item for item in self.callbacks]

    def save_trained_model(self, model: BaseAlgorithm) -> None:
        # A whole run's checkpoints go only once its model is on disk: killed before that, it resumes from them.
        super().save_trained_model(model)
        for callback in self._epoch_callbacks():
            callback.remove_checkpoints()

    def _epoch_callbacks(self) -> list[EpochEvalCallback]:
        return [callback for callback in self.callbacks if isinstance(callback, EpochEvalCallback)]

    def _env_is_windowed(self) -> bool:
        """Whether the YAML's env carries a window (asked of one env built as the runs build it)."""
        if self._windowed is None:
            env = self.create_envs(1, no_log=True)
            self._windowed = window_len_of(env.observation_space) is not None
            env.close()
        return self._windowed

    def objective(self, trial: optuna.Trial) -> float:
        base = self._hyperparams
        if not _uses_context(base):
            return super().objective(trial)
        windowed = self._env_is_windowed()
        buffer_class = base.get("replay_buffer_class")
        relabels = (
            isinstance(buffer_class, type)
            and issubclass(buffer_class, ContextHerReplayBuffer)
            and (base.get("replay_buffer_kwargs") or {}).get("n_sampled_goal", 4) > 0
        )
        original_wrapper = self.env_wrapper
        original_env_kwargs, original_eval_kwargs = self.env_kwargs, self.eval_env_kwargs

        def sampler(trial: optuna.Trial) -> dict[str, Any]:
            sampled = convert_context_params(sample_context_params(trial, self.algo, windowed, relabels))
            context_len = sampled.pop("context_len", None)
            if context_len is not None:
                self.env_wrapper = self._context_env(context_len)
                if "update_every" in self.env_kwargs:
                    trial.set_user_attr("env_kwargs", self.env_kwargs)  # what a reload needs
            for key in NESTED_KEYS:
                if key in sampled:
                    sampled[key] = {**(base.get(key) or {}), **sampled[key]}
            sampled.setdefault("policy_kwargs", base.get("policy_kwargs") or {})
            return sampled

        try:
            with zoo_patches.sampling_with(sampler):
                return super().objective(trial)
        finally:
            self.env_wrapper = original_wrapper
            self.env_kwargs, self.eval_env_kwargs = original_env_kwargs, original_eval_kwargs


def offscreen_gl() -> None:
    """
    Choose an offscreen OpenGL backend for MuJoCo (read once, at its import) when there is no display and none was
    chosen: EGL, which works without a display or GPU (Mesa's software EGL); ``MUJOCO_GL=osmesa`` picks OSMesa instead.
    """
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("MUJOCO_GL", "egl")


def exit_with_parent() -> None:
    """
    Exit as soon as the process whose pid is in ``SB3_CONTHER_PARENT_PID`` (a comparison or a study worker) has died.

    Otherwise a killed worker would leave its run training while the queue hands the same run to another
    worker, two processes writing one run folder. Such a run ignores Ctrl-C (SIGINT): its parent stops it.
    Without that variable this does nothing.
    """
    parent = os.environ.pop("SB3_CONTHER_PARENT_PID", None)  # popped: this process's own children are not watched
    if not parent:
        return
    # A terminal's Ctrl-C reaches the whole process group; the parent stops this run itself (SIGTERM) and says
    # where it stopped. Left to rl_zoo3, Ctrl-C would end the training quietly and save the model as if finished.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == int(parent):
            time.sleep(1.0)
        os._exit(70)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def main(argv: Sequence[str] | None = None) -> None:
    """``zoo_plugin.py <command> [rl_zoo3 options]``: rl_zoo3's CLI with sb3_conther registered."""
    args = list(sys.argv[1:] if argv is None else argv)
    exit_with_parent()  # started by a comparison or study worker: do not outlive it
    if args and args[0] == "record_video":
        offscreen_gl()  # before register() imports MuJoCo
    register(args[0] if args else None)
    if not args or args[0] not in COMMANDS:
        given = args[0] if args else "nothing"
        raise SystemExit(f"the first argument must be a command, one of {sorted(COMMANDS)}; got {given}.")
    command = args.pop(0)
    sys.argv = [f"zoo_plugin.py {command}", *args]
    if command == "record_video":
        # rl_zoo3.record_video is a script (all its code under `if __name__ == "__main__"`): run it as one.
        runpy.run_module(COMMANDS[command], run_name="__main__", alter_sys=True)
    else:  # imported only now: the plots' modules load matplotlib, pandas and seaborn
        getattr(importlib.import_module(COMMANDS[command]), command)()
