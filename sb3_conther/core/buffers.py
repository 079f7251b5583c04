"""ContextHerReplayBuffer: HER over single stored steps, with the context window rebuilt at sample time."""

from __future__ import annotations

import copy
import importlib
import pickle
import warnings
from collections.abc import Callable
from enum import Enum
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.goal_selection_strategy import GoalSelectionStrategy
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_conther import legacy
from sb3_conther.core.wrappers import check_goal_space, window_len_of

RelabelFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: Name of the env method (reached through wrappers and VecEnvs) that relabels compound desired goals.
ENV_RELABEL_METHOD = "relabel_goal"


class GoalStrategy(Enum):
    """
    Where a relabelled goal comes from, for a transition at step t of an episode.

    ``FUTURE``, ``FINAL`` and ``EPISODE`` are SB3's (``future`` is inclusive: the achieved goal after
    step t itself may be drawn). ``NEXT`` is CONTHER's block rule (section II-B): within K+2
    consecutive steps the achieved goal of the last one, i.e. the achieved goal of step t+1, relabels
    the whole window.
    """

    FUTURE = 0
    FINAL = 1
    EPISODE = 2
    NEXT = 3

    @classmethod
    def parse(cls, strategy: GoalStrategy | GoalSelectionStrategy | str) -> GoalStrategy:
        if isinstance(strategy, (cls, GoalSelectionStrategy)):
            return cls[strategy.name]
        if isinstance(strategy, str) and strategy.upper() in cls.__members__:
            return cls[strategy.upper()]
        raise ValueError(
            f"Unknown goal_selection_strategy {strategy!r}; use one of {[m.name.lower() for m in cls]} "
            "(a string, sb3_conther.GoalStrategy or SB3's GoalSelectionStrategy)."
        )


def upstream_strategy(strategy: GoalStrategy) -> GoalSelectionStrategy:
    """SB3's enum member for one of its own strategies (what HerReplayBuffer's constructor accepts; FUTURE for ``next``)."""
    return GoalSelectionStrategy.__members__.get(strategy.name, GoalSelectionStrategy.FUTURE)


def parent_strategy(strategy: GoalStrategy) -> GoalSelectionStrategy | GoalStrategy:
    """
    What ``HerReplayBuffer.goal_selection_strategy`` holds: SB3's member for its strategies, ``GoalStrategy.NEXT`` for
    ``next``, which SB3 has not, so that code inspecting a HER buffer reads the rule it relabels with. ``next`` never
    reaches SB3's ``_sample_goals`` (which would refuse it).
    """
    return strategy if strategy is GoalStrategy.NEXT else upstream_strategy(strategy)


def resolve_callable(path: str) -> Callable:
    """Import ``"package.module:function"`` (or ``"package.module.function"``)."""
    module_name, sep, attr = path.partition(":")
    if not sep:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise ValueError(f"relabel_goal={path!r} is not an importable name; write it as 'package.module:function'.")
    try:
        obj = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as error:
        raise ValueError(
            f"relabel_goal={path!r} could not be imported ({error}); check the module and function name."
        ) from error
    if not callable(obj):
        raise ValueError(f"relabel_goal={path!r} names {type(obj).__name__}, not a function.")
    return obj


class ContextHerReplayBuffer(HerReplayBuffer):
    """
    Context Hindsight Experience Replay buffer (CONTHER, section II-B).
    Paper: CONTHER: Context-Aware Reinforcement Learning for Robotic Manipulation with Sparse Rewards

    Takes the windows of :class:`sb3_conther.ContextWindowWrapper` but stores only their last step
    (HER's memory). At sample time it rebuilds the (batch, K+1, dim) windows at t and t+1 from the
    stored steps of the same episode and env column, clamped to the episode start, which reproduces
    the wrapper's padding exactly. A relabelled sample gets its new goal in every step of the window,
    and its reward from the next achieved goal and that goal. VecNormalize sees the rebuilt windows.
    On a space with no window the class behaves exactly as :class:`~stable_baselines3.HerReplayBuffer`.

    The arguments not listed are HerReplayBuffer's.

    :param buffer_size: Max number of steps stored (per env column)
    :param observation_space: Observation space, windowed or not
    :param env: The training VecEnv (for ``compute_reward`` and the env's relabel rule)
    :param n_sampled_goal: Relabelled transitions per real one (k/(k+1) of a batch); 0: no relabelling,
        the paper's TD3+Context baseline.
    :param goal_selection_strategy: ``future``, ``final``, ``episode`` or ``next`` (string or enum)
    :param context_len: Optional check: the K the observation space must carry (windows of K+1)
    :param relabel_goal: How a new achieved goal becomes the desired goal when that is more than a
        point: ``f(desired_goal, new_target) -> desired_goal``, an importable name
        (``"package.module:function"``) or a module-level function, so the buffer still pickles. It gets
        goals (batch, G) or windows (batch, K+1, G) and one target (batch, A) per row, and returns the
        shape it got. ``None``: the env's ``relabel_goal`` method if it has one (the task's rule belongs
        to the env), else the achieved goal itself in every step (goals of equal size).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        env: VecEnv,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        n_sampled_goal: int = 4,
        goal_selection_strategy: GoalStrategy | GoalSelectionStrategy | str = "future",
        copy_info_dict: bool = False,
        context_len: int | None = None,
        relabel_goal: str | RelabelFn | None = None,
    ) -> None:
        check_goal_space(observation_space, what="ContextHerReplayBuffer's observation space")
        if n_sampled_goal < 0:
            raise ValueError(f"n_sampled_goal must be >= 0 (0 turns relabelling off), got {n_sampled_goal}.")
        #: This buffer's rule; HerReplayBuffer keeps its own enum in ``goal_selection_strategy``.
        self.goal_strategy = GoalStrategy.parse(goal_selection_strategy)
        self.window_len = self._checked_window_len(observation_space)
        if context_len is not None and self.window_len is not None and context_len + 1 != self.window_len:
            raise ValueError(
                f"context_len={context_len} but the observation space carries windows of {self.window_len} steps "
                f"(context_len={self.window_len - 1}); make the buffer's context_len match ContextWindowWrapper's."
            )
        if context_len is not None and context_len > 0 and self.window_len is None:
            raise ValueError(
                f"context_len={context_len} but the observation space has no window; "
                f"wrap the env in sb3_conther.ContextWindowWrapper(env, context_len={context_len})."
            )
        step_space = self._step_space(observation_space) if self.window_len is not None else observation_space
        super().__init__(
            buffer_size,
            step_space,
            action_space,
            env,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            n_sampled_goal=n_sampled_goal,
            goal_selection_strategy=upstream_strategy(self.goal_strategy),
            copy_info_dict=copy_info_dict,
        )
        # HerReplayBuffer's observation_space stays what its storage holds, one step; the windows the buffer takes
        # and rebuilds are its own attribute.
        self.window_space = observation_space
        if self.goal_strategy is GoalStrategy.NEXT:
            self.goal_selection_strategy = parent_strategy(self.goal_strategy)  # type: ignore[assignment]
        self.windowed_keys = tuple(k for k in observation_space.spaces if k != "achieved_goal") if self.window_len else ()
        if isinstance(relabel_goal, str):
            resolve_callable(relabel_goal)  # fail now, not at the first gradient step
        elif relabel_goal is not None:
            try:
                pickle.dumps(relabel_goal)
            except Exception as error:
                raise ValueError(
                    f"relabel_goal={relabel_goal!r} cannot be pickled ({error}), so the buffer could not be saved; "
                    "pass a module-level function or its importable name 'package.module:function'."
                ) from error
        self.relabel_goal = relabel_goal
        self._relabel_fn: RelabelFn | None = None
        self._env_relabel: bool | None = None
        goal_dim = int(np.prod(step_space["desired_goal"].shape or ()))
        achieved_dim = int(np.prod(step_space["achieved_goal"].shape or ()))
        if goal_dim != achieved_dim and relabel_goal is None and not self._env_has_relabel():
            raise ValueError(
                f"desired_goal has {goal_dim} values but achieved_goal {achieved_dim}, so an achieved goal cannot "
                "replace a desired goal as it is; give the env a relabel_goal(desired_goal, new_target) "
                "method (the UR3 trajectory tasks have one) or pass relabel_goal='package.module:function'."
            )

    @staticmethod
    def _checked_window_len(space: spaces.Dict) -> int | None:
        """K+1 for a windowed goal space, None for a plain one; ValueError for an inconsistent one."""
        goal_shape = space["desired_goal"].shape or ()
        achieved_shape = space["achieved_goal"].shape or ()
        obs_shape = space["observation"].shape or ()
        window = window_len_of(space)
        if window is None:
            if len(achieved_shape) == len(goal_shape) == len(obs_shape) == 2 and achieved_shape[0] == goal_shape[0]:
                raise ValueError(
                    f"achieved_goal has shape {achieved_shape}, a window; it must be the current step only, shape "
                    f"({achieved_shape[-1]},). Build windows with sb3_conther.ContextWindowWrapper, which leaves "
                    "achieved_goal unwindowed."
                )
            if len(obs_shape) == 2 and len(goal_shape) == 1:
                raise ValueError(
                    f"observation is windowed, shape {obs_shape}, but desired_goal is not, shape {goal_shape}; "
                    "window both with sb3_conther.ContextWindowWrapper."
                )
            return None
        if window < 1:
            raise ValueError(f"desired_goal has an empty window, shape {goal_shape}.")
        shapes = {key: sub.shape or () for key, sub in space.spaces.items() if key != "achieved_goal"}
        if any(len(shape) < 2 or shape[0] != window for shape in shapes.values()):
            lengths = {key: shape[0] for key, shape in shapes.items() if shape}
            raise ValueError(
                f"Windows of different lengths across keys: {lengths} (desired_goal has {window} steps); every "
                "key but achieved_goal needs the same K+1 steps. Wrap the raw env once in "
                "sb3_conther.ContextWindowWrapper."
            )
        return window

    @staticmethod
    def _step_space(space: spaces.Dict) -> spaces.Dict:
        """The single-step space whose steps are stored: the last row of every window."""
        step_spaces: dict[str, spaces.Space] = {}
        for key, sub in space.spaces.items():
            if key == "achieved_goal":
                step_spaces[key] = sub
            elif isinstance(sub, spaces.Box):
                step_spaces[key] = spaces.Box(low=sub.low[-1], high=sub.high[-1], dtype=sub.dtype)  # type: ignore[arg-type]
            else:
                raise ValueError(f"Windowed key '{key}' must be a Box, got {sub}.")
        return spaces.Dict(step_spaces)

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super().add(self._last_step(obs), self._last_step(next_obs), action, reward, done, infos)

    def _last_step(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.window_len is None:
            return obs
        out = {key: np.asarray(value) for key, value in obs.items()}
        for key in self.windowed_keys:
            if out[key].ndim != 3 or out[key].shape[1] != self.window_len:
                raise ValueError(
                    f"ContextHerReplayBuffer.add got '{key}' of shape {out[key].shape}; expected (n_envs, "
                    f"{self.window_len}, dim) windows from ContextWindowWrapper(context_len={self.window_len - 1})."
                )
            out[key] = out[key][:, -1]
        return out

    def _window_indices(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """(batch, K+1) buffer rows of the steps t-K..t, clamped to the first step of the episode."""
        assert self.window_len is not None
        ep_start = self.ep_start[batch_indices, env_indices]
        step_in_episode = (batch_indices - ep_start) % self.buffer_size
        offsets = np.arange(1 - self.window_len, 1)
        steps = np.maximum(step_in_episode[:, None] + offsets[None, :], 0)
        return (ep_start[:, None] + steps) % self.buffer_size

    def _windows(
        self, batch_indices: np.ndarray, env_indices: np.ndarray
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Observation windows at t and t+1, unnormalised, as new arrays."""
        rows = self._window_indices(batch_indices, env_indices) if self.windowed_keys else None
        obs, next_obs = {}, {}
        for key, stored in self.observations.items():
            next_step = self.next_observations[key][batch_indices, env_indices]
            if rows is not None and key in self.windowed_keys:
                obs[key] = stored[rows, env_indices[:, None]]
                # The next window is this one shifted by one plus the stored next step. Clamping
                # next-step indices instead would put o_1 in place of o_0's padding at t = 0.
                next_obs[key] = np.concatenate((obs[key][:, 1:], next_step[:, None]), axis=1)
            else:
                obs[key] = stored[batch_indices, env_indices]
                next_obs[key] = next_step
        return obs, next_obs

    def _as_tensor(self, array: np.ndarray) -> th.Tensor:
        # Every array here was just gathered (a fresh copy), so torch may share its memory rather than
        # copy the (batch, K+1, dim) windows a second time.
        return th.as_tensor(np.ascontiguousarray(array), device=self.device)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> DictReplayBufferSamples:  # type: ignore[override]
        """
        Sample a batch of windows, the last ``her_ratio`` share relabelled, normalised by ``env`` (a VecNormalize) if given.

        Draws indices as HerReplayBuffer.sample does (same random stream, real samples first), but
        gathers the batch once and relabels the virtual rows in place. Point goals without a window,
        under SB3's strategies and with no relabel rule, go through HerReplayBuffer.sample itself.
        """
        plain = self.window_len is None and self.goal_strategy is not GoalStrategy.NEXT
        if plain and self.relabel_goal is None and not self._env_has_relabel():
            return super().sample(batch_size, env)  # SB3's own relabelling, draw for draw
        is_valid = self.ep_length > 0
        if not np.any(is_valid):
            raise RuntimeError(
                "Unable to sample before the end of the first episode. We recommend choosing a value "
                "for learning_starts that is greater than the maximum number of timesteps in the environment."
            )
        sampled = np.random.choice(np.flatnonzero(is_valid), size=batch_size, replace=True)
        batch_indices, env_indices = np.unravel_index(sampled, is_valid.shape)
        n_virtual = int(self.her_ratio * batch_size)
        # HerReplayBuffer relabels the first n_virtual draws and returns the real ones first.
        order = np.concatenate((np.arange(n_virtual, batch_size), np.arange(n_virtual)))
        batch_indices, env_indices = batch_indices[order], env_indices[order]
        obs, next_obs = self._windows(batch_indices, env_indices)
        rewards = self.rewards[batch_indices, env_indices].astype(np.float32)
        if n_virtual > 0:
            virtual = slice(batch_size - n_virtual, batch_size)
            rewards[virtual] = self._relabel_rows(obs, next_obs, batch_indices[virtual], env_indices[virtual], virtual)
        # Normalisation sees whole windows: VecNormalize's statistics have the windowed shape.
        obs_ = self._normalize_obs(obs, env)
        next_obs_ = self._normalize_obs(next_obs, env)
        assert isinstance(obs_, dict) and isinstance(next_obs_, dict)
        return DictReplayBufferSamples(
            observations={key: self._as_tensor(value) for key, value in obs_.items()},
            actions=self._as_tensor(self.actions[batch_indices, env_indices]),
            next_observations={key: self._as_tensor(value) for key, value in next_obs_.items()},
            # Only dones that are not due to timeouts end the bootstrap
            dones=self._as_tensor(
                (self.dones[batch_indices, env_indices] * (1 - self.timeouts[batch_indices, env_indices])).reshape(-1, 1)
            ),
            rewards=self._as_tensor(self._normalize_reward(rewards.reshape(-1, 1), env)),
        )

    def _relabel_rows(
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        batch_indices: np.ndarray,
        env_indices: np.ndarray,
        rows: slice,
    ) -> np.ndarray:
        """Relabel the goals of ``rows`` (every window step, at t and t+1) towards one new target; return their rewards."""
        new_target = self._new_targets(batch_indices, env_indices)
        n_rows = len(new_target)
        # Section II-B: the whole block of K+1 steps becomes one trajectory towards the new target.
        # The goals at t and at t+1 go through the rule in one call (one env_method round trip).
        goals = np.concatenate((obs["desired_goal"][rows], next_obs["desired_goal"][rows]))
        relabelled = self._relabel(goals, np.concatenate((new_target, new_target)))
        obs["desired_goal"][rows], next_obs["desired_goal"][rows] = relabelled[:n_rows], relabelled[n_rows:]
        infos = copy.deepcopy(self.infos[batch_indices, env_indices]) if self.copy_info_dict else [{} for _ in range(n_rows)]
        assert self.env is not None, (
            "ContextHerReplayBuffer needs its VecEnv to compute rewards of relabelled transitions; "
            "call buffer.set_env(env) after loading it."
        )
        # r_t = reward(achieved goal after the action, goal after the action), as the env computed it
        # in step(): the goal of step t+1 (moving goals have already moved), relabelled.
        next_goal = relabelled[n_rows:, -1] if self.window_len is not None else relabelled[n_rows:]
        achieved = next_obs["achieved_goal"][rows]
        rewards = self.env.env_method("compute_reward", achieved, next_goal, infos, indices=[0])[0]
        return np.asarray(rewards, dtype=np.float32)

    def _env_has_relabel(self) -> bool:
        # Asked once per env: has_attr walks the wrappers of a VecEnv.
        if self.env is None:
            return False
        if self._env_relabel is None:
            self._env_relabel = bool(self.env.has_attr(ENV_RELABEL_METHOD))
        return self._env_relabel

    def set_env(self, env: VecEnv) -> None:
        super().set_env(env)
        self._env_relabel = None

    def _relabel(self, desired_goal: np.ndarray, new_target: np.ndarray) -> np.ndarray:
        """
        Goals (batch, G) or windows (batch, K+1, G) relabelled towards ``new_target`` (batch, A).

        Rules get whole windows, so a compound goal can keep what differs from step to step (the
        obstacle tasks keep each step's offsets); with no rule, the new target fills every step.
        """
        if self.relabel_goal is not None:
            if self._relabel_fn is None:
                self._relabel_fn = (
                    resolve_callable(self.relabel_goal) if isinstance(self.relabel_goal, str) else self.relabel_goal
                )
            new_goal = self._relabel_fn(desired_goal, new_target)
        elif self._env_has_relabel():
            assert self.env is not None
            new_goal = self.env.env_method(ENV_RELABEL_METHOD, desired_goal, new_target, indices=[0])[0]
        else:
            # Windows (batch, K+1, G) exactly when the space carries one: one new target in every step.
            target = new_target[:, None] if self.window_len is not None else new_target
            return np.broadcast_to(target, desired_goal.shape).astype(desired_goal.dtype, copy=True)
        new_goal = np.asarray(new_goal, dtype=desired_goal.dtype)
        if new_goal.shape != desired_goal.shape:
            raise ValueError(
                f"The relabel rule returned goals of shape {new_goal.shape}; expected {desired_goal.shape} "
                "(relabel_goal(desired_goal, new_target) gets goals (batch, G) or windows (batch, K+1, G) "
                "and must return the same shape)."
            )
        return new_goal

    def _new_targets(self, batch_indices: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """The achieved goal each relabelled row is given: SB3's draw, or ``next``'s achieved goal of step t+1."""
        if self.goal_strategy is not GoalStrategy.NEXT:
            return self._sample_goals(batch_indices, env_indices)
        # next_observations[t] holds the achieved goal of step t+1
        return self.next_observations["achieved_goal"][batch_indices, env_indices]

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_relabel_fn"] = None  # resolved again from relabel_goal after loading
        state["_env_relabel"] = None  # asked again of the env given to set_env
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        legacy.own_goal_strategy(state, GoalStrategy.parse, parent_strategy)
        legacy.window_space_apart(state)
        super().__setstate__(state)


def _stored_bytes(space: spaces.Dict, rows: int) -> int:
    """Bytes of the observations and next observations a Dict buffer of ``rows`` rows allocates for ``space``."""
    sizes = [int(np.prod(sub.shape or ())) * np.dtype(sub.dtype).itemsize for sub in space.spaces.values()]
    return 2 * rows * sum(sizes)


def check_replay_buffer_class(buffer_class: type | None, observation_space: spaces.Space) -> None:
    """
    Raise a ValueError that says what to change if a plain HER buffer class is given windowed observations.

    SB3's HerReplayBuffer puts a single achieved goal in ``desired_goal``, which cannot fill a window:
    left alone, that surfaces at the first gradient step as a torch shape error.
    """
    if (
        isinstance(buffer_class, type)
        and issubclass(buffer_class, HerReplayBuffer)
        and not issubclass(buffer_class, ContextHerReplayBuffer)
        and window_len_of(observation_space) is not None
    ):
        raise ValueError(
            f"The observations carry a context window ({_goal_shapes(observation_space)}), which "
            f"{buffer_class.__name__} cannot relabel: use sb3_conther.ContextHerReplayBuffer as replay_buffer_class."
        )


def check_replay_buffer(model: Any) -> None:
    """
    Check a built algorithm's buffer against its observations, before it trains.

    A plain HER buffer on windows is refused (:func:`check_replay_buffer_class`); SB3's default
    DictReplayBuffer, which stores every window whole and relabels nothing, gets a warning with its
    memory against ContextHerReplayBuffer's. ``CONTHER.learn``, ``EpochEvalCallback`` and the RL Zoo
    plugin call it when training starts.
    """
    buffer, space = getattr(model, "replay_buffer", None), model.observation_space
    if buffer is None or window_len_of(space) is None:
        return
    check_replay_buffer_class(type(buffer), space)
    if isinstance(buffer, DictReplayBuffer) and not isinstance(buffer, ContextHerReplayBuffer):
        rows = buffer.buffer_size * buffer.n_envs
        whole, steps = (_stored_bytes(s, rows) / 1e9 for s in (space, ContextHerReplayBuffer._step_space(space)))
        warnings.warn(  # stacklevel 1: shown once per process for the same buffer, however many callers check it
            f"{type(buffer).__name__} stores every context window whole ({_goal_shapes(space)}): {whole:.1f} GB of "
            f"observations for {rows:,} steps, against {steps:.1f} GB in sb3_conther.ContextHerReplayBuffer, which "
            "stores one step and rebuilds the windows; it also relabels nothing. Pass "
            "replay_buffer_class=ContextHerReplayBuffer (n_sampled_goal=0 for no relabelling).",
            stacklevel=1,
        )


def _goal_shapes(space: Any) -> str:
    return f"desired_goal {space['desired_goal'].shape}, achieved_goal {space['achieved_goal'].shape}"
