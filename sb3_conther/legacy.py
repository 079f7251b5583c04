"""
What older sb3_conther versions saved, read by this one: every conversion and check of an old zip, state dict or
checkpoint, in one place that the modules loading them call. 0.1.0 and 0.2.0 kept one module per critic (now one
stack of all of them); up to 0.3.0 the actor's encoder had no stack axis and the package was one flat folder.
"""

from __future__ import annotations

import importlib
import re
import sys
import warnings
from typing import Any

import torch as th
from gymnasium import spaces
from torch import nn

from sb3_conther.version import __version__

#: A per-critic key (0.1.0, 0.2.0): Q_j's encoder parameter or Q_j's head parameter.
_PER_CRITIC_KEY = re.compile(r"(?:features_extractors\.(\d+)\.encoder|qf(\d+))\.(.+)")
_STACKED_CRITIC_KEY = re.compile(r"(encoders|q_heads)\.(.+)")


def stack_critic_state(state: dict[str, Any], prefix: str = "") -> bool:
    """
    Turn the per-critic entries of a critic's ``state`` into stacked ones, in place: ``features_extractors.{j}.encoder.NAME``
    becomes row j of ``encoders.NAME`` and ``qf{j}.NAME`` row j of ``q_heads.NAME``; other entries stay.

    :param prefix: The critic's prefix in ``state`` (``"critic."`` in a policy's state dict).
    :return: Whether any entry was converted.
    """
    rows: dict[str, dict[int, th.Tensor]] = {}
    for key in [key for key in state if key.startswith(prefix)]:
        match = _PER_CRITIC_KEY.fullmatch(key[len(prefix) :])
        if match is not None:
            encoder_j, head_j, name = match.groups()
            stacked = f"{prefix}encoders.{name}" if encoder_j is not None else f"{prefix}q_heads.{name}"
            rows.setdefault(stacked, {})[int(encoder_j if encoder_j is not None else head_j)] = state.pop(key)
    for stacked, by_critic in rows.items():
        state[stacked] = th.stack([by_critic[j] for j in range(len(by_critic))])
    return bool(rows)


def stack_critic_state_hook(module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
    """``load_state_dict`` pre-hook of the critic: :func:`stack_critic_state` on its entries."""
    stack_critic_state(state_dict, prefix)


def add_stack_axis(module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
    """``load_state_dict`` pre-hook of an encoder: entries one dimension short of their parameter (the actor's encoder
    as 0.3.0 and older saved it) get a stack axis of one."""
    for name, param in module.named_parameters():
        value = state_dict.get(prefix + name)
        if isinstance(value, th.Tensor) and value.dim() == param.dim() - 1:
            state_dict[prefix + name] = value.unsqueeze(0)


def per_critic_key(stacked: str, j: int) -> str:
    """The per-critic (0.2.0) name of critic j's row of ``encoders.NAME`` or ``q_heads.NAME``:
    ``features_extractors.{j}.encoder.NAME`` or ``qf{j}.NAME``."""
    match = _STACKED_CRITIC_KEY.fullmatch(stacked)
    if match is None:
        raise KeyError(f"{stacked!r} is not a stacked critic parameter (encoders.* or q_heads.*).")
    part, name = match.groups()
    return f"features_extractors.{j}.encoder.{name}" if part == "encoders" else f"qf{j}.{name}"


def _is_moment(value: Any) -> bool:
    """Whether an optimizer state entry is per parameter (Adam's moments), not a scalar (Adam's step count)."""
    return isinstance(value, th.Tensor) and value.dim() > 0


def _stack_critic_moments(critic: nn.Module, state_dict: dict[str, Any]) -> dict[str, Any]:
    """
    The critic optimizer's ``state_dict`` in the stacked layout, when it was saved for the per-critic one (each
    critic's head, then each critic's encoder; as it is otherwise). Moments are stacked as the parameters are;
    scalar entries are the first critic's, all critics' being equal.
    """
    named = list(critic.named_parameters())
    n_critics = int(getattr(critic, "n_critics", 0))
    parts = [[(name, p) for name, p in named if name.startswith(part)] for part in ("q_heads.", "encoders.")]
    per_critic = [(per_critic_key(name, j), p.shape[1:]) for part in parts for j in range(n_critics) for name, p in part]
    groups = state_dict["param_groups"]
    saved = [index for group in groups for index in group["params"]]
    if not per_critic or len(groups) != 1 or len(saved) != len(per_critic):
        return state_dict
    # The layout shows in the moments' shapes (the stacked ones have a leading critic axis).
    for index, (_, shape) in zip(saved, per_critic, strict=True):
        if any(_is_moment(value) and value.shape != shape for value in state_dict["state"].get(index, {}).values()):
            return state_dict
    position = {name: index for (name, _), index in zip(per_critic, saved, strict=True)}
    state: dict[int, dict[str, Any]] = {}
    for new_index, (name, _) in enumerate(named):
        rows = [state_dict["state"].get(position[per_critic_key(name, j)]) for j in range(n_critics)]
        if all(row is not None for row in rows):
            state[new_index] = {
                key: th.stack([row[key] for row in rows]) if _is_moment(value) else value
                for key, value in rows[0].items()  # type: ignore[union-attr,index]
            }
    return {"state": state, "param_groups": [{**groups[0], "params": list(range(len(named)))}]}


def upgrade_optimizer_state(module: nn.Module, optimizer: th.optim.Optimizer, state_dict: dict[str, Any]) -> dict[str, Any]:
    """
    Optimizer ``load_state_dict`` pre-hook: a state saved by an older version, in this version's layout (a new dict).

    A critic's per-critic state is stacked (:func:`_stack_critic_moments`); then every moment of the parameter's
    size but not its shape (the actor encoder's of 0.3.0 and older, without the stack axis) takes its shape.

    :param module: What ``optimizer`` trains: the actor, or a critic (``q_heads`` and ``encoders``).
    """
    state_dict = _stack_critic_moments(module, state_dict)
    params = [param for group in optimizer.param_groups for param in group["params"]]
    saved = [index for group in state_dict["param_groups"] for index in group["params"]]
    state = dict(state_dict["state"])
    for index, param in zip(saved, params, strict=False):
        if index in state:
            state[index] = {
                key: value.reshape(param.shape)
                if _is_moment(value) and value.shape != param.shape and value.numel() == param.numel()
                else value
                for key, value in state[index].items()
            }
    return {**state_dict, "state": state}


def drop_batched_critics(kwargs: dict[str, Any], what: str) -> None:
    """
    Take 0.3.0's ``batched_critics`` out of a policy's keyword arguments (in place), warning about ``what`` policy.

    It chose between one module per critic and one stack of all critics, the same model from the same seed; the
    critics are now always one stack. SB3's and sb3-contrib's own ``load`` hand it from 0.3.0's zips to the
    policy's constructor, which therefore accepts it rather than refusing.
    """
    if "batched_critics" in kwargs:
        kwargs.pop("batched_critics")
        warnings.warn(
            f"{what}: batched_critics is ignored since sb3_conther 0.4.0 (the critics are always evaluated as one "
            "stack, the same model either way); drop it from policy_kwargs.",
            DeprecationWarning,
            stacklevel=4,
        )


def check_goal_not_copied(saved: spaces.Space, given: spaces.Space) -> None:
    """
    Raise a ValueError that says why when a model's observation space (``saved``) is the env's (``given``) plus a
    copy of the goal, as in sb3_conther 0.1.0's UR3 envs (columns 60-71), whose relabelled samples kept the old goal.
    """
    if not (isinstance(saved, spaces.Dict) and isinstance(given, spaces.Dict)):
        return
    try:
        saved_obs, given_obs = saved["observation"].shape, given["observation"].shape
        goal = given["desired_goal"].shape
    except KeyError:
        return
    if not (saved_obs and given_obs and goal) or saved_obs[:-1] != given_obs[:-1]:
        return
    if saved_obs[-1] - given_obs[-1] == goal[-1]:
        raise ValueError(
            f"The model's observation has {saved_obs[-1]} values per step and the env's {given_obs[-1]}: the "
            f"{goal[-1]} more are a copy of the desired goal, which the UR3 envs of sb3_conther 0.1.0 put into the "
            "observation. HER relabels desired_goal only, so that copy showed relabelled samples two goals; since "
            "0.2.0 the observation holds the robot's state only and the goal is read from desired_goal. Such a "
            "model cannot be used with the current envs: train it again."
        )


def check_saved_version(data: dict[str, Any]) -> None:
    """Warn, naming both versions, when a zip was saved by another sb3_conther version (before 0.4.0 none is recorded)."""
    saved = data.get("sb3_conther_version")
    if saved == __version__:
        return
    what = f"sb3_conther {saved}" if saved else "sb3_conther 0.3.0 or older (no version recorded)"
    warnings.warn(
        f"This model was saved by {what}; this is sb3_conther {__version__}. Models of 0.2.0 and later "
        "load here; CHANGELOG.md lists what changed between versions.",
        stacklevel=3,
    )


def checkpoint_layers(saved: Any) -> list[Any]:
    """An env of an epoch checkpoint as the list of its layers (this version's format); 0.3.0 and older pickled the env."""
    return saved if isinstance(saved, list) else [saved]


def callback_state(state: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """``EpochEvalCallback``'s state from a checkpoint, completed by ``current``: 0.2.0's lacks ``_actor_terms``."""
    return {name: state.get(name, value) for name, value in current.items()}


def own_goal_strategy(state: dict[str, Any], parse: Any, parent: Any) -> None:
    """
    0.3.0's ContextHerReplayBuffer kept its GoalStrategy in HerReplayBuffer's ``goal_selection_strategy``: split them;
    0.4.0's development versions put FUTURE there for ``next``: what the parent's attribute holds now (``parent``).
    """
    if "goal_strategy" not in state:
        state["goal_strategy"] = parse(state["goal_selection_strategy"])
    state["goal_selection_strategy"] = parent(state["goal_strategy"])


def window_space_apart(state: dict[str, Any]) -> None:
    """Before 0.4.0 ContextHerReplayBuffer overwrote HerReplayBuffer's ``observation_space`` with the windows' space."""
    if "window_space" not in state:
        state["window_space"] = state["observation_space"]
        state["observation_space"] = state.pop("step_space", state["observation_space"])


#: 0.3.0's flat modules whose classes older files pickled, and where they live now.
MOVED_MODULES = {
    "sb3_conther.wrappers": "sb3_conther.core.wrappers",
    "sb3_conther.buffers": "sb3_conther.core.buffers",
    "sb3_conther.torch_layers": "sb3_conther.core.layers",
    "sb3_conther.policies": "sb3_conther.core.policies",
    "sb3_conther.sac_policies": "sb3_conther.core.policies",
    "sb3_conther.mlp_policies": "sb3_conther.core.mlp_policies",
    "sb3_conther.callbacks": "sb3_conther.protocol.callbacks",
    "sb3_conther.checkpoint": "sb3_conther.protocol.checkpoint",
}


def alias_moved_modules() -> None:
    """Make each old module name of :data:`MOVED_MODULES` import its new module, as unpickling does (no extra import:
    the package imports them all)."""
    for old, new in MOVED_MODULES.items():
        sys.modules.setdefault(old, importlib.import_module(new))


def settings_not_saved(model: Any, data: dict[str, Any]) -> None:
    """
    A CONTHER saved before ``exploration_noise`` existed explored with its saved ``action_noise`` alone: say so,
    rather than report the constructor's default of 0.2 it never used.
    """
    if "exploration_noise" not in data:
        model.exploration_noise = 0.0
