"""Runs that resume: killed with SIGKILL after an epoch, started again, they end with the epochs of an uninterrupted run."""

from __future__ import annotations

import csv
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}
#: A tiny budget of the real protocol: 4 epochs of 2 training episodes (50 steps each, 40 gradient
#: steps after each), 1 validation episode per epoch.
COMPARE = [
    sys.executable, "-m", "sb3_conther.compare", "--env", "UR3Reach-v0", "--variants", "conther_v1", "--seeds", "3",
    "--epochs", "4", "--episodes-per-epoch", "2", "--eval-episodes", "1", "--buffer-size", "2000", "--jobs", "1",
]  # fmt: skip


def run(out: Path) -> subprocess.CompletedProcess:
    result = subprocess.run([*COMPARE, "--out", str(out)], capture_output=True, text=True, env=ENV, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result


def run_until_checkpoint(out: Path, epoch: int) -> None:
    """Start the comparison and SIGKILL it (and its zoo child) as soon as the checkpoint of ``epoch`` exists."""
    process = subprocess.Popen(
        [*COMPARE, "--out", str(out)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    checkpoint = out / "UR3Reach-v0" / "conther_v1" / "seed_3" / "checkpoints" / f"epoch_{epoch:04d}"
    deadline = time.monotonic() + 600
    while not checkpoint.is_dir():
        assert process.poll() is None, "the run ended before it was killed"
        assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()


def epochs_csv(out: Path) -> list[dict[str, str]]:
    paths = sorted((out / "UR3Reach-v0" / "conther_v1" / "seed_3").glob("conther/UR3Reach-v0_*/epochs.csv"))
    with open(paths[-1], newline="") as file:
        return list(csv.DictReader(file))


def assert_same_epochs(resumed: list[dict[str, str]], reference: list[dict[str, str]]) -> None:
    assert [row["epoch"] for row in resumed] == [row["epoch"] for row in reference] == ["1", "2", "3", "4"]
    for mine, theirs in zip(resumed, reference, strict=True):
        for key in theirs:
            a, b = float(mine[key]), float(theirs[key])
            assert (np.isnan(a) and np.isnan(b)) or a == pytest.approx(b, rel=1e-6, abs=1e-9), (key, mine, theirs)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    out = tmp_path_factory.mktemp("uninterrupted")
    run(out)
    assert not (out / "UR3Reach-v0" / "conther_v1" / "seed_3" / "checkpoints").exists()  # removed when the run ends normally
    return epochs_csv(out)


def test_killed_after_epoch_2_resumes_to_the_same_epochs(tmp_path: Path, reference: list[dict[str, str]]) -> None:
    run_until_checkpoint(tmp_path, 2)
    checkpoints = tmp_path / "UR3Reach-v0" / "conther_v1" / "seed_3" / "checkpoints"
    (checkpoints / "epoch_0003.tmp").mkdir(exist_ok=True)  # as a kill while saving leaves it: never loaded
    result = run(tmp_path)
    log = (tmp_path / "UR3Reach-v0" / "conther_v1" / "seed_3" / "train.log").read_text()
    assert "resuming from the end of epoch 2" in log or "resuming from the end of epoch 3" in log, log[-2000:]
    assert "done before" not in result.stdout
    assert_same_epochs(epochs_csv(tmp_path), reference)


def test_corrupt_checkpoint_falls_back_to_the_epoch_before(tmp_path: Path, reference: list[dict[str, str]]) -> None:
    run_until_checkpoint(tmp_path, 2)
    checkpoints = tmp_path / "UR3Reach-v0" / "conther_v1" / "seed_3" / "checkpoints"
    newest = sorted(checkpoints.glob("epoch_[0-9][0-9][0-9][0-9]"))[-1]
    buffer = newest / "buffer.pkl"
    buffer.write_bytes(buffer.read_bytes()[: buffer.stat().st_size // 2])  # half-written
    run(tmp_path)
    log = (tmp_path / "UR3Reach-v0" / "conther_v1" / "seed_3" / "train.log").read_text()
    assert f"{newest.name}/buffer.pkl does not match its checksum" in log, log[-2000:]
    epoch_before = int(newest.name.split("_")[1]) - 1
    assert f"resuming from the end of epoch {epoch_before}" in log
    assert_same_epochs(epochs_csv(tmp_path), reference)


#: Imported by every Python process started with its folder on PYTHONPATH: rl_zoo3's save of the trained model
#: kills its process, as a kill between a run's last epoch and its model's save would.
KILLED_AT_SAVE = """
import os, signal
import rl_zoo3.exp_manager
rl_zoo3.exp_manager.ExperimentManager.save_trained_model = lambda self, model: os.kill(os.getpid(), signal.SIGKILL)
"""


def test_killed_after_its_last_epoch_before_its_model_is_saved_it_resumes_from_that_epoch(
    tmp_path: Path, reference: list[dict[str, str]]
) -> None:
    (tmp_path / "inject").mkdir()
    (tmp_path / "inject" / "sitecustomize.py").write_text(KILLED_AT_SAVE)
    inject = {**ENV, "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path / "inject"), ENV.get("PYTHONPATH")]))}
    out = tmp_path / "out"
    killed = subprocess.run([*COMPARE, "--out", str(out)], capture_output=True, text=True, env=inject, timeout=600)
    assert killed.returncode != 0 and "failed (exit -9)" in killed.stdout + killed.stderr, killed.stderr[-2000:]
    folder = out / "UR3Reach-v0" / "conther_v1" / "seed_3"
    assert not list(folder.rglob("*.zip"))
    assert [path.name for path in sorted((folder / "checkpoints").iterdir())][-1] == "epoch_0004"  # kept for it
    # Started again with a smaller budget than its checkpoint reached, a copy of it says so and trains nothing.
    smaller = [*COMPARE, "--out", str(tmp_path / "smaller")]
    smaller[smaller.index("--epochs") + 1] = "3"
    shutil.copytree(out, tmp_path / "smaller")
    subprocess.run(smaller, capture_output=True, text=True, env=ENV, timeout=600)
    log = (tmp_path / "smaller" / "UR3Reach-v0" / "conther_v1" / "seed_3" / "train.log").read_text()
    assert "this run resumed at step 400, past its budget of 300 steps: it trains nothing" in log, log[-2000:]
    result = run(out)
    log = (folder / "train.log").read_text()
    assert "resuming from the end of epoch 4" in log, log[-2000:]
    assert "env steps left" not in log  # nothing left to train: no warning that no epoch will be written
    assert "done before" not in result.stdout
    assert_same_epochs(epochs_csv(out), reference)
    assert [path.name for path in folder.glob("conther/UR3Reach-v0_*/UR3Reach-v0.zip")] == ["UR3Reach-v0.zip"]
    assert not (folder / "checkpoints").exists()  # gone once the model is saved


def test_stops_when_solved(tmp_path: Path) -> None:
    """Final-step success 1.0 for N epochs in a row ends training early; the comparison counts the run as finished."""
    import gymnasium as gym

    import conther_envs  # noqa: F401
    from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper, EpochEvalCallback
    from sb3_conther.experiments.runs import finished

    # A 5 m threshold: every step of every episode succeeds, so epochs 1-3 are all "solved".
    env = ContextWindowWrapper(gym.make("UR3Reach-v0", distance_threshold=5.0), context_len=2)
    model = CONTHER(
        "ContextTransformerPolicy",
        env,
        replay_buffer_class=ContextHerReplayBuffer,
        policy_kwargs=dict(d_model=16, ff_dim=16, net_arch=[16]),
        buffer_size=2000,
        learning_starts=50,
        train_freq=(1, "episode"),
        gradient_steps=2,
        seed=0,
    )
    callback = EpochEvalCallback(episodes_per_epoch=1, n_eval_episodes=1, log_path=str(tmp_path), stop_when_solved=3)
    model.learn(10 * 50, callback=callback)
    assert callback.solved and [row["epoch"] for row in callback.history] == [1, 2, 3]
    assert model.num_timesteps < 4 * 50  # stopped in the fourth episode, not at the budget of ten
    with open(tmp_path / "epochs.csv") as file:
        assert len(file.readlines()) == 1 + 3
    # compare's view: a run folder with these epochs and a model is finished under the same rule only.
    run = tmp_path / "run" / "conther" / "UR3Reach-v0_1"
    run.mkdir(parents=True)
    (run / "epochs.csv").write_text((tmp_path / "epochs.csv").read_text())
    model.save(run / "UR3Reach-v0.zip")
    assert finished(tmp_path / "run", epochs=25, stop_when_solved=3)
    assert not finished(tmp_path / "run", epochs=25, stop_when_solved=None)
    assert not finished(tmp_path / "run", epochs=25, stop_when_solved=4)


def test_a_solved_bar_below_one_counts_epochs_at_or_above_it(tmp_path: Path) -> None:
    """FetchPush's rule, 0.9 for 5 epochs: an epoch at exactly 0.9 counts, one at 0.85 breaks the streak."""
    from sb3_conther import EpochEvalCallback
    from sb3_conther.experiments.runs import complete
    from sb3_conther.experiments.study import Study

    final = [0.2, 0.9, 0.95, 1.0, 0.9, 0.85, 0.9, 0.9, 0.95, 1.0, 0.9]
    values = {"epoch": np.arange(1, 12), "final_success_rate": np.array(final)}
    assert complete(values, epochs=400, stop_when_solved=5, solved_success=0.9)
    assert not complete({k: v[:10] for k, v in values.items()}, epochs=400, stop_when_solved=5, solved_success=0.9)
    assert not complete(values, epochs=400, stop_when_solved=5)  # the bar of 1.0
    assert not complete(values, epochs=400, stop_when_solved=None, solved_success=0.9)
    assert complete(values, epochs=11)
    # A study file names the bar; a study without one keeps 1.0.
    spec = {"study": "s", "results": "r", "stop_when_solved": 5, "solved_success": 0.9, "groups": [{"task": "UR3Reach-v0"}]}
    (tmp_path / "s.yml").write_text(yaml.safe_dump(spec))
    study = Study.load(tmp_path / "s.yml")
    assert (study.stop_when_solved, study.solved_success) == (5, 0.9) and study.complete(values, 400)
    assert any("solved_success=0.9" in part for part in study.run(study.cells()[0]).zoo_command(tmp_path))
    del spec["solved_success"]
    (tmp_path / "s.yml").write_text(yaml.safe_dump(spec))
    assert Study.load(tmp_path / "s.yml").solved_success == 1.0
    with pytest.raises(ValueError, match=r"solved_success is a final-step success rate in \(0, 1\], got 90"):
        EpochEvalCallback(stop_when_solved=5, solved_success=90)


def test_a_gymnasium_mujoco_env_comes_back_from_a_checkpoint_with_its_state(tmp_path: Path) -> None:
    """
    Gymnasium's MuJoCo envs (and Gymnasium-Robotics' FetchReach) pickle through EzPickle, which rebuilds a new,
    never-reset env; the checkpoint keeps the env's physics, episode and random generator instead.
    """
    import gymnasium as gym
    from stable_baselines3 import TD3
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_conther.protocol.checkpoint import load_checkpoint, save_checkpoint

    env = DummyVecEnv([lambda: Monitor(gym.make("Reacher-v5"))])
    model = TD3("MlpPolicy", env, learning_starts=20, buffer_size=500, policy_kwargs=dict(net_arch=[16]), seed=1)
    model.learn(70)  # 20 steps into the second episode (50 steps each)
    folder = save_checkpoint(tmp_path, 1, model, None, {})
    original = model.get_env()
    restored, _, _ = load_checkpoint(folder, model)
    assert restored is not original
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 1, 2)).astype(np.float32)
    for action in actions:  # across the episode's end: the auto-reset draws from the restored generator too
        obs, reward, done, _ = original.step(action)
        obs_restored, reward_restored, done_restored, _ = restored.step(action)
        np.testing.assert_array_equal(obs_restored, obs)
        assert (reward_restored, done_restored) == (reward, done)


_RENDERED_SCRIPT = """
import sys
import tempfile
import gymnasium as gym
import numpy as np
from stable_baselines3 import TD3
from stable_baselines3.common.vec_env import DummyVecEnv
import conther_envs
from sb3_conther.protocol.checkpoint import load_checkpoint, save_checkpoint

for name in ("Reacher-v5", "UR3Reach-v0"):
    env = DummyVecEnv([lambda: gym.make(name, render_mode="rgb_array", width=96, height=64)])
    policy = "MultiInputPolicy" if name.startswith("UR3") else "MlpPolicy"
    model = TD3(policy, env, learning_starts=20, buffer_size=200, policy_kwargs=dict(net_arch=[8]), seed=0)
    model.learn(30)
    assert env.envs[0].render().std() > 10  # a live OpenGL context in the env, as a video callback leaves it
    with tempfile.TemporaryDirectory() as folder:
        restored, _, _ = load_checkpoint(save_checkpoint(folder, 1, model, None, {}), model)
    action = np.zeros((1, *env.action_space.shape), dtype=np.float32)
    first = lambda obs: obs["observation"] if isinstance(obs, dict) else obs
    np.testing.assert_array_equal(first(restored.step(action)[0]), first(env.step(action)[0]))
    frame = restored.envs[0].render()  # a new context, made at the first render after loading
    assert frame.shape == (64, 96, 3) and frame.std() > 10, name
    print(name, "rendered after loading")
"""


def test_an_env_that_has_rendered_is_checkpointed_without_its_opengl_context() -> None:
    result = subprocess.run(
        [sys.executable, "-c", _RENDERED_SCRIPT], env={**ENV, "MUJOCO_GL": "egl"}, capture_output=True, text=True, timeout=300
    )
    if result.returncode != 0 and "OpenGL" in result.stderr and "ctypes" not in result.stderr:
        pytest.skip(f"No OpenGL backend for offscreen rendering: {result.stderr[-300:]}")
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("rendered after loading") == 2


def test_ctrl_c_says_where_the_run_stopped_and_the_same_command_continues_it(tmp_path: Path) -> None:
    """``make train``'s command, Ctrl-C'd after its first epoch: exit 130, no traceback, the epoch and the command."""
    out = tmp_path / "main"
    # conther_v1.yml with small networks and 4 gradient steps an episode: 8 epochs take seconds, not minutes.
    with open(ROOT / "hyperparams" / "conther_v1.yml") as file:
        settings = yaml.load(file, Loader=yaml.UnsafeLoader)  # its anchors
    small = "dict(concat_last_step=True, d_model=16, n_heads=2, ff_dim=32, net_arch=[32, 32])"
    settings = {"UR3Reach-v0": {**settings["UR3Reach-v0"], "policy_kwargs": small, "gradient_steps": 4}}
    (tmp_path / "hyperparams").mkdir()
    (tmp_path / "hyperparams" / "conther_v1.yml").write_text(yaml.safe_dump(settings))
    command = [*COMPARE[:-2], "--threads", "1", "--progress", "--stop-when-solved", "3", "--out", str(out)]
    command += ["--hyperparams", str(tmp_path / "hyperparams")]
    command[command.index("--epochs") + 1] = "8"  # room: a fast machine must not finish before the interrupt
    pipes = dict(stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    process = subprocess.Popen(command, env=ENV, start_new_session=True, **pipes)  # type: ignore[call-overload]
    checkpoint = out / "UR3Reach-v0" / "conther_v1" / "seed_3" / "checkpoints" / "epoch_0001"
    deadline = time.monotonic() + 600
    while not checkpoint.is_dir():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
    stdout, stderr = process.communicate(timeout=120)
    said = stdout + stderr
    assert process.returncode == 130, said[-3000:]
    assert "Traceback" not in said and "KeyboardInterrupt" not in said, said[-3000:]
    assert ": trained" not in said  # the untruth it used to tell
    # What a newcomer reads: one line for the run, one for the hyperparameters, epoch lines within 80 columns.
    assert "1 run of 8 epochs (800 steps) on UR3Reach-v0" in stdout and "Default hyperparameters" not in said
    assert re.search(r"^\d+ hyperparameters for UR3Reach-v0 \(all in the run's config.yml\)$", stdout, flags=re.MULTILINE)
    epoch_lines = [line for line in stdout.splitlines() if line.startswith("epoch ")]
    assert epoch_lines and all(len(line) <= 80 for line in epoch_lines), epoch_lines
    (reached,) = re.findall(r"interrupted: conther_v1 seed 3 at epoch (\d) of 8", stdout)
    assert 1 <= int(reached) < 8
    assert f"continues from there: python -m sb3_conther.compare {' '.join(command[3:])}" in stdout
    # The same command continues from the epoch it reached.
    again = subprocess.run(command, env=ENV, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    resumed = re.findall(r"resuming from the end of epoch (\d+) \((\d+) steps\)", again.stdout + again.stderr)
    assert resumed and int(resumed[0][0]) >= int(reached) and int(resumed[0][1]) == 100 * int(resumed[0][0])
    assert len(epochs_csv(out)) == 8 or "solved" in again.stdout


def test_a_resumed_runs_progress_bar_starts_at_the_steps_it_has_done() -> None:
    import gymnasium as gym

    import conther_envs  # noqa: F401
    from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper
    from sb3_conther.protocol.callbacks import ResumedProgressBar

    env = ContextWindowWrapper(gym.make("UR3Reach-v0"), 1)
    model = CONTHER("ContextTransformerPolicy", env, replay_buffer_class=ContextHerReplayBuffer, buffer_size=100)
    bar = ResumedProgressBar()
    bar.init_callback(model)
    model.num_timesteps = 12_500  # as a run resumed from its fifth epoch's checkpoint has it
    bar.on_training_start({"total_timesteps": 62_500}, {})
    try:
        assert (bar.pbar.n, bar.pbar.total) == (12_500, 62_500)
    finally:
        bar.pbar.close()
