"""The context window: the last K+1 steps of (observation, desired goal) of a goal env."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


def check_goal_space(observation_space: spaces.Space, what: str = "the environment") -> spaces.Dict:
    """Raise a ValueError that says what to change unless ``observation_space`` is a goal-env Dict."""
    if not isinstance(observation_space, spaces.Dict):
        raise ValueError(
            f"{what} has a {type(observation_space).__name__} observation space; sb3_conther needs a goal env whose "
            "observation space is a gymnasium.spaces.Dict with keys 'observation', 'achieved_goal' and 'desired_goal' "
            "(a gymnasium_robotics GoalEnv, for instance)."
        )
    missing = [key for key in GOAL_KEYS if key not in observation_space.spaces]
    if missing:
        raise ValueError(
            f"{what} has a Dict observation space without the key(s) {missing}; a goal env needs "
            f"'observation', 'achieved_goal' and 'desired_goal' (it has {list(observation_space.spaces)})."
        )
    return observation_space


def window_len_of(observation_space: spaces.Space) -> int | None:
    """
    K+1 of a goal-env space windowed by :class:`ContextWindowWrapper`, None for any other space.

    A space is windowed when ``desired_goal`` has one more axis than ``achieved_goal``, the window's.
    """
    if not isinstance(observation_space, spaces.Dict):
        return None
    desired, achieved = observation_space.spaces.get("desired_goal"), observation_space.spaces.get("achieved_goal")
    if desired is None or achieved is None or not desired.shape or achieved.shape is None:
        return None
    return int(desired.shape[0]) if len(desired.shape) == len(achieved.shape) + 1 else None


class ContextWindowWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """
    Context window over a goal env (CONTHER, section II-B: the actor reads the last K+1 steps).

    Every key but ``achieved_goal`` becomes a window of the last ``context_len + 1`` steps, oldest
    first: ``observation`` (K+1, obs_dim), ``desired_goal`` (K+1, goal_dim). ``achieved_goal`` stays
    the current step, as rewards read the current goals only. At reset the window repeats the first
    step (the paper's "Init context B"). The policy stays stateless: rollouts and evaluation see windows.

    With ``past_actions=True`` each step's ``observation`` ends with the action taken before it (zeros
    at reset), as LSTM-TD3 (Meng et al. 2021) and the recurrent baselines of Ni et al. (2022) read
    past actions; under an action delay the pending actions are then in the window.

    :param env: A goal env whose ``observation``, ``achieved_goal`` and ``desired_goal`` are one-dimensional.
    :param context_len: K, the number of previous steps in the window (the paper uses 6; 0: one step).
    :param past_actions: Append the previous action to each step's ``observation`` (1-D Box actions only).
    """

    #: Also the value of a wrapper pickled before the option existed (a 0.3.0 epoch checkpoint resumes).
    past_actions: bool = False

    def __init__(self, env: gym.Env, context_len: int = 6, past_actions: bool = False) -> None:
        # Recorded so that gymnasium can rebuild the wrapped env from its spec (env checker, pickling by spec).
        gym.utils.RecordConstructorArgs.__init__(self, context_len=context_len, past_actions=past_actions)
        gym.Wrapper.__init__(self, env)
        if isinstance(context_len, bool) or not isinstance(context_len, (int, np.integer)):
            raise TypeError(f"context_len must be an int (the number of previous steps K), got {context_len!r}.")
        if context_len < 0:
            raise ValueError(f"context_len must be >= 0 (0 gives windows of one step), got {context_len}.")
        if not isinstance(past_actions, (bool, np.bool_)):
            raise TypeError(
                f"past_actions must be True or False (append the previous action to each step's observation), "
                f"got {past_actions!r}."
            )
        space = check_goal_space(env.observation_space, what=f"ContextWindowWrapper's env ({env})")
        self.context_len = int(context_len)
        self.window_len = self.context_len + 1
        self.past_actions = bool(past_actions)
        self.windowed_keys = tuple(key for key in space.spaces if key != "achieved_goal")
        if self.past_actions:
            action_space, obs_space = env.action_space, space["observation"]
            for what, sub in (("action space", action_space), ("observation", obs_space)):
                if not isinstance(sub, spaces.Box) or len(sub.shape) != 1:
                    raise ValueError(
                        f"past_actions=True appends the previous action to the observation, which needs a one-dimensional "
                        f"Box {what}; {env} has {sub}. Pass past_actions=False."
                    )
            assert isinstance(action_space, spaces.Box) and isinstance(obs_space, spaces.Box)
            self._no_action = np.zeros(action_space.shape, obs_space.dtype)
            # The bounds include 0, the "no action yet" of the first step, whatever the action space's bounds.
            low = np.concatenate([obs_space.low, np.minimum(action_space.low, 0).astype(obs_space.dtype)])
            high = np.concatenate([obs_space.high, np.maximum(action_space.high, 0).astype(obs_space.dtype)])
            observation = spaces.Box(low=low, high=high, dtype=obs_space.dtype)  # type: ignore[arg-type]
            space = spaces.Dict({**space.spaces, "observation": observation})
        new_spaces: dict[str, spaces.Space] = {}
        for key, sub in space.spaces.items():
            if key not in self.windowed_keys:
                new_spaces[key] = sub
            elif isinstance(sub, (spaces.Box, spaces.MultiBinary)) and len(sub.shape) == 1:
                low, high = (sub.low, sub.high) if isinstance(sub, spaces.Box) else (np.zeros(sub.shape), np.ones(sub.shape))
                new_spaces[key] = spaces.Box(
                    low=np.repeat(np.asarray(low, sub.dtype)[None], self.window_len, axis=0),
                    high=np.repeat(np.asarray(high, sub.dtype)[None], self.window_len, axis=0),
                    dtype=sub.dtype,  # type: ignore[arg-type]
                )
            else:
                raise ValueError(
                    f"ContextWindowWrapper needs a one-dimensional Box (or MultiBinary) space under '{key}', got "
                    f"{sub}; it may already be windowed (wrap the raw env once) or be an image (flatten it first)."
                )
        self.observation_space = spaces.Dict(new_spaces)
        # How the windows are built, on the space itself: SB3 saves the space with a model, so a saved model
        # says them to whoever runs it without the wrapper (sb3_conther.deploy). Plain attributes of a plain
        # Dict, so that a zip still loads where sb3_conther is not installed.
        self.observation_space.context_len = self.context_len  # type: ignore[attr-defined]
        self.observation_space.past_actions = self.past_actions  # type: ignore[attr-defined]
        self._keys = tuple(self.observation_space.spaces)  # the Dict's own (sorted) key order
        self._windows: dict[str, np.ndarray] = {}

    def _current(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        # Copies: the caller may keep the returned arrays (SB3 stores them) while the window moves on.
        return {
            key: self._windows[key].copy() if key in self.windowed_keys else np.array(obs[key], copy=True)
            for key in self._keys
        }

    def _with_action(self, obs: dict[str, np.ndarray], action: Any | None) -> dict[str, np.ndarray]:
        """``obs`` with ``action`` (the one taken before this step; None at reset) after its observation."""
        if not self.past_actions:
            return obs
        taken = self._no_action if action is None else np.asarray(action, self._no_action.dtype).reshape(self._no_action.shape)
        return {**obs, "observation": np.concatenate([np.asarray(obs["observation"]), taken])}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        obs = self._with_action(obs, None)
        self._windows = {key: np.repeat(np.asarray(obs[key])[None], self.window_len, axis=0) for key in self.windowed_keys}
        return self._current(obs), info

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        if not self._windows:
            raise RuntimeError("ContextWindowWrapper.step() was called before reset(); call env.reset() first.")
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs = self._with_action(obs, action)
        for key, window in self._windows.items():
            window[:-1] = window[1:]
            window[-1] = obs[key]
        return self._current(obs), reward, terminated, truncated, info

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any) -> Any:
        """The wrapped env's reward; a ``desired_goal`` window, (K+1, G) or (batch, K+1, G), is read at its last step."""
        achieved_goal = np.asarray(achieved_goal)
        desired_goal = np.asarray(desired_goal)
        if desired_goal.ndim == achieved_goal.ndim + 1:
            if desired_goal.shape[-2] != self.window_len:
                raise ValueError(
                    f"compute_reward got a desired_goal window of {desired_goal.shape[-2]} steps; "
                    f"this wrapper's windows have {self.window_len} (context_len={self.context_len})."
                )
            desired_goal = desired_goal[..., -1, :]
        return self.env.get_wrapper_attr("compute_reward")(achieved_goal, desired_goal, info)
