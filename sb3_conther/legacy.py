"""
What older sb3_conther versions saved, read by this one: every conversion and check of an old zip,
state dict or checkpoint, in one place that the modules loading them call.

- Critics: sb3_conther 0.1.0 and 0.2.0 kept one module per Q-network (heads ``qf{j}.*``, encoders
  ``features_extractors.{j}.encoder.*``); 0.3.0 and this version keep one stack of all of them (row j
  of ``q_heads.*`` and ``encoders.*``). :func:`stack_critic_state` converts a state dict,
  :func:`upgrade_optimizer_state` the critic optimizer's state.
- Actor: up to 0.3.0 the actor's encoder had parameters without a stack axis; it is now a stack of
  one. :func:`add_stack_axis` converts a state dict, :func:`upgrade_optimizer_state` Adam's moments.
- ``batched_critics``, 0.3.0's choice between the two critic layouts, no longer chooses anything
  (:func:`drop_batched_critics`).
- 0.1.0's UR3 envs copied the goal into the observation: :func:`check_goal_not_copied` says so.
- Zips record the version that saved them since 0.4.0: :func:`check_saved_version`.
- Epoch checkpoints: up to 0.3.0 each env was pickled whole rather than as its list of layers
  (:func:`checkpoint_layers`), and 0.2.0's callback state lacks the actor-loss terms
  (:func:`callback_state`).
- Modules: up to 0.3.0 the package was one flat folder; zips and checkpoints pickled classes by
  those module names (``sb3_conther.policies.TransformerTD3Policy``), which
  :func:`alias_moved_modules` keeps importable.
- Replay buffers pickled by 0.3.0 and older kept the buffer's own strategy in HerReplayBuffer's
  attribute (:func:`own_goal_strategy`).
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
    Turn the per-critic entries of a critic's ``state`` into this version's stacked ones, in place.

    ``features_extractors.{j}.encoder.NAME`` becomes row j of ``encoders.NAME`` and ``qf{j}.NAME`` row j
    of ``q_heads.NAME``; other entries stay.

    :param state: A state dict (the critic's, or one holding it under ``prefix``).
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
    """
    ``load_state_dict`` pre-hook of an encoder: entries one dimension short of their parameter get a stack axis of one.

    Such entries are those of one encoder without the stack axis, the actor's as 0.3.0 and older saved it.
    """
    for name, param in module.named_parameters():
        value = state_dict.get(prefix + name)
        if isinstance(value, th.Tensor) and value.dim() == param.dim() - 1:
            state_dict[prefix + name] = value.unsqueeze(0)


def per_critic_key(stacked: str, j: int) -> str:
    """
    The per-critic (0.2.0) name of critic j's row of a stacked critic parameter.

    :param stacked: A stacked name, ``encoders.NAME`` or ``q_heads.NAME``.
    :param j: Index of the critic.
    :return: ``features_extractors.{j}.encoder.NAME`` or ``qf{j}.NAME``.
    """
    match = _STACKED_CRITIC_KEY.fullmatch(stacked)
    if match is None:
        raise KeyError(f"{stacked!r} is not a stacked critic parameter (encoders.* or q_heads.*).")
    part, name = match.groups()
    return f"features_extractors.{j}.encoder.{name}" if part == "encoders" else f"qf{j}.{name}"


def _stack_critic_moments(critic: nn.Module, state_dict: dict[str, Any]) -> dict[str, Any]:
    """
    The critic optimizer's ``state_dict`` in the stacked layout, when it was saved for the per-critic one.

    The per-critic layout listed each critic's head, then each critic's encoder. Its per-parameter
    state tensors (Adam's moments) are stacked as the parameters are; other entries (Adam's step
    count) are taken from the first critic's, all critics' being equal. A state of any other layout
    is returned as it is.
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
        for value in state_dict["state"].get(index, {}).values():
            if isinstance(value, th.Tensor) and value.dim() > 0 and value.shape != shape:
                return state_dict
    position = {name: index for (name, _), index in zip(per_critic, saved, strict=True)}
    state: dict[int, dict[str, Any]] = {}
    for new_index, (name, _) in enumerate(named):
        rows = [state_dict["state"].get(position[per_critic_key(name, j)]) for j in range(n_critics)]
        if all(row is not None for row in rows):
            state[new_index] = {
                key: th.stack([row[key] for row in rows]) if isinstance(value, th.Tensor) and value.dim() > 0 else value
                for key, value in rows[0].items()  # type: ignore[union-attr,index]
            }
    return {"state": state, "param_groups": [{**groups[0], "params": list(range(len(named)))}]}


def upgrade_optimizer_state(module: nn.Module, optimizer: th.optim.Optimizer, state_dict: dict[str, Any]) -> dict[str, Any]:
    """
    Optimizer ``load_state_dict`` pre-hook: a state saved by an older version, in this version's layout.

    A critic's state of the per-critic layout is stacked (:func:`_stack_critic_moments`); then every
    per-parameter tensor of the parameter's size but not its shape (the actor encoder's moments of
    0.3.0 and older, without the stack axis) takes the parameter's shape.

    :param module: What ``optimizer`` trains: the actor, or a critic (``q_heads`` and ``encoders``).
    :param optimizer: The optimizer.
    :param state_dict: The state to load.
    :return: The state in this version's layout (a new dict; ``state_dict`` is left as it is).
    """
    state_dict = _stack_critic_moments(module, state_dict)
    params = [param for group in optimizer.param_groups for param in group["params"]]
    saved = [index for group in state_dict["param_groups"] for index in group["params"]]
    state = dict(state_dict["state"])
    for index, param in zip(saved, params, strict=False):
        if index in state:
            state[index] = {
                key: value.reshape(param.shape)
                if isinstance(value, th.Tensor)
                and value.dim() > 0
                and value.shape != param.shape
                and value.numel() == param.numel()
                else value
                for key, value in state[index].items()
            }
    return {**state_dict, "state": state}


def drop_batched_critics(kwargs: dict[str, Any], what: str) -> None:
    """
    Take 0.3.0's ``batched_critics`` out of a policy's keyword arguments, with a DeprecationWarning.

    It chose between one module per critic and one stack of all critics; both built the same model from
    the same seed (the same draws, the same function) and the critics are now always one stack, so the
    value is ignored. Zips and pickled policies of 0.3.0 that carry it reach the policy's constructor
    through SB3's and sb3-contrib's own ``load``, so the constructor accepts it rather than refusing.

    :param kwargs: The policy's extra keyword arguments, changed in place.
    :param what: The policy, named in the warning.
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
    Raise a ValueError that says why when a model's observation is the env's plus a copy of the goal.

    sb3_conther 0.1.0's UR3 envs copied the desired goal into ``observation`` (the target at columns
    60-62, the obstacles at 63-71); HER relabels ``desired_goal`` only, so that copy kept the old goal
    in relabelled samples. Since 0.2.0 the observation is the robot's own state.

    :param saved: The observation space the model was trained on.
    :param given: The new environment's observation space.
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
    """
    An env of an epoch checkpoint as the list of its layers, outermost first ([None] for no env).

    This version pickles each env as that list; 0.3.0 and older pickled the env itself.
    """
    return saved if isinstance(saved, list) else [saved]


def callback_state(state: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """
    ``EpochEvalCallback``'s state from a checkpoint, completed by ``current`` where an older one lacks an entry.

    A checkpoint of 0.2.0 has no ``_actor_terms``: the epoch it ends in logs them from the resumption on.
    """
    return {name: state.get(name, value) for name, value in current.items()}


def own_goal_strategy(state: dict[str, Any], parse: Any, upstream: Any) -> None:
    """0.3.0's ContextHerReplayBuffer kept its GoalStrategy in HerReplayBuffer's ``goal_selection_strategy``: split them."""
    if "goal_strategy" not in state:
        state["goal_strategy"] = parse(state["goal_selection_strategy"])
        state["goal_selection_strategy"] = upstream(state["goal_strategy"])


#: 0.3.0's flat modules whose classes older files pickled (policies, buffers, wrappers, settings), and where they live now.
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
    """Let ``import sb3_conther.policies`` (and the others moved) find the module its classes moved to, as unpickling does.

    The package imports every one of them anyway, so the aliases cost no import.
    """
    for old, new in MOVED_MODULES.items():
        sys.modules.setdefault(old, importlib.import_module(new))
