"""Epoch checkpoints that let an interrupted run continue as if it had never stopped.

A checkpoint holds everything the rest of a run depends on: networks and optimisers, the algorithm's
counters and last observation, the filled part of the replay buffer, the training and validation envs
(pickled whole: MuJoCo state, random generators and VecNormalize statistics included), the global random
states and the callback's own state. Restored at an epoch boundary, a run repeats the uninterrupted one
step for step.

Writing is atomic: the files go into ``<dir>/epoch_<n>.tmp``, with their SHA-256 in ``manifest.json``, and
the folder is renamed to ``epoch_<n>`` only when complete. Loading checks every file against the manifest
and falls back to the previous checkpoint when one is missing, half-written or corrupt.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import pickle
import random
import shutil
from pathlib import Path
from typing import Any

import cloudpickle
import numpy as np
import torch as th
from gymnasium.utils import EzPickle
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_pkl, recursive_getattr, save_to_pkl
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_conther import legacy

MANIFEST = "manifest.json"
#: The files of a whole checkpoint, besides the manifest.
FILES = ("torch.pt", "state.pkl", "envs.pkl", "buffer.pkl")
#: Checkpoints kept: the newest, and one to fall back to if the newest turns out damaged.
KEEP = 2
_FOLDERS = "epoch_[0-9][0-9][0-9][0-9]"
#: Algorithm attributes a run's continuation depends on (SB3's ``_setup_learn`` resets them).
MODEL_STATE = (
    "num_timesteps",
    "_n_updates",
    "_episode_num",
    "_last_obs",
    "_last_original_obs",
    "_last_episode_starts",
    "_current_progress_remaining",
    "action_noise",
    "ep_info_buffer",
    "ep_success_buffer",
)
#: Replay buffer arrays indexed by buffer row (first axis), HerReplayBuffer's episode bookkeeping included.
BUFFER_ARRAYS = ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length", "infos")


class CheckpointError(RuntimeError):
    """A checkpoint folder that cannot be used (missing, incomplete or corrupt files)."""


class EnvsNotPicklable(CheckpointError):
    """The run's envs cannot be pickled into a checkpoint (an attribute that pickle refuses)."""


def _sha256(path: Path) -> str:
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def _layers(env: VecEnv | None) -> list[Any] | None:
    """
    ``env`` as the list of its layers, outermost VecEnv wrapper first, for pickling: SB3's VecNormalize leaves
    out its ``venv`` when pickled (``__getstate__``), so :func:`_relink` gives it back after loading.
    """
    if env is None:
        return None
    layers: list[Any] = []
    vec: Any = env
    while vec is not None:
        layers.append(vec)
        vec = getattr(vec, "venv", None)
    return layers


def _relink(layers: list[Any]) -> VecEnv | None:
    """The env of :func:`_layers`' list."""
    for outer, inner in itertools.pairwise(layers):
        if isinstance(outer, VecNormalize):
            outer.set_venv(inner)  # its venv, and the running returns (zero at an epoch's end, an episode's end)
    return layers[0]


def _log_writers(env: VecEnv | None) -> list[Any]:
    """
    Every wrapper in ``env`` that writes a log file (SB3's Monitor and VecMonitor), outermost first: open files
    do not pickle, and a resumed run writes into its own new log files, put in on loading.
    """
    found: list[Any] = []
    for vec in _layers(env) or []:
        if hasattr(vec, "results_writer"):
            found.append(vec)
        if hasattr(vec, "envs"):  # DummyVecEnv: walk each env's gymnasium wrappers
            for sub in vec.envs:
                while sub is not None:
                    if hasattr(sub, "results_writer"):
                        found.append(sub)
                    sub = getattr(sub, "env", None)
        elif not hasattr(vec, "venv"):
            raise CheckpointError(
                f"Checkpoints need the envs in this process (DummyVecEnv), got {type(vec).__name__}; "
                "use n_envs with vec_env_type 'dummy'."
            )
    return found


def _with_state(cls: type, state: dict[str, Any]) -> Any:
    """An object of ``cls`` with ``state`` as its attributes, its ``__init__`` not run (see :class:`_StatePickler`)."""
    obj: Any = object.__new__(cls)
    obj.__dict__.update(state)
    return obj


def _nothing() -> None:
    pass


#: (module, class) of the objects that hold an OpenGL context or a window: MuJoCo's renderer and
#: Gymnasium's MuJoCo viewers (its MujocoRenderer makes a new one at the next render()).
VIEWERS = {
    ("mujoco.rendering.classic.renderer", "Renderer"),
    ("mujoco.renderer", "Renderer"),
    ("gymnasium.envs.mujoco.mujoco_rendering", "BaseRender"),
}


class _StatePickler(cloudpickle.Pickler):
    """
    cloudpickle, except that an env using Gymnasium's ``EzPickle`` is pickled with its state.

    ``EzPickle`` pickles only an env's constructor arguments: every MuJoCo env of Gymnasium and Gymnasium-Robotics
    would come back never reset, its goal, physics and random generator gone. Here such an env keeps its attributes;
    a viewer (:data:`VIEWERS`) comes back as None, and is made again at the next ``render()``.
    """

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, type):
            return super().reducer_override(obj)
        if isinstance(obj, EzPickle):
            return _with_state, (type(obj), obj.__dict__)
        if any((cls.__module__, cls.__name__) in VIEWERS for cls in type(obj).__mro__):
            return _nothing, ()
        return super().reducer_override(obj)


def _buffer_state(buffer: ReplayBuffer) -> dict[str, Any]:
    """The filled rows of every buffer array, and the scalars that locate them."""
    rows = buffer.buffer_size if buffer.full else buffer.pos
    state: dict[str, Any] = {"pos": buffer.pos, "full": buffer.full, "rows": rows}
    for name in ("observations", "next_observations"):
        stored = getattr(buffer, name)
        state[name] = {k: v[:rows] for k, v in stored.items()} if isinstance(stored, dict) else stored[:rows]
    for name in BUFFER_ARRAYS:
        if isinstance(getattr(buffer, name, None), np.ndarray):
            state[name] = getattr(buffer, name)[:rows]
    if hasattr(buffer, "_current_ep_start"):
        state["_current_ep_start"] = buffer._current_ep_start.copy()
    return state


def _restore_buffer(buffer: ReplayBuffer, state: dict[str, Any]) -> None:
    rows = state["rows"]
    for name in ("observations", "next_observations"):
        stored, saved = getattr(buffer, name), state[name]
        if isinstance(stored, dict):
            for key in stored:
                stored[key][:rows] = saved[key]
        else:
            stored[:rows] = saved
    for name in BUFFER_ARRAYS:
        if name in state:
            getattr(buffer, name)[:rows] = state[name]
    buffer.pos, buffer.full = state["pos"], state["full"]
    if "_current_ep_start" in state:
        buffer._current_ep_start = state["_current_ep_start"]  # type: ignore[attr-defined]


def save_checkpoint(
    directory: str | os.PathLike, epoch: int, model: OffPolicyAlgorithm, eval_env: VecEnv | None, extra: dict[str, Any]
) -> Path:
    """
    Write the checkpoint of the end of ``epoch`` atomically into a folder of ``directory``; keep the last ``KEEP``.

    :param model: The algorithm, between two rollouts (after its gradient steps).
    :param eval_env: The validation env, whose random state the next validations continue.
    :param extra: The caller's own state (picklable), given back by :func:`load_checkpoint`.
    :return: The checkpoint folder.
    """
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    final, tmp = root / f"epoch_{epoch:04d}", root / f"epoch_{epoch:04d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    # One th.save of networks and optimisers: exact tensors, no zip round trip through SB3's format.
    names = ["policy", *(name for name in model._get_torch_save_params()[0] if name != "policy")]
    th.save({name: recursive_getattr(model, name).state_dict() for name in names}, tmp / "torch.pt")
    random_state = {"numpy": np.random.get_state(), "python": random.getstate(), "torch": th.get_rng_state()}
    model_state = {name: getattr(model, name) for name in MODEL_STATE if hasattr(model, name)}
    with open(tmp / "state.pkl", "wb") as file:
        pickle.dump({"model": model_state, "random": random_state, "extra": extra}, file)
    envs = {"train": model.get_env(), "eval": eval_env}
    writers = [(w, w.results_writer) for env in envs.values() for w in _log_writers(env)]
    try:
        for wrapper, _ in writers:
            wrapper.results_writer = None
        with open(tmp / "envs.pkl", "wb") as file:
            _StatePickler(file).dump({name: _layers(env) for name, env in envs.items()})
    except (pickle.PicklingError, TypeError, ValueError, AttributeError) as error:
        shutil.rmtree(tmp, ignore_errors=True)
        raise EnvsNotPicklable(f"the envs do not pickle ({type(error).__name__}: {error})") from error
    finally:
        for wrapper, writer in writers:
            wrapper.results_writer = writer
    assert model.replay_buffer is not None
    save_to_pkl(tmp / "buffer.pkl", _buffer_state(model.replay_buffer))  # pickle's highest protocol, as SB3 saves buffers
    files = sorted(path.name for path in tmp.iterdir())
    manifest = {"epoch": epoch, "files": {name: _sha256(tmp / name) for name in files}}
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
    for path in tmp.iterdir():
        with open(path, "rb") as file:
            os.fsync(file.fileno())
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)  # the checkpoint exists only once it is whole
    for old in sorted(root.glob(_FOLDERS))[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def checked(folder: Path) -> int:
    """The epoch of a complete checkpoint folder; CheckpointError naming what is wrong otherwise."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{folder.name} has no readable {MANIFEST} ({error})") from error
    files = manifest.get("files", {})
    for name, digest in files.items():
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"{folder.name}/{name} is missing")
        if _sha256(path) != digest:
            raise CheckpointError(f"{folder.name}/{name} does not match its checksum (half-written or corrupt)")
    if set(files) != set(FILES):
        raise CheckpointError(f"{folder.name} lists {sorted(files)}, not a whole checkpoint")
    return int(manifest["epoch"])


def latest_checkpoint(directory: str | os.PathLike, verbose: int = 1) -> Path | None:
    """The newest checkpoint that passes its checks, saying why any newer one was passed over."""
    root = Path(directory)
    if not root.is_dir():
        return None
    for folder in sorted(root.glob(_FOLDERS), reverse=True):
        try:
            checked(folder)
            return folder
        except CheckpointError as error:
            if verbose:
                print(f"sb3_conther: checkpoint {error}; using the one before it", flush=True)
    return None


def load_checkpoint(folder: Path, model: OffPolicyAlgorithm) -> tuple[VecEnv, VecEnv | None, dict[str, Any]]:
    """
    Put the state of checkpoint ``folder`` into ``model`` (networks, optimisers, counters, buffer, random states).

    :return: The training and validation envs as they were (for the model and the callback), and ``extra``.
    """
    checked(folder)
    torch_state = th.load(folder / "torch.pt", map_location=model.device, weights_only=False)
    for name, state_dict in torch_state.items():  # the policy first, as saved
        recursive_getattr(model, name).load_state_dict(state_dict)
    state = load_from_pkl(folder / "state.pkl")
    for name, value in state["model"].items():
        setattr(model, name, value)
    assert model.replay_buffer is not None
    _restore_buffer(model.replay_buffer, load_from_pkl(folder / "buffer.pkl"))
    saved = load_from_pkl(folder / "envs.pkl")
    envs = {name: _relink(legacy.checkpoint_layers(layers)) for name, layers in saved.items()}
    # The restored monitors write into this run's log files, as the envs this run made would have.
    for old, new in zip(_log_writers(envs["train"]), _log_writers(model.get_env()), strict=False):
        old.results_writer = new.results_writer
    np.random.set_state(state["random"]["numpy"])
    random.setstate(state["random"]["python"])
    th.set_rng_state(state["random"]["torch"])
    assert envs["train"] is not None, f"{folder} holds no training env"
    return envs["train"], envs["eval"], state["extra"]
