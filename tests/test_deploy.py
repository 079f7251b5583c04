"""
sb3_conther.deploy and conther_runtime: the streaming controller against model.predict behind ContextWindowWrapper.

On torch the controller's actions are model.predict's bit for bit over whole validation episodes; on ONNX
Runtime, in a process that never imports torch, within 1e-5. The committed demo agent, exported, reaches
as many unseen goals as it does under model.predict. Mistakes are rejected with what to change.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3 import SAC, TD3

import conther_envs  # noqa: F401  (registers the UR3 tasks)
from conther_runtime import ContextController, Layout, LayoutError, layout_path
from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper, deploy

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(d_model=16, n_heads=2, n_layers=1, ff_dim=32, net_arch=[32, 32])
#: Each case: (algorithm, policy, task, its settings, K (None: no wrapper), past_actions, episodes).
CASES: dict[str, tuple[Any, str, str, dict[str, Any], int | None, bool, int]] = {
    "conther_v1_k6": (CONTHER, "ContextTransformerPolicy", "UR3Reach-v0", {}, 6, False, 2),
    "window_of_one": (CONTHER, "ContextTransformerPolicy", "UR3Reach-v0", {}, 0, False, 2),
    "past_actions_delay2": (CONTHER, "ContextTransformerPolicy", "UR3Reach-v0", {"action_delay": 2}, 6, True, 2),
    "circle_obstacles": (CONTHER, "ContextTransformerPolicy", "UR3Circle-v0", {}, 6, False, 1),
    "sac_context": (SAC, "ContextTransformerPolicy", "UR3Reach-v0", {}, 6, False, 2),
    "mlp_stacked": (TD3, "ContextMlpPolicy", "UR3Reach-v0", {}, 2, False, 1),
    "sb3_multi_input": (TD3, "MultiInputPolicy", "UR3Reach-v0", {}, None, False, 1),
}
SEEDS = 500  # validation episodes on env seeds 500, 501, ...


class RawObservations(gym.Wrapper):
    """Keeps every observation the task itself returns (what a control loop reads), below the window."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seen: list[dict[str, np.ndarray]] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        self.seen.append({key: np.array(value) for key, value in obs.items()})
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict]:
        obs, *rest = self.env.step(action)
        self.seen.append({key: np.array(value) for key, value in obs.items()})
        return (obs, *rest)  # type: ignore[return-value]


def wrapped(task: str, settings: dict[str, Any], k: int | None, past_actions: bool) -> tuple[gym.Env, RawObservations]:
    raw = RawObservations(gym.make(task, **settings))
    return (raw if k is None else ContextWindowWrapper(raw, context_len=k, past_actions=past_actions)), raw


def build(name: str, folder: Path) -> Path:
    """The case's model (untrained: its random actor acts as varied as a trained one), saved."""
    algo, policy, task, settings, k, past_actions, _ = CASES[name]
    env, _ = wrapped(task, settings, k, past_actions)
    kwargs: dict[str, Any] = dict(buffer_size=200, learning_starts=10_000, seed=3, device="cpu")
    if policy == "ContextTransformerPolicy":
        kwargs.update(replay_buffer_class=ContextHerReplayBuffer, policy_kwargs=dict(SMALL, concat_last_step=True))
    elif policy == "ContextMlpPolicy":
        kwargs.update(replay_buffer_class=ContextHerReplayBuffer, policy_kwargs=dict(net_arch=[32, 32]))
    else:
        kwargs.update(policy_kwargs=dict(net_arch=[32, 32]))
    model = algo(policy, env, **kwargs)
    path = folder / f"{name}.zip"
    model.save(path)
    return path


def predict_episodes(name: str, path: Path) -> tuple[list[dict[str, np.ndarray]], np.ndarray, list[int]]:
    """model.predict through the wrapper: the raw observations, the actions, and each episode's length."""
    _, _, task, settings, k, past_actions, episodes = CASES[name]
    env, raw = wrapped(task, settings, k, past_actions)
    model = deploy.load(path)[0]
    actions, lengths = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=SEEDS + episode)
        done, steps = False, 0
        while not done:
            action = model.predict(obs, deterministic=True)[0]
            actions.append(action)
            obs, _, terminated, truncated, _ = env.step(action)
            done, steps = terminated or truncated, steps + 1
        lengths.append(steps)
        raw.seen.pop()  # the last observation of the episode is acted on by nobody
    return raw.seen, np.array(actions), lengths


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("models")
    return {name: build(name, folder) for name in CASES}


@pytest.mark.parametrize("name", list(CASES))
def test_the_controller_on_torch_gives_predicts_actions_bit_for_bit(models: dict[str, Path], name: str) -> None:
    _, _, task, settings, _, _, episodes = CASES[name]
    _, expected, lengths = predict_episodes(name, models[name])
    control = deploy.controller(models[name])
    env = gym.make(task, **settings)  # no wrapper: the controller builds the window
    got = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=SEEDS + episode)
        control.reset()
        for _ in range(lengths[episode]):
            action = control.act(obs)
            got.append(action)
            obs, *_ = env.step(action)
    got = np.array(got)
    assert got.shape == expected.shape and got.dtype == expected.dtype
    np.testing.assert_array_equal(got, expected)
    assert np.ptp(expected) > 0.1  # the actions vary: a constant policy would prove little


@pytest.mark.parametrize("k, past_actions", [(6, True), (6, False), (0, False)])
def test_the_streaming_window_is_the_wrappers_step_for_step(k: int, past_actions: bool) -> None:
    """ContextWindow from the raw observations and the actions taken equals ContextWindowWrapper's windows exactly."""
    from conther_runtime import ContextWindow

    env, raw = wrapped("UR3Reach-v0", {"action_delay": 2}, k, past_actions)
    obs, _ = env.reset(seed=7)
    model = CONTHER("ContextTransformerPolicy", env, replay_buffer_class=ContextHerReplayBuffer, buffer_size=10)
    window = ContextWindow(deploy.layout_of(model))
    got = window.reset(raw.seen[-1])
    rng = np.random.default_rng(0)
    for step in range(12):
        assert got.keys() == obs.keys()
        for key in obs:
            assert got[key].dtype == obs[key].dtype and np.array_equal(got[key], obs[key]), (step, key)
        action = rng.uniform(-1, 1, 6).astype(np.float32)
        obs, *_ = env.step(action)
        got = window.step(raw.seen[-1], action)
    for key in obs:
        assert np.array_equal(got[key], obs[key]), key
    if past_actions:  # the last action taken sits at the end of the last step's observation
        assert np.array_equal(got["observation"][-1, -6:], action.astype(np.float64))


def test_the_settings_come_from_the_saved_model(models: dict[str, Path]) -> None:
    # A zip alone (no RL Zoo config beside it): the window's settings are in its saved observation space.
    layout = deploy.layout_of(deploy.load(models["past_actions_delay2"])[0])
    assert (layout.context_len, layout.past_actions, layout.windowed) == (6, True, True)
    assert layout.raw_shapes["observation"] == (63,) and layout.input_shapes["observation"] == (7, 69)
    one = deploy.layout_of(deploy.load(models["sb3_multi_input"])[0])
    assert (one.context_len, one.past_actions, one.windowed) == (0, False, False)
    assert one.input_shapes == {"achieved_goal": (3,), "desired_goal": (3,), "observation": (63,)}
    assert deploy.layout_of(deploy.load(models["window_of_one"])[0]).input_shapes["desired_goal"] == (1, 3)


def test_a_model_saved_before_the_window_settings_were_recorded_needs_past_actions_said() -> None:
    """A 0.4.0 development zip (K=3, no settings in its space, no RL Zoo config beside it): refused until told."""
    legacy = ROOT / "tests" / "data" / "legacy" / "conther_0.4.0_reach_k3.zip"
    model = deploy.load(legacy)[0]
    with pytest.raises(ValueError, match=r"saved before sb3_conther recorded its window's settings .* --no-past-actions"):
        deploy.layout_of(model)
    layout = deploy.layout_of(model, past_actions=False)
    assert (layout.context_len, layout.past_actions) == (3, False)


def test_a_normalised_tqc_run_folder_gives_predicts_actions_on_torch_and_onnx(tmp_path: Path) -> None:
    """
    TQC's context policy trained under VecNormalize, saved as RL Zoo saves a run (<run>/<env>.zip beside
    <run>/<env>/config.yml and vecnormalize.pkl): the controller normalises as VecNormalize does.
    """
    from sb3_contrib import TQC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(
        DummyVecEnv([lambda: ContextWindowWrapper(gym.make("UR3Reach-v0"), context_len=2)]), norm_reward=False, clip_obs=5.0
    )
    model = TQC(
        "ContextTransformerPolicy", venv, replay_buffer_class=ContextHerReplayBuffer, buffer_size=300, learning_starts=200,
        policy_kwargs=dict(SMALL, n_quantiles=5), seed=1, device="cpu",
    )  # fmt: skip
    model.learn(240)  # the statistics move and a few gradient steps change the actor
    run = tmp_path / "run"
    (run / "UR3Reach-v0").mkdir(parents=True)
    model.save(run / "UR3Reach-v0.zip")
    model.save(run / "best_model.zip")  # RL Zoo's other zips: the folder still gives its final model
    venv.save(str(run / "UR3Reach-v0" / "vecnormalize.pkl"))
    config = {"env_wrapper": [{"sb3_conther.ContextWindowWrapper": {"context_len": 2}}], "normalize": True}
    (run / "UR3Reach-v0" / "config.yml").write_text(yaml.safe_dump(config))
    # predict as RL Zoo's enjoy does: the wrapper's window, normalised with the saved statistics.
    env, raw = wrapped("UR3Reach-v0", {}, 2, False)
    obs, _ = env.reset(seed=SEEDS)
    expected = []
    for _ in range(50):
        expected.append(model.predict(venv.normalize_obs(obs), deterministic=True)[0])
        obs, *_ = env.step(expected[-1])
    seen = raw.seen[:-1]
    on_torch, on_onnx = deploy.controller(run), None
    onnx_path, json_path = deploy.export(run / "best_model.zip", tmp_path / "tqc.onnx", dynamo=False)
    assert json.loads(json_path.read_text())["normalization"]["clip"] == 5.0
    on_onnx = ContextController.from_onnx(onnx_path)
    in_memory = deploy.controller(model)  # its own VecNormalize
    for control in (on_torch, on_onnx, in_memory):
        control.reset()
    got = {
        name: np.array([c.act(o) for o in seen]) for name, c in (("torch", on_torch), ("onnx", on_onnx), ("memory", in_memory))
    }
    np.testing.assert_array_equal(got["torch"], np.array(expected))
    np.testing.assert_array_equal(got["memory"], np.array(expected))
    np.testing.assert_allclose(got["onnx"], np.array(expected), atol=1e-5, rtol=0)
    # Statistics lost: refused, not run unnormalised.
    (run / "UR3Reach-v0" / "vecnormalize.pkl").unlink()
    with pytest.raises(ValueError, match=r"trained with normalize .*vecnormalize.pkl is missing"):
        deploy.controller(run)


ONNX_CHECK = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from conther_runtime import ContextController
    cases = json.loads(sys.argv[1])
    worst = {}
    for name, case in cases.items():
        data = np.load(case["episodes"], allow_pickle=False)
        control = ContextController.from_onnx(case["onnx"])
        got, index, step = [], 0, 0
        for length in data["lengths"]:
            control.reset()
            for _ in range(int(length)):
                obs = {key: data[key][step] for key in ("observation", "achieved_goal", "desired_goal")}
                got.append(control.act(obs))
                step += 1
        got = np.array(got)
        assert got.shape == data["actions"].shape, (name, got.shape)
        worst[name] = float(np.max(np.abs(got - data["actions"])))
    assert "torch" not in sys.modules and "stable_baselines3" not in sys.modules, "the ONNX path imported torch"
    print(json.dumps(worst))
    """
)


@pytest.fixture(scope="module")
def exported(models: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """
    Every case exported with TorchScript's exporter (twenty times faster to export), and CONTHER-v1 with
    torch.export's too, the default (the demo agent's test and the command line's use it as well).
    """
    folder = tmp_path_factory.mktemp("onnx")
    files = {name: deploy.export(path, folder / f"{name}.onnx", dynamo=False)[0] for name, path in models.items()}
    files["conther_v1_k6 (dynamo)"] = deploy.export(models["conther_v1_k6"], folder / "k6_dynamo.onnx")[0]
    return files


def test_onnx_runtime_without_torch_gives_predicts_actions_within_1e_5(
    models: dict[str, Path], exported: dict[str, Path], tmp_path: Path
) -> None:
    cases = {}
    for name, onnx_path in exported.items():
        model = name.removesuffix(" (dynamo)")
        seen, actions, lengths = predict_episodes(model, models[model])
        episodes = tmp_path / f"{model}.npz"
        stacked = {key: np.stack([obs[key] for obs in seen]) for key in seen[0]}
        np.savez(episodes, actions=actions, lengths=np.array(lengths), **stacked)
        assert json.loads(layout_path(onnx_path).read_text())["keys"] == sorted(seen[0])
        cases[name] = {"episodes": str(episodes), "onnx": str(onnx_path)}
    done = subprocess.run(
        [sys.executable, "-c", ONNX_CHECK, json.dumps(cases)], capture_output=True, text=True, timeout=600, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr[-3000:]
    worst = json.loads(done.stdout.strip().splitlines()[-1])
    assert set(worst) == set(exported)
    assert all(value <= 1e-5 for value in worst.values()), worst


DEMO_GOALS = textwrap.dedent(
    """
    import sys
    import gymnasium as gym
    import conther_envs
    from conther_runtime import ContextController
    control = ContextController.from_onnx(sys.argv[1])
    env = gym.make("UR3Reach-v0")
    reached = 0
    for seed in range(int(sys.argv[2]), int(sys.argv[3])):
        obs, _ = env.reset(seed=seed)
        control.reset()
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(control.act(obs))
            done = terminated or truncated
        reached += bool(info["is_success"])
    assert "torch" not in sys.modules
    print(reached)
    """
)


def test_the_exported_demo_agent_reaches_as_many_unseen_goals(tmp_path: Path) -> None:
    sys.path.insert(0, str(ROOT / "demo"))
    try:
        from goals import UNSEEN, reached
    finally:
        sys.path.remove(str(ROOT / "demo"))
    by_predict = sum(reached())
    onnx_path, _ = deploy.export(ROOT / "demo" / "conther" / "UR3Reach-v0_1", tmp_path / "demo.onnx")
    seeds = [str(UNSEEN.start), str(UNSEEN.stop)]
    done = subprocess.run(
        [sys.executable, "-c", DEMO_GOALS, str(onnx_path), *seeds], capture_output=True, text=True, timeout=600, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert int(done.stdout.strip().splitlines()[-1]) == by_predict >= 15


# ---------------------------------------------------------------------------------------------------- mistakes


def test_a_bad_observation_says_what_the_model_reads(models: dict[str, Path]) -> None:
    control = deploy.controller(models["conther_v1_k6"])
    obs, _ = gym.make("UR3Reach-v0").reset(seed=0)
    with pytest.raises(ValueError, match=r"the observation lacks \['desired_goal'\]: the model reads"):
        control.act({key: value for key, value in obs.items() if key != "desired_goal"})
    with pytest.raises(
        ValueError, match=r"observation 'observation' has shape \(7, 63\); the model reads one step of shape \(63,\)"
    ):
        control.act({**obs, "observation": np.repeat(obs["observation"][None], 7, axis=0)})
    with pytest.raises(ValueError, match="holds a NaN"):
        control.act({**obs, "desired_goal": np.full(3, np.nan)})
    # Nothing was lost: the first good observation starts the episode, and a bad one later leaves the window as it was.
    assert control.act(obs).shape == (6,)
    before = {key: window.copy() for key, window in control.window._windows.items()}
    with pytest.raises(ValueError, match="the observation lacks"):
        control.act({"observation": obs["observation"]})
    assert all(np.array_equal(control.window._windows[key], before[key]) for key in before)


def test_a_model_without_goal_observations_is_refused(tmp_path: Path) -> None:
    model = TD3("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10, device="cpu")
    model.save(tmp_path / "pendulum.zip")
    with pytest.raises(ValueError, match=r"deploy takes goal-env Dict observations"):
        deploy.export(tmp_path / "pendulum.zip", tmp_path / "pendulum.onnx", dynamo=False)
    assert not (tmp_path / "pendulum.onnx").exists()


def test_an_onnx_file_with_another_models_layout_is_refused(exported: dict[str, Path], tmp_path: Path) -> None:
    k6, k0 = tmp_path / "k6.onnx", tmp_path / "k0.onnx"
    for source, copy in ((exported["conther_v1_k6"], k6), (exported["window_of_one"], k0)):
        shutil.copy(source, copy)
        shutil.copy(layout_path(source), layout_path(copy))
    layout_path(k6).write_text(layout_path(k0).read_text())
    with pytest.raises(LayoutError, match=r"reads 'desired_goal' of shape \(7, 3\) but its layout .* says \(1, 3\)"):
        ContextController.from_onnx(k6)
    layout_path(k0).write_text("{}")
    with pytest.raises(LayoutError, match="has layout format None; this reader takes 1"):
        ContextController.from_onnx(k0)
    data = json.loads(layout_path(k6).read_text())
    data["input_shapes"]["observation"] = [1, 60]
    with pytest.raises(LayoutError, match=r"input 'observation' has shape \(1, 60\), but context_len=0 .* give \(1, 63\)"):
        Layout.from_json(json.dumps(data)).check()


def test_the_command_line_exports_and_rehearses(models: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "policy.onnx"
    done = subprocess.run(
        [sys.executable, "-m", "sb3_conther.deploy", "export", str(models["conther_v1_k6"]), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "checked with onnx.checker" in done.stdout and "K=6, past_actions=False" in done.stdout
    report = tmp_path / "run.json"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "sb3_conther.deploy",
            "run",
            "--model",
            str(out),
            "--env",
            "UR3Reach-v0",
            "--rate",
            "125",
            "--episodes",
            "1",
            "--json",
            str(report),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "deadline misses" in done.stdout and "final-step success" in done.stdout
    figures = json.loads(report.read_text())
    # 50 policy steps of 40 ms, each 5 ticks of a 125 Hz loop, in real time (2 s).
    assert (figures["policy_steps"], figures["ticks_per_step"], figures["ticks"], figures["budget_ms"]) == (50, 5, 250, 8.0)
    assert 0 < figures["controller_ms"]["p50"] <= figures["controller_ms"]["p99"] <= figures["controller_ms"]["max"]
    bad = subprocess.run(
        [sys.executable, "-m", "sb3_conther.deploy", "export", str(tmp_path / "missing.zip"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "no model at" in bad.stderr and "Traceback" not in bad.stderr
