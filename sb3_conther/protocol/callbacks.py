"""The paper's epoch protocol as an SB3 callback: validation every N training episodes, metrics per epoch."""

from __future__ import annotations

import csv
import math
import os
import shutil
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize, sync_envs_normalization, unwrap_vec_normalize
from tqdm.rich import tqdm

from sb3_conther import legacy
from sb3_conther.core.buffers import check_replay_buffer
from sb3_conther.core.wrappers import ContextWindowWrapper, window_len_of
from sb3_conther.protocol.checkpoint import EnvsNotPicklable, latest_checkpoint, load_checkpoint, save_checkpoint

#: What :meth:`EpochEvalCallback.validate` measures: success and reward, then the diagnostics of the actor.
VALIDATION_METRICS = ("success_rate", "final_success_rate", "mean_reward", "mean_episode_return")
#: What the validation episodes tell about the policy and its critic (:meth:`EpochEvalCallback.validate`).
DIAGNOSTICS = ("mean_abs_action", "saturated_share", "q_start", "start_return", "overestimation", "final_distance")
#: A component of the actor's action in [-1, 1] beyond this is counted as saturated at tanh's bounds.
SATURATED = 0.95
#: Columns of ``epochs.csv``, one row per epoch.
EPOCH_FIELDS = ("epoch", "timesteps", "episodes", *VALIDATION_METRICS, "actor_loss", "critic_loss", *DIAGNOSTICS)
#: The actor loss's two terms (CONTHER.train logs them as train/actor_l2 and train/actor_q), per epoch
#: through SB3's logger only: epochs.csv keeps 0.2.0's columns, which the committed results use.
ACTOR_TERMS = {"actor_penalty": "train/actor_l2", "actor_q": "train/actor_q"}
#: The training env's VecNormalize settings that the validation env's copies.
_NORMALIZE_SETTINGS = ("norm_obs", "clip_obs", "gamma", "epsilon", "norm_obs_keys")


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


class EpochEvalCallback(BaseCallback):
    """
    The epoch protocol of CONTHER (section IV-B): an epoch is ``episodes_per_epoch`` training episodes (each followed
    by the algorithm's gradient steps, ``train_freq=(1, "episode")``), then ``n_eval_episodes`` deterministic
    validation episodes in an env rebuilt from the training env's spec, with the same context window.

    Per epoch it writes a row of ``<log_path>/epochs.csv`` and logs it under ``epoch/`` (dumped at the epoch's end):
    ``success_rate`` (the share of validation *transitions* that are successes, the paper's metric),
    ``final_success_rate`` (of validation episodes successful at their last step), ``mean_reward`` (per validation
    step), ``mean_episode_return``, and the means over the epoch's gradient steps of ``actor_loss`` and
    ``critic_loss``. The logger alone gets the means of ``actor_penalty`` (alpha * mean(mu(s)^2)) and ``actor_q``,
    the two terms of CONTHER's actor loss (TD3 logs neither).

    With ``checkpoint_dir``, each epoch ends with a checkpoint (:mod:`sb3_conther.protocol.checkpoint`); a run started
    again with it continues from the last whole one as if never interrupted. They are deleted once the run has spent
    its budget or is solved (under rl_zoo3's train, once the model is saved), unless ``keep_checkpoints``; a run stopped
    any other way (an exception, Ctrl-C) keeps them.

    :param episodes_per_epoch: Training episodes per epoch (50 in the paper).
    :param n_eval_episodes: Validation episodes after each epoch (10 in the paper).
    :param log_path: Folder of ``epochs.csv``; default: the logger's folder, else the current one.
    :param eval_env: Validation env; None builds one from the training env.
    :param checkpoint_dir: Folder of this run's epoch checkpoints; None saves none and resumes nothing.
    :param keep_checkpoints: Keep the checkpoints after the run has ended normally.
    :param stop_when_solved: Stop training once final-step success has been at least ``solved_success`` for
        this many epochs in a row (None: train to the budget).
    :param solved_success: The final-step success that counts towards ``stop_when_solved`` (1.0: every
        validation episode ends at its goal; 0.9 is the usual bar on FetchPush).
    :param verbose: 1 prints a line per epoch.
    """

    #: This callback's attributes that a resumed run needs (its part of a checkpoint).
    _STATE = ("episodes", "epoch", "history", "_actor_losses", "_critic_losses", "_last_updates", "solved", "_actor_terms")

    def __init__(
        self,
        episodes_per_epoch: int = 50,
        n_eval_episodes: int = 10,
        log_path: str | None = None,
        eval_env: gym.Env | VecEnv | None = None,
        checkpoint_dir: str | None = None,
        keep_checkpoints: bool = False,
        stop_when_solved: int | None = None,
        solved_success: float = 1.0,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose)
        if episodes_per_epoch < 1 or n_eval_episodes < 1:
            raise ValueError(
                f"episodes_per_epoch and n_eval_episodes must be >= 1, got {episodes_per_epoch} and {n_eval_episodes}."
            )
        if stop_when_solved is not None and stop_when_solved < 1:
            raise ValueError(f"stop_when_solved must be None or >= 1 epochs, got {stop_when_solved}.")
        if not 0.0 < solved_success <= 1.0:
            raise ValueError(f"solved_success is a final-step success rate in (0, 1], got {solved_success}.")
        self.checkpoint_dir = checkpoint_dir
        self._checkpointing = True  # False once the envs turned out not to pickle
        self.keep_checkpoints = keep_checkpoints
        #: Leave the checkpoints to whoever saves the model (rl_zoo3's train, through ContextExperimentManager), who
        #: calls :meth:`remove_checkpoints` after it: a run killed between its last epoch and its model's save
        #: then continues from its last checkpoint instead of starting again.
        self.remove_checkpoints_after_save = False
        self.stop_when_solved = stop_when_solved
        self.solved_success = solved_success
        self.solved = False
        self.episodes_per_epoch = episodes_per_epoch
        self.n_eval_episodes = n_eval_episodes
        self.log_path = log_path
        self.eval_env = eval_env
        self.episodes = 0
        self.epoch = 0
        self.history: list[dict[str, float]] = []
        self._actor_losses: list[float] = []
        self._critic_losses: list[float] = []
        self._actor_terms: dict[str, list[float]] = {name: [] for name in ACTOR_TERMS}
        self._last_updates = -1

    def _init_callback(self) -> None:
        # SB3's TD3, SAC and TQC build their buffer with no hook before it: this is the first look at it.
        check_replay_buffer(self.model)
        if self.eval_env is None:
            self.eval_env = self._make_eval_env()
        if self.log_path is None:
            self.log_path = self.model.logger.get_dir() or "."
        os.makedirs(self.log_path, exist_ok=True)
        self.csv_path = os.path.join(self.log_path, "epochs.csv")
        if self.checkpoint_dir is not None:
            self._resume()
        with open(self.csv_path, "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(EPOCH_FIELDS)
            # Epochs of a run begun before the diagnostics existed have none: NaN in their cells.
            writer.writerows([row.get(key, math.nan) for key in EPOCH_FIELDS] for row in self.history)

    def _on_training_start(self) -> None:
        # A budget shorter than what is left of the current epoch writes no epoch at all: say so now.
        spec = self.training_env.get_attr("spec", indices=[0])[0]
        steps = getattr(spec, "max_episode_steps", None)
        if not steps:
            return
        left = int(self.locals.get("total_timesteps", 0)) - self.model.num_timesteps
        if left == 0:  # resumed from its last epoch's checkpoint: nothing to train, nothing to warn about
            return
        if left < 0:
            warnings.warn(
                f"EpochEvalCallback: this run resumed at step {self.model.num_timesteps}, past its budget of "
                f"{self.model.num_timesteps + left} steps: it trains nothing and ends as it is. Start it with the "
                f"budget it was begun with (rl_zoo3's -n), or delete {self.checkpoint_dir} to start afresh.",
                stacklevel=2,
            )
            return
        episodes_to_go = self.episodes_per_epoch - self.episodes % self.episodes_per_epoch
        if left < episodes_to_go * steps:
            warnings.warn(
                f"EpochEvalCallback: this run has {left} env steps left, fewer than the {episodes_to_go} episodes of "
                f"{steps} steps ({episodes_to_go * steps} steps) the next epoch needs: it will validate nothing and "
                "write no epoch (epochs.csv, epoch/* metrics). Raise the budget (rl_zoo3's -n) or shorten the epochs "
                "with episodes_per_epoch (rl_zoo3: --hyperparams \"callback:[{'sb3_conther.EpochEvalCallback': "
                'dict(episodes_per_epoch=2)}]").',
                stacklevel=2,
            )

    def _state(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self._STATE}

    def _resume(self) -> None:
        assert self.checkpoint_dir is not None
        folder = latest_checkpoint(self.checkpoint_dir, verbose=1)
        if folder is None:
            return
        train_env, eval_env, state = load_checkpoint(folder, self.model)  # type: ignore[arg-type]
        assert self.model.replay_buffer is not None  # type: ignore[attr-defined]
        buffer = self.model.replay_buffer  # type: ignore[attr-defined]
        if getattr(buffer, "env", None) is not None:
            buffer.env = None  # HerReplayBuffer.set_env refuses to replace an env it has
            buffer.set_env(train_env)
        self.model.set_env(train_env, force_reset=False)
        self.eval_env = eval_env
        for name, value in legacy.callback_state(state, self._state()).items():
            setattr(self, name, value)
        print(
            f"sb3_conther: resuming from the end of epoch {self.epoch} ({self.model.num_timesteps} steps), "
            f"checkpoint {folder}; delete {self.checkpoint_dir} to start afresh",
            flush=True,
        )

    def _make_eval_env(self) -> VecEnv:
        train_env = self.training_env
        # The raw env's spec: the wrapped one lists wrappers (Monitor) that gym.make cannot rebuild.
        # It lacks max_episode_steps, so the env is made again by id with the same kwargs.
        spec = train_env.get_attr("unwrapped", indices=[0])[0].spec
        if spec is None:
            raise ValueError("EpochEvalCallback cannot rebuild an unregistered env; pass eval_env=... explicitly.")
        window_len = window_len_of(train_env.observation_space)
        context_len = None if window_len is None else window_len - 1
        try:  # the training window's own setting (through the training env's wrappers)
            past_actions = context_len is not None and bool(train_env.get_attr("past_actions", indices=[0])[0])
        except AttributeError:
            past_actions = False

        def make() -> gym.Env:
            env: gym.Env = Monitor(gym.make(spec.id, **spec.kwargs), info_keywords=("is_success",))
            return ContextWindowWrapper(env, context_len, past_actions) if context_len is not None else env

        eval_env: VecEnv = DummyVecEnv([make])
        if self.model.seed is not None:
            # Validation episodes drawn from their own seeded stream: the same goals in every run of a seed.
            eval_env.seed(self.model.seed + 10_000)
        normalize = unwrap_vec_normalize(train_env)
        if normalize is not None:
            # A policy trained behind VecNormalize (rl_zoo3's `normalize: true`) reads normalised observations: validation
            # uses the training env's statistics (copied before each validation, never updated); rewards stay raw.
            settings = {name: getattr(normalize, name) for name in _NORMALIZE_SETTINGS}
            eval_env = VecNormalize(eval_env, training=False, norm_reward=False, **settings)
        return eval_env

    def _on_step(self) -> bool:
        self.episodes += int(np.sum(self.locals["dones"]))
        return not self.solved

    def _end_epoch_if_due(self) -> None:
        # Called after a rollout's gradient steps: their losses are in the logger now.
        self._collect_losses()
        if self.episodes >= (self.epoch + 1) * self.episodes_per_epoch and not self.solved:
            self._end_epoch()

    def _on_rollout_start(self) -> None:
        self._end_epoch_if_due()

    def _on_training_end(self) -> None:
        self._end_epoch_if_due()
        if not self.remove_checkpoints_after_save:
            self.remove_checkpoints()

    def remove_checkpoints(self) -> None:
        """
        Delete the checkpoints if the run is whole (its budget spent, or solved) and they are not kept.

        rl_zoo3 ends training from a ``finally`` as well, after a crash or Ctrl-C: an unfinished run keeps them.
        """
        whole = self.solved or self.model.num_timesteps >= self.model._total_timesteps
        if self.checkpoint_dir is not None and not self.keep_checkpoints and whole:
            shutil.rmtree(self.checkpoint_dir, ignore_errors=True)

    def _collect_losses(self) -> None:
        updates = getattr(self.model, "_n_updates", 0)
        if updates == self._last_updates:
            return
        self._last_updates = updates
        values = self.model.logger.name_to_value
        collected = {"train/critic_loss": self._critic_losses, "train/actor_loss": self._actor_losses}
        collected |= {key: self._actor_terms[name] for name, key in ACTOR_TERMS.items()}
        for key, losses in collected.items():
            if key in values:
                losses.append(float(values[key]))

    def validate(self) -> dict[str, float]:
        """
        Run the validation episodes (deterministic actions); return their :data:`VALIDATION_METRICS` and :data:`DIAGNOSTICS`.

        The diagnostics: ``mean_abs_action`` and ``saturated_share`` (of action components with ``|a| >`` :data:`SATURATED`),
        both in the actor's [-1, 1] units; ``q_start``, the first critic's value of each episode's first observation and
        the action taken there (for TQC the mean of its quantiles), against ``start_return``, the discounted return
        (the algorithm's gamma) the episode then got; ``overestimation`` = ``q_start - start_return``, in units of
        return; ``final_distance``, the distance from the achieved goal to the (first point of the) desired goal at each
        episode's last step. An episode cut by its time limit leaves out the return beyond it, which the critic counts:
        for a policy that stays at its goal that tail is 0, for one that never gets there it is about
        ``-gamma^T / (1 - gamma)``, so a failing policy's overestimation reads low by up to that much.
        """
        step_success: list[float] = []
        final_success: list[float] = []
        step_rewards: list[float] = []
        actions: list[np.ndarray] = []
        q_start: list[float] = []
        start_return: list[float] = []
        final_distance: list[float] = []
        gamma = float(getattr(self.model, "gamma", 1.0))
        assert self.eval_env is not None
        normalize = unwrap_vec_normalize(self.eval_env) if isinstance(self.eval_env, VecEnv) else None
        # Per env of the validation VecEnv: the critic's value at its episode's start, and its return so far.
        pending: dict[int, tuple[float, float, float]] = {}  # env -> (q_start, return so far, gamma^t)

        def record(local_vars: dict[str, Any], _globals: dict[str, Any]) -> None:
            env_index, info, reward = local_vars["i"], local_vars["info"], float(local_vars["reward"])
            step_success.append(float(info.get("is_success", 0.0)))
            step_rewards.append(reward)
            action = self._actor_units(local_vars["actions"][env_index])
            actions.append(action)
            if env_index not in pending:  # the episode's first step
                seen = local_vars["observations"]
                if isinstance(seen, dict):
                    observation = {key: value[env_index : env_index + 1] for key, value in seen.items()}
                else:
                    observation = seen[env_index : env_index + 1]
                pending[env_index] = (self._critic_value(observation, action), 0.0, 1.0)
            value, discounted, weight = pending[env_index]
            pending[env_index] = (value, discounted + weight * reward, weight * gamma)
            if local_vars["done"]:
                value, discounted, _ = pending.pop(env_index)
                q_start.append(value)
                start_return.append(discounted)
                final_success.append(step_success[-1])
                final_distance.append(self._goal_distance(info.get("terminal_observation"), normalize))

        if isinstance(self.eval_env, VecEnv):
            sync_envs_normalization(self.training_env, self.eval_env)  # a no-op unless both normalise
        returns, _ = evaluate_policy(
            self.model,  # type: ignore[arg-type]
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=True,
            return_episode_rewards=True,
            callback=record,
            warn=False,
        )
        measured = (step_success, final_success, step_rewards, returns)
        metrics = {name: float(np.mean(values)) for name, values in zip(VALIDATION_METRICS, measured, strict=True)}
        magnitudes = np.abs(np.stack(actions))
        overestimation = np.subtract(q_start, start_return)
        diagnostics = (magnitudes, magnitudes > SATURATED, q_start, start_return, overestimation, final_distance)
        return metrics | {name: float(np.mean(values)) for name, values in zip(DIAGNOSTICS, diagnostics, strict=True)}

    def _actor_units(self, action: np.ndarray) -> np.ndarray:
        """An action as the env takes it, in the actor's [-1, 1] (SB3's ``scale_action``, where the space is a box)."""
        policy = self.model.policy
        if isinstance(policy.action_space, gym.spaces.Box):
            return np.asarray(policy.scale_action(np.asarray(action)), dtype=np.float64)
        return np.asarray(action, dtype=np.float64)

    def _critic_value(self, observation: dict[str, np.ndarray] | np.ndarray, action: np.ndarray) -> float:
        """The first critic's value of one observation and one action in [-1, 1] (NaN for a model with no critic)."""
        critic = getattr(self.model.policy, "critic", None)
        if critic is None:
            return float("nan")
        tensors, _ = self.model.policy.obs_to_tensor(observation)
        with th.no_grad():
            values = critic(tensors, th.as_tensor(action[None], dtype=th.float32, device=self.model.device))
        # TD3 and SAC: a tuple of Q values; TQC: (1, critics, quantiles).
        first = values[0] if isinstance(values, tuple) else values[:, 0]
        return float(first.mean())

    @staticmethod
    def _goal_distance(observation: Any, normalize: VecNormalize | None) -> float:
        """Metres from the achieved goal to the desired one (its first point, the last step of a window); NaN if unknown."""
        if not isinstance(observation, dict) or "achieved_goal" not in observation or "desired_goal" not in observation:
            return float("nan")
        if normalize is not None:  # the terminal observation comes normalised like the others
            observation = normalize.unnormalize_obs(observation)
        achieved = np.asarray(observation["achieved_goal"], dtype=np.float64).reshape(-1)
        desired = np.asarray(observation["desired_goal"], dtype=np.float64)
        desired = desired[-1] if desired.ndim > 1 else desired  # a window's last step is the current goal
        return float(np.linalg.norm(achieved - desired.reshape(-1)[: achieved.size]))

    def _end_epoch(self) -> None:
        self.epoch += 1
        row: dict[str, float] = {
            "epoch": self.epoch,
            "timesteps": self.num_timesteps,
            "episodes": self.episodes,
            **self.validate(),
            "actor_loss": _mean(self._actor_losses),
            "critic_loss": _mean(self._critic_losses),
        }
        self.history.append(row)
        for key, value in row.items():
            self.logger.record(f"epoch/{key}", value)
        for name, terms in self._actor_terms.items():
            if terms:
                self.logger.record(f"epoch/{name}", _mean(terms))
        self._actor_losses, self._critic_losses = [], []
        self._actor_terms = {name: [] for name in ACTOR_TERMS}
        # Written now, at the epoch's step: SB3 dumps only every log_interval episodes, and never
        # after the last one, so the final epoch would otherwise not reach TensorBoard or the CSV.
        self.logger.dump(self.num_timesteps)
        with open(self.csv_path, "a", newline="") as file:
            csv.writer(file).writerow([row.get(key, math.nan) for key in EPOCH_FIELDS])
        if self.verbose:
            print(
                # Within 80 columns for the paper's budgets (the mean reward and the diagnostics are in epochs.csv).
                f"epoch {self.epoch:3d}  {self.num_timesteps:,} steps  success {row['success_rate']:.3f}  "
                f"final {row['final_success_rate']:.2f}  actor {row['actor_loss']:+.2f}  critic {row['critic_loss']:.3f}",
                flush=True,
            )
        streak = self.stop_when_solved
        if streak is not None and len(self.history) >= streak:
            self.solved = all(r["final_success_rate"] >= self.solved_success for r in self.history[-streak:])
            if self.solved and self.verbose:
                print(
                    f"solved: final-step success >= {self.solved_success:g} for {streak} epochs in a row; training stops",
                    flush=True,
                )
        if self.checkpoint_dir is not None and self._checkpointing:
            try:
                save_checkpoint(self.checkpoint_dir, self.epoch, self.model, self.eval_env, self._state())  # type: ignore[arg-type]
            except EnvsNotPicklable as error:
                # Training goes on: the run loses only the chance to resume after a crash.
                self._checkpointing = False
                warnings.warn(
                    f"sb3_conther: no epoch checkpoints from epoch {self.epoch} on, {error}; this run goes on "
                    "but cannot resume after a crash (a run resumes only from a checkpoint). Make the env "
                    "picklable (no open files, locks or GL contexts kept between steps) to have them.",
                    stacklevel=2,
                )


class ResumedProgressBar(ProgressBarCallback):
    """
    SB3's progress bar over the whole budget: a run resumed from an epoch checkpoint starts at the steps it has done
    (12,500 of 62,500), where SB3's counts only what is left (0 of 50,000). Put it after the ``EpochEvalCallback``
    that resumes the run, as rl_zoo3 does with its progress bar.
    """

    def _on_training_start(self) -> None:
        total = int(self.locals["total_timesteps"])
        self.pbar = tqdm(total=total, initial=min(self.model.num_timesteps, total))
