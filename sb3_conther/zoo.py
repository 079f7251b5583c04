"""RL Zoo integration: ``--algo conther``, YAML names, Optuna over context/transformer/HER, predict-only enjoy.

``register()`` is idempotent and must run before rl_zoo3 parses its arguments (``--algo`` choices
are fixed then). ``main()`` is what ``zoo_plugin.py`` calls::

    python zoo_plugin.py train --algo conther --env UR3Reach-v0 -conf hyperparams/conther_v1.yml
    python zoo_plugin.py enjoy --algo conther --env UR3Reach-v0 -f logs/ --no-render
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import optuna
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_conther.buffers import ContextHerReplayBuffer, GoalStrategy
from sb3_conther.callbacks import EpochEvalCallback
from sb3_conther.compare import exit_with_parent
from sb3_conther.conther import CONTHER
from sb3_conther.policies import TransformerTD3Policy
from sb3_conther.sac_policies import TransformerSACPolicy, TransformerTQCPolicy
from sb3_conther.wrappers import ContextWindowWrapper

#: Names YAML strings may use (``replay_buffer_class: ContextHerReplayBuffer``, ...).
YAML_NAMES: dict[str, Any] = {
    "ContextHerReplayBuffer": ContextHerReplayBuffer,
    "ContextWindowWrapper": ContextWindowWrapper,
    "TransformerTD3Policy": TransformerTD3Policy,
    "TransformerSACPolicy": TransformerSACPolicy,
    "TransformerTQCPolicy": TransformerTQCPolicy,
    "EpochEvalCallback": EpochEvalCallback,
    "GoalStrategy": GoalStrategy,
    "CONTHER": CONTHER,
}

CONTEXT_LENS = (2, 4, 6, 8, 10)
#: CONTHER's own constructor arguments; a YAML run with ``--algo td3`` (or ddpg) leaves them out.
CONTHER_ONLY_KEYS = ("action_l2", "actor_q", "target_update")
HEAD_ARCHS = {"small": [64, 64, 64], "medium": [128, 128, 128], "big": [256, 256, 256], "verybig": [512, 512, 512]}


def register() -> None:
    """Add ``conther`` to rl_zoo3's algorithms, YAML names to its namespace, and its Optuna sampler."""
    import rl_zoo3.exp_manager as exp_manager
    import rl_zoo3.hyperparams_opt as hyperparams_opt
    import rl_zoo3.train as zoo_train
    import rl_zoo3.utils as zoo_utils

    import conther_envs  # noqa: F401  (registers the UR3 envs)

    zoo_utils.ALGOS["conther"] = CONTHER
    for name, obj in YAML_NAMES.items():
        # rl_zoo3 evals policy_kwargs / replay_buffer_class strings in exp_manager's globals.
        setattr(exp_manager, name, obj)
    hyperparams_opt.HYPERPARAMS_SAMPLER.setdefault("conther", hyperparams_opt.HYPERPARAMS_SAMPLER["td3"])
    hyperparams_opt.HYPERPARAMS_CONVERTER["conther"] = convert_context_params  # type: ignore[assignment]
    zoo_train.ExperimentManager = ContextExperimentManager  # type: ignore[misc]


# ---------------------------------------------------------------------------------------------- Optuna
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
    policy_kwargs: dict[str, Any] = {}
    buffer_kwargs: dict[str, Any] = {}
    for key, value in params.items():
        if key == "one_minus_gamma":
            out["gamma"] = 1 - value
        elif key == "batch_size_pow":
            out["batch_size"] = 2**value
        elif key == "head":
            policy_kwargs["net_arch"] = HEAD_ARCHS[value]
        elif key in ("d_model", "n_heads", "n_layers", "ff_dim", "gated"):
            policy_kwargs[key] = value
        elif key in ("n_sampled_goal", "goal_selection_strategy"):
            buffer_kwargs[key] = value
        else:
            out[key] = value
    if policy_kwargs:
        out["policy_kwargs"] = policy_kwargs
    if buffer_kwargs:
        out["replay_buffer_kwargs"] = buffer_kwargs
    return out


def _wrapper_entries(spec: Any) -> list[tuple[str, dict[str, Any]]]:
    """A YAML ``env_wrapper`` value (a name, a {name: kwargs} dict, or a list of them) as (name, kwargs) pairs."""
    if spec is None:
        return []
    entries = spec if isinstance(spec, list) else [spec]
    return [(next(iter(e)), dict(e[next(iter(e))] or {})) if isinstance(e, dict) else (str(e), {}) for e in entries]


def _is_context_wrapper(name: str) -> bool:
    return name.endswith("ContextWindowWrapper")


def _context_wrapper_spec(spec: Any, context_len: int) -> list[dict[str, dict[str, Any]]]:
    """The YAML ``env_wrapper`` entry with ContextWindowWrapper's context_len replaced."""
    return [
        {name: {**kwargs, "context_len": context_len} if _is_context_wrapper(name) else kwargs}
        for name, kwargs in _wrapper_entries(spec)
    ]


def _window_in(spec: Any) -> bool:
    """Whether the YAML's wrappers give the env a window of more than one step."""
    return any(_is_context_wrapper(name) and int(kwargs.get("context_len", 6)) > 0 for name, kwargs in _wrapper_entries(spec))


def _exp_manager_base() -> type:
    from rl_zoo3.exp_manager import ExperimentManager

    return ExperimentManager


class ContextExperimentManager(_exp_manager_base()):  # type: ignore[misc]
    """
    rl_zoo3's ExperimentManager, taught the context parameters when tuning with Optuna.

    rl_zoo3's own sampler recognises HER only by ``== HerReplayBuffer`` and replaces
    ``policy_kwargs`` with ``{net_arch}``; for a YAML that uses the context policy or
    ContextHerReplayBuffer this manager samples the TD3, transformer, window and HER parameters
    and merges them into the YAML's ``policy_kwargs`` and ``replay_buffer_kwargs``. The
    training protocol (``train_freq``, ``gradient_steps``) is kept as the YAML states it.
    """

    _env_wrapper_spec: Any = None
    env_wrapper: Callable | None
    env_kwargs: dict[str, Any]
    eval_env_kwargs: dict[str, Any]

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> Any:
        from rl_zoo3.utils import ALGOS

        self._env_wrapper_spec = hyperparams.get("env_wrapper")
        if not issubclass(ALGOS[self.algo], CONTHER):
            # The same YAML runs with TD3's actor loss and target schedule: CONTHER's own keys would be a TypeError.
            dropped = {key: hyperparams.pop(key) for key in CONTHER_ONLY_KEYS if key in hyperparams}
            if dropped:
                print(f"sb3_conther: --algo {self.algo} has no {sorted(dropped)}; left out {dropped} (TD3's own behaviour)")
        return super()._preprocess_hyperparams(hyperparams)

    def learn(self, model: BaseAlgorithm) -> None:
        # The epoch metrics go next to the run's model and monitor files.
        for callback in self.callbacks:
            if not isinstance(callback, EpochEvalCallback):
                continue
            if callback.log_path is None:
                callback.log_path = self.save_path
            if callback.checkpoint_dir is None:
                # One place per (env, seed) that outlives the run folder: the same command started
                # again after a crash or a kill continues from its last epoch instead of restarting.
                callback.checkpoint_dir = os.path.join(self.log_path, f"{self.env_name}_seed{self.seed}.checkpoints")
        super().learn(model)

    def _uses_context(self) -> bool:
        base = self._hyperparams
        policy = base.get("policy", "")
        # SAC and TQC share the sampled settings (gamma, learning rate, batch, tau, heads, transformer,
        # window, relabelling); their entropy coefficient stays the YAML's (auto).
        return self.algo in ("conther", "td3", "sac", "tqc") and (
            policy in ("ContextTransformerPolicy", TransformerTD3Policy, TransformerSACPolicy, TransformerTQCPolicy)
            or base.get("replay_buffer_class") is ContextHerReplayBuffer
        )

    def objective(self, trial: optuna.Trial) -> float:
        if not self._uses_context():
            return super().objective(trial)
        from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER
        from rl_zoo3.utils import get_wrapper_class

        base = self._hyperparams
        windowed = _window_in(self._env_wrapper_spec)
        relabels = (
            base.get("replay_buffer_class") is ContextHerReplayBuffer
            and (base.get("replay_buffer_kwargs") or {}).get("n_sampled_goal", 4) > 0
        )
        original_sampler, original_wrapper = HYPERPARAMS_SAMPLER[self.algo], self.env_wrapper
        original_env_kwargs, original_eval_kwargs = self.env_kwargs, self.eval_env_kwargs

        def sampler(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
            sampled = convert_context_params(sample_context_params(trial, self.algo, windowed, relabels))
            context_len = sampled.pop("context_len", None)
            if context_len is not None:
                self.env_wrapper = get_wrapper_class(
                    {"env_wrapper": _context_wrapper_spec(self._env_wrapper_spec, context_len)}
                )
                if "update_every" in original_env_kwargs:
                    # The paper ties the trajectory tasks' update period to the context: K/2 steps.
                    self.env_kwargs = {**original_env_kwargs, "update_every": max(1, context_len // 2)}
                    self.eval_env_kwargs = {**original_eval_kwargs, "update_every": max(1, context_len // 2)}
                    trial.set_user_attr("env_kwargs", self.env_kwargs)  # what a reload of this trial needs
            sampled["policy_kwargs"] = {**(base.get("policy_kwargs") or {}), **sampled.get("policy_kwargs", {})}
            if "replay_buffer_kwargs" in sampled:
                sampled["replay_buffer_kwargs"] = {
                    **(base.get("replay_buffer_kwargs") or {}),
                    **sampled["replay_buffer_kwargs"],
                }
            return sampled

        HYPERPARAMS_SAMPLER[self.algo] = sampler
        try:
            return super().objective(trial)
        finally:
            HYPERPARAMS_SAMPLER[self.algo] = original_sampler
            self.env_wrapper = original_wrapper
            self.env_kwargs, self.eval_env_kwargs = original_env_kwargs, original_eval_kwargs


# ---------------------------------------------------------------------------------------------- enjoy
class _PredictOnlyLoader:
    """Loads a model with a one-step replay buffer: enjoy only predicts (rl_zoo3 does this for td3 only)."""

    def __init__(self, algo_class: type[BaseAlgorithm]) -> None:
        self.algo_class = algo_class

    def load(self, *args: Any, **kwargs: Any) -> BaseAlgorithm:
        kwargs.setdefault("buffer_size", 1)
        return self.algo_class.load(*args, **kwargs)


def _enjoy() -> None:
    import rl_zoo3.enjoy as zoo_enjoy
    import rl_zoo3.utils as zoo_utils

    zoo_enjoy.ALGOS = {**zoo_utils.ALGOS, "conther": _PredictOnlyLoader(CONTHER)}  # type: ignore[dict-item]
    zoo_enjoy.enjoy()


def _commands() -> dict[str, Callable[[], None]]:
    from rl_zoo3.plots import all_plots, plot_from_file, plot_train
    from rl_zoo3.train import train

    return {
        "train": train,
        "enjoy": _enjoy,
        "plot_train": plot_train,
        "all_plots": all_plots,
        "plot_from_file": plot_from_file,
    }


def main(argv: Sequence[str] | None = None) -> None:
    """``zoo_plugin.py <command> [rl_zoo3 options]``: rl_zoo3's CLI with sb3_conther registered."""
    args = list(sys.argv[1:] if argv is None else argv)
    exit_with_parent()  # started by a comparison or study worker: do not outlive it
    register()
    commands = _commands()
    if not args or args[0] not in commands:
        given = args[0] if args else "nothing"
        raise SystemExit(f"zoo_plugin.py: the first argument must be one of {sorted(commands)}, got {given}.")
    command = args.pop(0)
    sys.argv = [f"zoo_plugin.py {command}", *args]
    commands[command]()
