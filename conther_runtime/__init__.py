"""
A trained sb3_conther policy on a control loop, one tick at a time, with numpy and ONNX Runtime only.

This package imports neither torch, Stable-Baselines3 nor gymnasium: a robot's control computer needs this
one pure-Python folder (copy it) with ``pip install numpy onnxruntime``, not sb3_conther and its
dependencies. On the training machine ``pip install 'sb3-conther[deploy]'`` adds the exporter's packages,
and ``python -m sb3_conther.deploy export`` writes the two files this package reads: the deterministic
actor as ONNX, and beside it a JSON :class:`Layout` (the window's settings, the input
names and shapes, the action bounds, the observation normalisation if the model trained with one)::

    controller = ContextController.from_onnx("policy.onnx")
    controller.reset()
    while running:
        action = controller.act(read_observation())  # {"observation", "achieved_goal", "desired_goal"}
        send(action)

:class:`ContextWindow` builds the window exactly as ``sb3_conther.ContextWindowWrapper`` does (the first
step repeated at reset, the action taken before each step appended to its observation with
``past_actions``); :class:`ContextController` adds the policy and the action scaling SB3's ``predict``
applies. ``sb3_conther.deploy.controller`` gives the same controller on the torch policy.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ContextController", "ContextWindow", "Layout", "LayoutError", "Normalization", "OnnxActor", "layout_path"]

#: The JSON layout's format; a reader refuses another.
LAYOUT_FORMAT = 1
#: The key the window leaves at its current step (rewards read it): every other key is windowed.
CURRENT_ONLY = "achieved_goal"


class LayoutError(ValueError):
    """An ONNX file and its JSON layout that do not belong together, or a layout this reader cannot use."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """
    What the controller needs to know of a trained model: its window, its inputs and its action scaling.

    :param context_len: K: each windowed key holds the last K+1 steps, oldest first (0: one step, no window axis).
    :param past_actions: Each step's ``observation`` ends with the action taken before it (zeros at reset).
    :param windowed: Whether the model reads windows (inputs (K+1, dim)) or single steps (inputs (dim,)).
    :param keys: The policy's inputs, in the order of its observation space (also the ONNX inputs' names).
    :param raw_shapes: Per key, the shape of one raw observation (before the action is appended).
    :param input_shapes: Per key, the shape the policy reads, without the batch axis.
    :param input_dtypes: Per key, the numpy dtype of the policy's input (the env's observation dtype).
    :param action_low: The action space's lower bounds: the actor's [-1, 1] maps linearly onto [low, high].
    :param action_high: The action space's upper bounds.
    :param action_dtype: The action space's dtype, in which SB3's ``predict`` scales the actor's output.
    :param normalization: Per key, VecNormalize's running ``mean`` and ``var`` (nested lists of the input's
        shape), with ``clip`` and ``epsilon``; None without normalisation.
    :param source: Where the layout came from (the model's path), for messages.
    """

    context_len: int
    past_actions: bool
    windowed: bool
    keys: tuple[str, ...]
    raw_shapes: Mapping[str, tuple[int, ...]]
    input_shapes: Mapping[str, tuple[int, ...]]
    input_dtypes: Mapping[str, str]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    normalization: Mapping[str, Any] | None = None
    action_dtype: str = "float32"
    source: str = ""

    @property
    def action_dim(self) -> int:
        return len(self.action_low)

    def to_json(self) -> str:
        fields = dataclasses.asdict(self)
        fields["keys"] = list(self.keys)
        fields = {key: (dict(value) if isinstance(value, Mapping) else value) for key, value in fields.items()}
        return json.dumps({"format": LAYOUT_FORMAT, **fields}, indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, where: str = "the layout") -> Layout:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise LayoutError(f"{where} is not JSON ({error}); export the model again.") from None
        if not isinstance(data, dict) or data.get("format") != LAYOUT_FORMAT:
            raise LayoutError(
                f"{where} has layout format {data.get('format') if isinstance(data, dict) else None!r}; this reader "
                f"takes {LAYOUT_FORMAT}: export the model again with this version's `python -m sb3_conther.deploy export`."
            )
        names = {field.name for field in dataclasses.fields(cls)}
        missing = sorted(names - set(data) - {"normalization", "source", "action_dtype"})
        if missing:
            raise LayoutError(f"{where} lacks {missing}; export the model again.")
        data = {key: value for key, value in data.items() if key in names}
        for key in ("raw_shapes", "input_shapes"):
            data[key] = {name: tuple(int(n) for n in shape) for name, shape in data[key].items()}
        data["keys"] = tuple(data["keys"])
        data["action_low"], data["action_high"] = tuple(data["action_low"]), tuple(data["action_high"])
        return cls(**data)

    def check(self) -> None:
        """Raise a :class:`LayoutError` if the layout contradicts itself."""
        for mapping in ("raw_shapes", "input_shapes", "input_dtypes"):
            if set(getattr(self, mapping)) != set(self.keys):
                names = sorted(getattr(self, mapping))
                raise LayoutError(f"{self.source}: {mapping} names {names}, the inputs {list(self.keys)}")
        if len(self.action_low) != len(self.action_high):
            raise LayoutError(f"{self.source}: action_low and action_high differ in length")
        for key, stats in ((self.normalization or {}).get("keys") or {}).items():
            for name in ("mean", "var"):
                shape = np.shape(stats[name])
                if key not in self.input_shapes or shape != tuple(self.input_shapes[key]):
                    raise LayoutError(
                        f"{self.source}: the normalisation's {name} of {key!r} has shape {shape}, the input "
                        f"{tuple(self.input_shapes.get(key, ()))}"
                    )
        for key in self.keys:
            raw = self.raw_shapes[key]
            step = (raw[0] + (self.action_dim if self.past_actions and key == "observation" else 0),)
            expected = (self.context_len + 1, *step) if self.windowed and key != CURRENT_ONLY else step
            if tuple(self.input_shapes[key]) != expected:
                raise LayoutError(
                    f"{self.source}: input {key!r} has shape {self.input_shapes[key]}, but context_len={self.context_len} "
                    f"and past_actions={self.past_actions} over a raw {raw} give {expected}"
                )


def layout_path(onnx_path: str | Path) -> Path:
    """The JSON layout beside an ONNX file: ``policy.onnx`` -> ``policy.json``."""
    return Path(onnx_path).with_suffix(".json")


class ContextWindow:
    """
    The inputs of a windowed policy, built from one raw observation a tick, as ``ContextWindowWrapper`` builds them.

    :param layout: The model's :class:`Layout`.
    """

    def __init__(self, layout: Layout) -> None:
        layout.check()
        self.layout = layout
        self.windowed_keys = tuple(key for key in layout.keys if key != CURRENT_ONLY)
        self._dtypes = {key: np.dtype(layout.input_dtypes[key]) for key in layout.keys}
        self._windows: dict[str, np.ndarray] = {}

    def clear(self) -> None:
        """Forget the episode: the next observation goes to :meth:`reset`."""
        self._windows = {}

    def _checked(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if not isinstance(obs, Mapping):
            raise TypeError(
                f"an observation is a dict with keys {list(self.layout.keys)} (the unwrapped env's), got {type(obs).__name__}"
            )
        missing = [key for key in self.layout.keys if key not in obs]
        if missing:
            raise ValueError(f"the observation lacks {missing}: the model reads {list(self.layout.keys)} (got {sorted(obs)})")
        arrays = {}
        for key in self.layout.keys:
            array = np.asarray(obs[key])
            if array.shape != tuple(self.layout.raw_shapes[key]):
                raise ValueError(
                    f"observation {key!r} has shape {array.shape}; the model reads one step of shape "
                    f"{tuple(self.layout.raw_shapes[key])} (the raw env's, before any window)"
                )
            if not np.all(np.isfinite(array)):
                raise ValueError(f"observation {key!r} holds a NaN or an infinity: {array}")
            arrays[key] = array
        return arrays

    def _with_action(self, obs: dict[str, np.ndarray], action: np.ndarray | None) -> dict[str, np.ndarray]:
        if not self.layout.past_actions:
            return obs
        dtype = self._dtypes["observation"]
        taken = np.zeros(self.layout.action_dim, dtype) if action is None else np.asarray(action, dtype).reshape(-1)
        return {**obs, "observation": np.concatenate([obs["observation"], taken])}

    def _current(self, obs: dict[str, np.ndarray], copy: bool) -> dict[str, np.ndarray]:
        if not self.layout.windowed:
            return {key: np.asarray(obs[key], self._dtypes[key]) for key in self.layout.keys}
        return {
            key: (self._windows[key].copy() if copy else self._windows[key])
            if key in self.windowed_keys
            else np.asarray(obs[key], self._dtypes[key])
            for key in self.layout.keys
        }

    def reset(self, obs: Mapping[str, Any], copy: bool = True) -> dict[str, np.ndarray]:
        """
        The first step's inputs: every window filled with it (and no action taken yet).

        :param copy: Return copies of the windows (False: the windows themselves, valid until the next step).
        """
        step = self._with_action(self._checked(obs), None)
        self._windows = {
            key: np.repeat(np.asarray(step[key], self._dtypes[key])[None], self.layout.context_len + 1, axis=0)
            for key in self.windowed_keys
        }
        return self._current(step, copy)

    def step(self, obs: Mapping[str, Any], action: np.ndarray, copy: bool = True) -> dict[str, np.ndarray]:
        """The inputs after ``action`` (in the env's units) led to ``obs``: each window moves on by one step."""
        if not self._windows:
            raise RuntimeError("ContextWindow.step() before reset(): start each episode with reset(first observation)")
        step = self._with_action(self._checked(obs), action)
        for key, window in self._windows.items():
            window[:-1] = window[1:]
            window[-1] = step[key]
        return self._current(step, copy)


class Normalization:
    """
    VecNormalize's ``normalize_obs`` of the policy's inputs, with the statistics it had when the model was saved.

    The same operations in the same dtypes as Stable-Baselines3's ``VecNormalize._normalize_obs``: the result is
    the same to the bit.
    """

    def __init__(self, layout: Layout) -> None:
        norm = layout.normalization or {}
        self.clip = float(norm.get("clip", 0.0))
        self.epsilon = float(norm.get("epsilon", 0.0))
        self.stats = {
            key: (np.asarray(stats["mean"], np.float64), np.asarray(stats["var"], np.float64))
            for key, stats in (norm.get("keys") or {}).items()
        }

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not self.stats:
            return inputs
        out = dict(inputs)
        for key, (mean, var) in self.stats.items():
            out[key] = np.clip((inputs[key] - mean) / np.sqrt(var + self.epsilon), -self.clip, self.clip).astype(np.float32)
        return out


class OnnxActor:
    """
    The exported deterministic actor on an ONNX Runtime session: a batch of inputs -> actions in [-1, 1].

    :param path: The ``.onnx`` file; its :class:`Layout` is the JSON beside it (:func:`layout_path`).
    :param threads: ONNX Runtime's intra-op threads (1: one core, as on a control computer's real-time core).
    """

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        path = Path(path)
        json_path = layout_path(path)
        if not json_path.is_file():
            raise FileNotFoundError(f"{path} has no layout beside it ({json_path}); export the model again")
        self.layout = Layout.from_json(json_path.read_text(), where=str(json_path))
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self._check(path)
        self._output = self.session.get_outputs()[0].name

    def _check(self, path: Path) -> None:
        graph = {i.name: i for i in self.session.get_inputs()}
        layout = self.layout
        # The exporter leaves out an input the actor never reads (achieved_goal, for the context policies).
        if not graph or not set(graph) <= set(layout.keys):
            raise LayoutError(
                f"{path} takes inputs {sorted(graph)} but its layout {layout_path(path)} names {sorted(layout.keys)}: "
                "the two files come from different exports; export the model again"
            )
        self._inputs = tuple(key for key in layout.keys if key in graph)
        # What each input is fed as: the graph's declared type (a normalised input arrives as float32, as SB3 gives it).
        types = {"tensor(double)": np.float64, "tensor(float)": np.float32}
        self._dtypes = {key: types.get(graph[key].type) for key in self._inputs}
        for key in self._inputs:
            shape = tuple(graph[key].shape[1:])  # the batch axis first, named or 1
            if shape != tuple(layout.input_shapes[key]):
                raise LayoutError(
                    f"{path} reads {key!r} of shape {shape} but its layout {layout_path(path)} says "
                    f"{tuple(layout.input_shapes[key])}: the two files come from different exports; export the model again"
                )
        outputs = self.session.get_outputs()
        if len(outputs) != 1 or outputs[0].shape[-1] != layout.action_dim:
            raise LayoutError(
                f"{path} gives {[o.shape for o in outputs]} but its layout {layout_path(path)} has {layout.action_dim} "
                "action dimensions: the two files come from different exports; export the model again"
            )

    def __call__(self, inputs: Mapping[str, np.ndarray]) -> np.ndarray:
        feed = {key: np.asarray(inputs[key], self._dtypes[key]) for key in self._inputs}
        return self.session.run([self._output], feed)[0]


class ContextController:
    """
    One action a tick from one raw observation: the window, the policy and SB3's action scaling.

    :param layout: The model's :class:`Layout`.
    :param act: The policy on a batch of one window: inputs with a batch axis -> the action, in the
        env's units if ``scaled`` (SB3's ``predict``), else the actor's [-1, 1] (ONNX), which the
        controller scales onto the action bounds as SB3's ``predict`` does.
    :param scaled: Whether ``act`` returns the env's units already.
    """

    def __init__(self, layout: Layout, act: Callable[[dict[str, np.ndarray]], np.ndarray], scaled: bool = False) -> None:
        self.window = ContextWindow(layout)
        self.layout = layout
        self._act = act
        self._scaled = scaled
        self._low = np.asarray(layout.action_low, layout.action_dtype)
        self._high = np.asarray(layout.action_high, layout.action_dtype)
        self._last: np.ndarray | None = None

    @classmethod
    def from_onnx(cls, path: str | Path, threads: int = 1) -> ContextController:
        """The controller on the exported actor ``path`` (and its JSON layout), with ONNX Runtime alone."""
        actor = OnnxActor(path, threads)
        normalize = Normalization(actor.layout)
        return cls(actor.layout, lambda inputs: actor(normalize(inputs)))

    def reset(self) -> None:
        """Start an episode: the next observation fills the window."""
        self._last = None
        self.window.clear()

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The action for this tick's raw observation, in the env's units (what ``env.step`` takes)."""
        # The windows themselves, not copies: the policy reads them before the next tick moves them.
        inputs = self.window.reset(obs, copy=False) if self._last is None else self.window.step(obs, self._last, copy=False)
        batch = {key: value[None] for key, value in inputs.items()}
        raw = np.asarray(self._act(batch))
        if raw.shape[-1] != self.layout.action_dim:
            raise RuntimeError(f"the policy gave an action of shape {raw.shape}; the layout has {self.layout.action_dim}")
        if self._scaled:
            action = raw.reshape(-1, self.layout.action_dim)[0]
        else:  # SB3's unscale_action of the actor's float32 output, with the bounds in the action space's dtype
            scaled = raw.reshape(-1, self.layout.action_dim)[0].astype(np.float32)
            action = self._low + (0.5 * (scaled + 1.0) * (self._high - self._low))
        self._last = action
        return action.copy()

    __call__ = act


def percentiles(ticks_s: np.ndarray) -> dict[str, float]:
    """p50, p99 and max of per-tick latencies (seconds in), in milliseconds."""
    ms = 1e3 * np.asarray(ticks_s, dtype=float)
    if ms.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}
