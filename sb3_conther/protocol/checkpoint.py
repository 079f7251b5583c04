"""Epoch checkpoints that let an interrupted run continue as if it had never stopped.

A checkpoint holds everything the rest of a run depends on: the networks and their optimisers, the
algorithm's counters and last observation, the filled part of the replay buffer, the training and
validation envs (pickled whole, layer by layer, MuJoCo state, random generators and VecNormalize
statistics included), the global random states (NumPy, torch, Python) and the callback's own state.
Restored at an epoch boundary, a run then repeats the uninterrupted one step for step.

Writing is atomic: the files go into ``<dir>/epoch_<n>.tmp``, each with its SHA-256 in
``manifest.json``, and the folder is renamed to ``epoch_<n>`` only when complete. Loading checks
every file against the manifest and falls back to the previous checkpoint (the last two are kept)
when one is missing, half-written or corrupt.
"""

from __future__ import annotations

import hashlib
import io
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
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_conther import legacy

MANIFEST = "manifest.json"
#: Checkpoints kept: the newest, and one to fall back to if the newest turns out damaged.
KEEP = 2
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
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _log_writers(env: VecEnv | None) -> list[Any]:
    """
    Every wrapper in ``env`` that writes a log file (SB3's Monitor and VecMonitor), outermost first.

    Open files do not pickle, and a resumed run writes its logs into its own new folder anyway:
    their writers are taken out for pickling and the new run's are put in on loading.
    """
    found: list[Any] = []
    vec: Any = env
    while vec is not None:
        if hasattr(vec, "results_writer"):
            found.append(vec)
        if hasattr(vec, "envs"):  # DummyVecEnv: walk each env's gymnasium wrappers
            for sub in vec.envs:
                while sub is not None:
                    if hasattr(sub, "results_writer"):
                        found.append(sub)
                    sub = getattr(sub, "env", None)
        elif not hasattr(vec, "venv") and env is not None:
            raise CheckpointError(
                f"Checkpoints need the envs in this process (DummyVecEnv), got {type(vec).__name__}; "
                "use n_envs with vec_env_type 'dummy'."
            )
        vec = getattr(vec, "venv", None)
    return found


def _with_state(cls: type, state: dict[str, Any]) -> Any:
    """An object of ``cls`` with ``state`` as its attributes, its ``__init__`` not run (see :class:`_StatePickler`)."""
    obj: Any = object.__new__(cls)
    obj.__dict__.update(state)
    return obj


def _nothing() -> None:
    return None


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

    ``EzPickle`` pickles only an env's constructor arguments and builds a new env from them when loaded:
    every MuJoCo env of Gymnasium and Gymnasium-Robotics (FetchReach among them) would come back never
    reset, its goal, physics and random generator gone, and the resumed run would fail or diverge at
    its first step. Here such an env keeps its attributes (MuJoCo's model and data pickle as they are);
    a viewer it rendered through (:data:`VIEWERS`, an OpenGL context that cannot be pickled) comes
    back as None, and is made again at the next ``render()``.
    """

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, type):
            return super().reducer_override(obj)
        if isinstance(obj, EzPickle):
            return _with_state, (type(obj), obj.__dict__)
        if any((cls.__module__, cls.__name__) in VIEWERS for cls in type(obj).__mro__):
            return _nothing, ()
        return super().reducer_override(obj)


def _layers(env: VecEnv | None) -> list[Any] | None:
    """
    ``env`` as the list of its layers, outermost VecEnv wrapper first, for pickling.

    SB3's VecNormalize leaves out its ``venv`` when pickled (``__getstate__``), so a normalised env
    pickled whole comes back without the envs it wraps. Pickled as a list, every layer is kept (shared
    objects once), and :func:`_relink` gives each VecNormalize its inner env back.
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
    Write the checkpoint of the end of ``epoch`` atomically; keep the last ``KEEP``.

    :param directory: Folder of this run's checkpoints.
    :param epoch: The epoch just finished.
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
    torch_state = {"policy": model.policy.state_dict()}
    for name in model._get_torch_save_params()[0]:
        if name != "policy":
            obj: Any = model
            for part in name.split("."):
                obj = getattr(obj, part)
            torch_state[name] = obj.state_dict()
    th.save(torch_state, tmp / "torch.pt")
    with open(tmp / "state.pkl", "wb") as file:
        pickle.dump(
            {
                "model": {name: getattr(model, name) for name in MODEL_STATE if hasattr(model, name)},
                "random": {
                    "numpy": np.random.get_state(),
                    "python": random.getstate(),
                    "torch": th.get_rng_state(),
                },
                "extra": extra,
            },
            file,
        )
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
    with open(tmp / "buffer.pkl", "wb") as file:
        pickle.dump(_buffer_state(model.replay_buffer), file, protocol=pickle.HIGHEST_PROTOCOL)
    files = sorted(path.name for path in tmp.iterdir())
    manifest = {"epoch": epoch, "files": {name: _sha256(tmp / name) for name in files}}
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1))
    for path in tmp.iterdir():
        with open(path, "rb") as file:
            os.fsync(file.fileno())
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)  # the checkpoint exists only once it is whole
    for old in sorted(root.glob("epoch_[0-9][0-9][0-9][0-9]"))[:-KEEP]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def checked(folder: Path) -> int:
    """The epoch of a complete checkpoint folder; CheckpointError naming what is wrong otherwise."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{folder.name} has no readable {MANIFEST} ({error})") from error
    for name, digest in manifest.get("files", {}).items():
        path = folder / name
        if not path.is_file():
            raise CheckpointError(f"{folder.name}/{name} is missing")
        if _sha256(path) != digest:
            raise CheckpointError(f"{folder.name}/{name} does not match its checksum (half-written or corrupt)")
    if set(manifest.get("files", {})) != {"torch.pt", "state.pkl", "envs.pkl", "buffer.pkl"}:
        raise CheckpointError(f"{folder.name} lists {sorted(manifest.get('files', {}))}, not a whole checkpoint")
    return int(manifest["epoch"])


def latest_checkpoint(directory: str | os.PathLike, verbose: int = 1) -> Path | None:
    """The newest checkpoint that passes its checks, saying why any newer one was passed over."""
    root = Path(directory)
    if not root.is_dir():
        return None
    for folder in sorted(root.glob("epoch_[0-9][0-9][0-9][0-9]"), reverse=True):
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

    :return: The training env and the validation env as they were (to be given back to the model and
        the callback), and the caller's ``extra`` state.
    """
    checked(folder)
    torch_state = th.load(folder / "torch.pt", map_location=model.device, weights_only=False)
    model.policy.load_state_dict(torch_state.pop("policy"))
    for name, state_dict in torch_state.items():
        obj: Any = model
        for part in name.split("."):
            obj = getattr(obj, part)
        obj.load_state_dict(state_dict)
    with open(folder / "state.pkl", "rb") as file:
        state = pickle.load(file)
    for name, value in state["model"].items():
        setattr(model, name, value)
    with open(folder / "buffer.pkl", "rb") as file:
        assert model.replay_buffer is not None
        _restore_buffer(model.replay_buffer, pickle.load(file))
    with open(folder / "envs.pkl", "rb") as file:
        saved = pickle.load(io.BytesIO(file.read())).items()
        envs = {name: _relink(legacy.checkpoint_layers(layers)) for name, layers in saved}
    # The restored monitors write into this run's log files, as the envs this run made would have.
    restored, current = _log_writers(envs["train"]), _log_writers(model.get_env())
    for old, new in zip(restored, current, strict=False):
        old.results_writer = new.results_writer
    np.random.set_state(state["random"]["numpy"])
    random.setstate(state["random"]["python"])
    th.set_rng_state(state["random"]["torch"])
    train = envs["train"]
    assert train is not None, f"{folder} holds no training env"
    return train, envs["eval"], state["extra"]
