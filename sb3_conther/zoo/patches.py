"""
Every write sb3_conther makes into rl_zoo3 (2.9.2), in one place, each where rl_zoo3 offers no public hook.

What rl_zoo3 does offer is used instead: dotted class names in YAML (resolved by its own ``get_wrapper_class``,
``get_callback_list``, ``get_class_by_name``), ``--gym-packages``, and subclassing ``ExperimentManager``. The rest
is :data:`PATCHES`: each names the rl_zoo3 code it stands in for and carries a ``check``, which
``tests/test_zoo_patches.py`` runs so that a change in rl_zoo3 fails there, naming the patch, before a user's run.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from functools import partial
from typing import Any

import optuna
import rl_zoo3
import rl_zoo3.enjoy
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
import rl_zoo3.train
import rl_zoo3.utils

#: The algorithms whose YAML may use the context policy and buffer (sac/tqc: sb3_conther's SAC/TQC
#: context policies; the entries fall back to rl_zoo3's own sampler for every other YAML).
CONTEXT_ALGOS = ("conther", "td3", "sac", "tqc")

#: The sampler of the trial this thread is running (set by ContextExperimentManager.objective).
#: A ContextVar, not a swap of the table entry: Optuna's ``--n-jobs`` runs trials in threads.
TRIAL_SAMPLER: ContextVar[Callable[[optuna.Trial], dict[str, Any]] | None] = ContextVar("TRIAL_SAMPLER", default=None)


@contextmanager
def sampling_with(sampler: Callable[[optuna.Trial], dict[str, Any]]) -> Iterator[None]:
    """Make ``sampler`` the one rl_zoo3's objective calls for the trials this thread runs inside the block."""
    token = TRIAL_SAMPLER.set(sampler)
    try:
        yield
    finally:
        TRIAL_SAMPLER.reset(token)


class ContextSampler:
    """A ``HYPERPARAMS_SAMPLER`` entry: the running context trial's sampler, else rl_zoo3's own for the algo."""

    def __init__(self, fallback: Callable[..., dict[str, Any]]) -> None:
        self.fallback = fallback

    def __call__(self, trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
        sampler = TRIAL_SAMPLER.get()
        return self.fallback(trial, n_actions, n_envs, additional_args) if sampler is None else sampler(trial)


@dataclass(frozen=True)
class Plugin:
    """What the patches put into rl_zoo3, from :func:`sb3_conther.zoo.register` (this module imports no sb3_conther)."""

    algorithm: type
    experiment_manager: type
    #: A context trial's raw params -> the model's hyperparameters, and the keys that tell such a trial.
    convert_trial: Callable[[dict[str, Any]], dict[str, Any]]
    trial_keys: frozenset[str]


class ContextConverter:
    """A ``HYPERPARAMS_CONVERTER`` entry: sb3_conther's conversion for a context trial's params, else rl_zoo3's."""

    def __init__(self, fallback: Callable[[dict[str, Any]], dict[str, Any]], plugin: Plugin) -> None:
        self.fallback, self.plugin = fallback, plugin

    def __call__(self, params: dict[str, Any]) -> dict[str, Any]:
        return self.plugin.convert_trial(params) if self.plugin.trial_keys & set(params) else self.fallback(params)


def _source_has(obj: Any, text: str, patch: str) -> None:
    if text not in inspect.getsource(obj):
        raise AssertionError(
            f"rl_zoo3 {rl_zoo3.__version__}: {obj.__module__}.{obj.__qualname__} no longer contains {text!r}, which "
            f"sb3_conther's patch {patch!r} stands in for (written against rl_zoo3 2.9.2); update "
            "sb3_conther/zoo/patches.py for the new code."
        )


def _attribute(module: Any, name: str, patch: str) -> Any:
    if not hasattr(module, name):
        raise AssertionError(
            f"{module.__name__}.{name} is gone, and sb3_conther's patch {patch!r} writes there (rl_zoo3 2.9.2 had "
            "it); update sb3_conther/zoo/patches.py for the new rl_zoo3."
        )
    return getattr(module, name)


def _check_algos() -> None:
    algos = _attribute(rl_zoo3.utils, "ALGOS", "algos")
    assert isinstance(algos, dict), f"rl_zoo3.utils.ALGOS is a {type(algos).__name__}, no longer a dict (patch 'algos')."
    for module in (rl_zoo3.train, rl_zoo3.enjoy, rl_zoo3.exp_manager):
        # The modules bind the dict itself at import: one entry reaches all of them only if it is the same dict.
        assert _attribute(module, "ALGOS", "algos") is algos, (
            f"{module.__name__}.ALGOS is no longer rl_zoo3.utils.ALGOS: patch 'algos' would not reach it."
        )
    _source_has(rl_zoo3.train.train, "choices=list(ALGOS.keys())", "algos")
    _source_has(rl_zoo3.exp_manager.ExperimentManager.setup_experiment, "ALGOS[self.algo](", "algos")


#: rl_zoo3 2.9.2's own list of algorithms that enjoy and record_video load with a replay buffer of one row.
PLAY_OFF_POLICY = 'off_policy_algos = ["qrdqn", "dqn", "ddpg", "sac", "her", "td3", "tqc"]'


def _check_playing() -> None:
    # Imported here only: main() runs this script with runpy, which warns about a module imported before.
    import rl_zoo3.record_video

    for obj in (rl_zoo3.enjoy.enjoy, rl_zoo3.record_video):
        for text in (PLAY_OFF_POLICY, "kwargs.update(dict(buffer_size=1))", "ALGOS[algo].load(model_path"):
            _source_has(obj, text, "playing")


def _check_experiment_manager() -> None:
    current = _attribute(rl_zoo3.train, "ExperimentManager", "experiment_manager")
    assert issubclass(current, rl_zoo3.exp_manager.ExperimentManager)
    _source_has(rl_zoo3.train.train, "exp_manager = ExperimentManager(", "experiment_manager")


def _check_table(patch: str, name: str, caller: str, args: str) -> None:
    """Patch ``patch``'s table ``name`` is exp_manager's too, has the 'td3' entry it falls back to, and is called as
    ``name[self.algo](args)`` in ``ExperimentManager.<caller>``."""
    table = _attribute(rl_zoo3.hyperparams_opt, name, patch)
    assert _attribute(rl_zoo3.exp_manager, name, patch) is table
    assert "td3" in table, f"rl_zoo3's {name} has no 'td3' entry, which 'conther' falls back to (patch {patch!r})."
    _source_has(getattr(rl_zoo3.exp_manager.ExperimentManager, caller), f"{name}[self.algo]({args})", patch)


def _install_algos(plugin: Plugin) -> None:
    rl_zoo3.utils.ALGOS["conther"] = plugin.algorithm


def _install_playing(plugin: Plugin) -> None:
    """
    For ``enjoy`` and ``record_video`` (after 'algos'): ``--algo conther`` loads with a buffer of one row, as rl_zoo3
    loads the algorithms of :data:`PLAY_OFF_POLICY`, rather than the trained model's million rows to play 100 steps.
    ``train`` keeps ``CONTHER`` itself, so ``--trained-agent`` continues with the buffer it was trained with.
    """

    class PlayingCONTHER(plugin.algorithm):  # type: ignore[misc,name-defined]
        """CONTHER as enjoy and record_video load it: a replay buffer of one row, as rl_zoo3 does for TD3."""

        @classmethod
        def load(cls, path: Any, env: Any = None, **kwargs: Any) -> Any:  # type: ignore[override]
            kwargs.setdefault("buffer_size", 1)  # the trained policy plays; nothing is stored or sampled
            return super().load(path, env=env, **kwargs)

    rl_zoo3.utils.ALGOS["conther"] = PlayingCONTHER


def _install_experiment_manager(plugin: Plugin) -> None:
    rl_zoo3.train.ExperimentManager = plugin.experiment_manager  # type: ignore[misc,assignment]


def _wrap_entries(table: dict[str, Any], entry: type, wrap: Callable[[Any], Any]) -> None:
    """Give each of :data:`CONTEXT_ALGOS` the ``entry`` made by ``wrap`` from rl_zoo3's own (conther: td3's)."""
    for algo in CONTEXT_ALGOS:
        current = table.get(algo, table["td3"])  # conther's plain YAMLs are TD3's search space
        if not isinstance(current, entry):  # register() is idempotent
            table[algo] = wrap(current)


def _install_sampler(plugin: Plugin) -> None:
    _wrap_entries(rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER, ContextSampler, ContextSampler)


def _install_converter(plugin: Plugin) -> None:
    _wrap_entries(rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER, ContextConverter, lambda own: ContextConverter(own, plugin))


@dataclass(frozen=True)
class ZooPatch:
    """One write into rl_zoo3: what it stands in for, why no public hook serves, how to check it still fits."""

    name: str
    replaces: str
    why: str
    install: Callable[[Plugin], None]
    check: Callable[[], None]
    #: The zoo_plugin.py commands it is for; empty: all of them.
    commands: tuple[str, ...] = ()


PATCHES: tuple[ZooPatch, ...] = (
    ZooPatch(
        "algos",
        "rl_zoo3/utils.py `ALGOS` (line 27), read by train.py:23 / enjoy.py:24 / record_video.py:19 for the "
        "--algo choices and by exp_manager.py:237,756,827, enjoy.py:204, record_video.py:131 for the class",
        "rl_zoo3 has no algorithm registry or entry point; the --algo choices are fixed from this dict when "
        "each command builds its parser.",
        _install_algos,
        _check_algos,
    ),
    ZooPatch(
        "playing",
        "rl_zoo3/enjoy.py:127,177-179 and record_video.py:71,108-110: `off_policy_algos`, a list local to each "
        "command, whose algorithms load with buffer_size=1",
        "the list cannot be reached from outside; for these two commands only, the 'algos' entry becomes a "
        "CONTHER whose load defaults to buffer_size=1.",
        _install_playing,
        _check_playing,
        commands=("enjoy", "record_video"),
    ),
    ZooPatch(
        "experiment_manager",
        "rl_zoo3/train.py:233 `exp_manager = ExperimentManager(...)`",
        "train() builds ExperimentManager by its module-global name and takes no class argument; the subclass "
        "(ContextExperimentManager) is how the context YAMLs get their Optuna space, trial reloads, and "
        "--algo td3 runs of CONTHER YAMLs.",
        _install_experiment_manager,
        _check_experiment_manager,
    ),
    ZooPatch(
        "sampler",
        "rl_zoo3/hyperparams_opt.py `HYPERPARAMS_SAMPLER` (line 492), called at exp_manager.py:814",
        "the table is the only way to give an algorithm a search space; 'conther' needs an entry at all, and the "
        "context algos' entries defer to the running context trial (TRIAL_SAMPLER), else to rl_zoo3's own.",
        _install_sampler,
        partial(_check_table, "sampler", "HYPERPARAMS_SAMPLER", "objective", "trial, self.n_actions, n_envs, additional_args"),
    ),
    ZooPatch(
        "converter",
        "rl_zoo3/hyperparams_opt.py `HYPERPARAMS_CONVERTER` (line 507), called by load_trial at exp_manager.py:397",
        "--trial-id reloads a trial's params through this table only; the context trials' params (d_model, "
        "context_len, ...) need sb3_conther's conversion.",
        _install_converter,
        partial(_check_table, "converter", "HYPERPARAMS_CONVERTER", "load_trial", "params"),
    ),
)


def install(plugin: Plugin, command: str | None = None) -> None:
    """Apply every patch for ``command`` (None: those for every command), in order (idempotent)."""
    for patch in PATCHES:
        if not patch.commands or command in patch.commands:
            patch.install(plugin)
