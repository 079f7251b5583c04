"""RL Zoo integration through the real CLI: YAML files, train/enjoy per variant, Optuna, the comparison."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import optuna
import pytest
import yaml
from stable_baselines3 import TD3
from stable_baselines3.common.vec_env import DummyVecEnv

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextHerReplayBuffer, ContextWindowWrapper, EpochEvalCallback
from sb3_conther.experiments.runs import PAPER_VARIANTS, label, read_epochs
from sb3_conther.zoo import _resolve_buffer_class, convert_context_params, register

ROOT = Path(__file__).resolve().parent.parent
HYPERPARAMS = ROOT / "hyperparams"
TASKS = ("UR3Reach-v0", "UR3Sinusoid-v0", "UR3Circle-v0", "UR3Spiral-v0")
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def zoo(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    result = subprocess.run(
        [sys.executable, str(ROOT / "zoo_plugin.py"), *args], capture_output=True, text=True, env=ENV, timeout=timeout
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


#: gymnasium-robotics 1.4.2's Fetch tasks fail in set_joint_qpos with mujoco >= 3.12 (see setup.cfg's fetch extra).
FETCH_RUNS = tuple(int(part) for part in mujoco.__version__.split(".")[:2]) < (3, 12)


def test_yaml_files_resolve() -> None:
    """Every file has the five variants' four tasks, and every name in them resolves as rl_zoo3 resolves it."""
    import rl_zoo3.exp_manager as exp_manager
    from rl_zoo3.utils import get_callback_list, get_wrapper_class

    register()
    # The variants' files; sac_context.yml and tqc_context.yml are checked in tests/test_sac_tqc.py,
    # sb3_td3_her.yml (SB3's own TD3 + HER, for the studies) in tests/test_study.py.
    # sb3_tqc_her.yml (TQC + HER, MultiInputPolicy) in tests/test_study.py too.
    others = {"sac_context", "tqc_context", "sb3_td3_her", "sb3_tqc_her"}
    assert {p.stem for p in HYPERPARAMS.glob("*.yml")} - others == set(PAPER_VARIANTS)
    for path in (HYPERPARAMS / f"{name}.yml" for name in PAPER_VARIANTS):
        with open(path) as file:
            config = yaml.load(file, Loader=yaml.UnsafeLoader)
        # The variants of studies/fetch.yml also carry gymnasium-robotics' FetchReach-v4, and those of
        # studies/fetch_push.yml FetchPush-v4.
        fetch = {"FetchReach-v4", "FetchPush-v4"} if path.stem in ("conther_v1", "td3_her") else set()
        assert set(config) == set(TASKS) | fetch, path.name
        for env_id, params in config.items():
            assert params["train_freq"] == [1, "episode"] and params["gradient_steps"] == 40
            steps = gym.spec(env_id).max_episode_steps
            assert steps is not None
            # Algorithm 1's schedule: one soft update per episode, the HER baselines' polyak; gamma 1 - 1/T.
            assert (params["target_update"], params["tau"]) == ("episode", 0.05), path.name
            assert params["gamma"] == pytest.approx(1 - 1 / steps), (path.name, env_id)
            moving_target = env_id in ("UR3Sinusoid-v0", "UR3Circle-v0", "UR3Spiral-v0")
            assert params.get("env_kwargs") == ({"update_every": 3} if moving_target else None)
            epochs = {"UR3Reach-v0": 25, "FetchReach-v4": 10, "FetchPush-v4": 400}.get(env_id, 20)
            assert params["n_timesteps"] == epochs * 50 * steps, (path.name, env_id)
            assert params["policy"] in CONTHER.policy_aliases and params["policy"] in TD3.policy_aliases
            kwargs = {
                key: eval(params[key], vars(exp_manager))
                for key in ("policy_kwargs", "replay_buffer_kwargs", "monitor_kwargs")
                if key in params
            }
            if "replay_buffer_class" in params:
                # A dotted path, resolved as ContextExperimentManager resolves it (rl_zoo3 alone would eval it).
                assert params["replay_buffer_class"] == "sb3_conther.ContextHerReplayBuffer", path.name
                kwargs["replay_buffer_class"] = _resolve_buffer_class(params["replay_buffer_class"])
            wrapper = get_wrapper_class(params)
            callbacks = get_callback_list(params)
            assert [type(c) for c in callbacks] == [EpochEvalCallback]
            assert callbacks[0].episodes_per_epoch == 50 and callbacks[0].n_eval_episodes == 10
            if env_id.startswith("Fetch") and not FETCH_RUNS:
                continue  # its settings are checked above; building it needs the .venv-fetch of make setup-fetch
            env = gym.make(env_id, **params.get("env_kwargs", {}))
            env = wrapper(env) if wrapper else env
            window = isinstance(env, ContextWindowWrapper)
            assert window == (path.stem in ("conther_v1", "conther_v0", "td3_context"))
            if window:
                assert env.context_len == 6
            buffer_class = kwargs.get("replay_buffer_class")
            n_goals = (kwargs.get("replay_buffer_kwargs") or {}).get("n_sampled_goal")
            expected = {"conther_v1": 4, "conther_v0": 4, "td3_context": 0, "td3_her": 4, "td3": None}[path.stem]
            assert n_goals == expected and (buffer_class is ContextHerReplayBuffer) == (expected is not None)
            assert kwargs["policy_kwargs"]["concat_last_step"] == (path.stem != "conther_v0")
            # The settings build a model, for both algorithms.
            for algo in (CONTHER, TD3):
                algo(
                    params["policy"],
                    DummyVecEnv([lambda env=env: env]),
                    buffer_size=100,
                    policy_kwargs={**kwargs["policy_kwargs"], "d_model": 16, "ff_dim": 16, "net_arch": [16]},
                    replay_buffer_class=buffer_class,
                    replay_buffer_kwargs=kwargs.get("replay_buffer_kwargs"),
                )


@pytest.fixture(scope="module")
def comparison(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The comparison command on a tiny budget: five variants x two seeds, two epochs of two episodes."""
    out = tmp_path_factory.mktemp("compare")
    command = [sys.executable, "-m", "sb3_conther.compare", "--env", "UR3Reach-v0", "--seeds", "0", "1"]
    command += ["--epochs", "2", "--episodes-per-epoch", "2", "--eval-episodes", "1", "--buffer-size", "1000"]
    command += ["--out", str(out), "--jobs", "2", "--export", str(out / "results")]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (out / "stdout.txt").write_text(result.stdout)
    return out


def table_rows(summary: Path) -> dict[str, list[str]]:
    """The cells of a study table's rows, by variant label."""
    rows = [line.strip("|").split(" | ") for line in summary.read_text().splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [cell.strip() for cell in cells[1:]] for cells in rows[1:]}


def test_comparison_writes_figure_and_table(comparison: Path) -> None:
    """A one-group study: its runs in <out>/<env>/<variant>/seed_<s>, its CSVs in <out>/results, the study's table."""
    assert (comparison / "UR3Reach-v0_comparison.png").stat().st_size > 10_000
    rows = table_rows(comparison / "UR3Reach-v0_summary.md")
    assert set(rows) == {label(v) for v in PAPER_VARIANTS}
    success = {}
    for variant in PAPER_VARIANTS:
        per_seed = []
        for seed in (0, 1):
            (path,) = (comparison / "UR3Reach-v0" / variant / f"seed_{seed}").glob("*/*/epochs.csv")
            with open(path, newline="") as file:
                epochs = list(csv.DictReader(file))
            assert [int(float(r["epoch"])) for r in epochs] == [1, 2]
            assert [int(float(r["episodes"])) for r in epochs] == [2, 4]
            # Training ran by epoch 2 (learning_starts is two episodes): both losses are numbers.
            assert np.isfinite(float(epochs[1]["critic_loss"])) and np.isfinite(float(epochs[1]["actor_loss"]))
            # The copy the report reads is the run's own CSV.
            exported = comparison / "results" / "UR3Reach-v0" / variant / f"seed_{seed}.csv"
            assert exported.read_text() == path.read_text()
            per_seed.append(np.mean([float(r["success_rate"]) for r in epochs]))  # the last 5 of 2 epochs
        success[variant] = float(np.mean(per_seed))
        seeds, rate = rows[label(variant)][:2]
        assert seeds == "2 (0, 1)" and rate.startswith(f"{success[variant]:.3f}"), (variant, rows[label(variant)])
    gain = 100 * (success["conther_v1"] - success["td3_her"])
    assert f"- CONTHER-v1 over TD3+HER: {gain:+.1f}" in (comparison / "UR3Reach-v0_summary.md").read_text()
    # Started again, it keeps the finished runs.
    command = [sys.executable, "-m", "sb3_conther.compare", "--env", "UR3Reach-v0", "--seeds", "0", "1"]
    command += ["--epochs", "2", "--episodes-per-epoch", "2", "--eval-episodes", "1", "--out", str(comparison)]
    again = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("done before, kept") == 10


def test_report_recomputes_the_table_from_the_exported_csvs(comparison: Path, tmp_path: Path) -> None:
    """The committed layout (results/<env>/<variant>/seed_<s>.csv) alone gives the comparison's own table."""
    exported = sorted(p.relative_to(comparison / "results") for p in (comparison / "results").rglob("*.csv"))
    assert [str(p) for p in exported] == sorted(f"UR3Reach-v0/{v}/seed_{s}.csv" for v in PAPER_VARIANTS for s in (0, 1))
    # The protocol the runs had (for the table's caption); the epochs come from the CSVs.
    command = [sys.executable, "-m", "sb3_conther.compare", "--env", "UR3Reach-v0", "--seeds", "0", "1"]
    command += ["--episodes-per-epoch", "2", "--eval-episodes", "1"]
    result = subprocess.run([*command, "--report", str(comparison / "results")], capture_output=True, text=True, env=ENV)
    assert result.returncode == 0, result.stderr[-2000:]
    trained = (comparison / "UR3Reach-v0_summary.md").read_text()
    assert (comparison / "results" / "UR3Reach-v0_summary.md").read_text() == trained
    assert (comparison / "results" / "UR3Reach-v0_comparison.png").stat().st_size > 10_000
    epochs = read_epochs(comparison / "results" / "UR3Reach-v0" / "td3" / "seed_0.csv")
    assert len(epochs["epoch"]) == 2
    # A folder without the task's CSVs is refused with what it looked for.
    empty = subprocess.run([*command, "--report", str(tmp_path)], capture_output=True, text=True, env=ENV)
    assert empty.returncode != 0 and "no results under" in empty.stderr


@pytest.mark.parametrize("variant", PAPER_VARIANTS)
def test_enjoy_each_variant(comparison: Path, variant: str) -> None:
    folder = comparison / "UR3Reach-v0" / variant / "seed_0"
    result = zoo("enjoy", "--algo", "conther", "--env", "UR3Reach-v0", "-f", str(folder), "-n", "100", "--no-render")
    assert "Success rate" in result.stdout and "Episode Length 50" in result.stdout


def test_train_and_enjoy_with_td3(tmp_path: Path) -> None:
    conf = str(HYPERPARAMS / "conther_v1.yml")
    zoo("train", "--algo", "td3", "--env", "UR3Reach-v0", "-conf", conf, "-n", "200", "-f", str(tmp_path), "--seed", "3")
    assert (tmp_path / "td3" / "UR3Reach-v0_1" / "UR3Reach-v0.zip").is_file()
    result = zoo("enjoy", "--algo", "td3", "--env", "UR3Reach-v0", "-f", str(tmp_path), "-n", "60", "--no-render")
    assert "Success rate" in result.stdout


def test_optuna_two_workers_one_journal(tmp_path: Path) -> None:
    storage = str(tmp_path / "study.log")
    # A trajectory task: its update period follows each trial's context length (K/2, as in the paper).
    args = ["train", "--algo", "conther", "--env", "UR3Sinusoid-v0", "-conf", str(HYPERPARAMS / "conther_v1.yml"), "-optimize"]
    args += ["--n-trials", "1", "--storage", storage, "--study-name", "shared", "-n", "150", "--eval-episodes", "1"]
    args += ["--n-evaluations", "1", "--no-optim-plots", "-f", str(tmp_path / "logs"), "--hyperparams", "buffer_size:500"]
    workers = [
        subprocess.Popen(
            [sys.executable, str(ROOT / "zoo_plugin.py"), *args], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
        )
        for _ in range(2)
    ]
    for worker in workers:
        output = worker.communicate(timeout=300)[0].decode()
        assert worker.returncode == 0, output[-3000:]
    backend = optuna.storages.journal.JournalFileBackend(storage)  # type: ignore[attr-defined]
    study = optuna.load_study(study_name="shared", storage=optuna.storages.JournalStorage(backend))
    trials = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(trials) == 2
    for trial in trials:
        assert {"context_len", "d_model", "n_layers", "n_sampled_goal", "goal_selection_strategy", "action_l2"} <= set(
            trial.params
        )
        converted = convert_context_params(trial.params)
        assert converted["replay_buffer_kwargs"]["n_sampled_goal"] == trial.params["n_sampled_goal"]
        assert converted["policy_kwargs"]["d_model"] == trial.params["d_model"]
        assert trial.user_attrs["env_kwargs"] == {"update_every": max(1, trial.params["context_len"] // 2)}


def test_epoch_metrics_are_the_papers(tmp_path: Any) -> None:
    """success_rate is the share of validation transitions that succeed, recomputed here step by step."""
    env = DummyVecEnv([lambda: ContextWindowWrapper(gym.make("UR3Reach-v0"), 2)])
    model = CONTHER("ContextTransformerPolicy", env, policy_kwargs=dict(d_model=16, ff_dim=16, net_arch=[16]), seed=5)

    def eval_env(seed: int) -> DummyVecEnv:
        vec = DummyVecEnv([lambda: ContextWindowWrapper(gym.make("UR3Reach-v0", distance_threshold=0.5), 2)])
        vec.seed(seed)
        return vec

    callback = EpochEvalCallback(n_eval_episodes=4, eval_env=eval_env(1), log_path=str(tmp_path))
    callback.init_callback(model)
    metrics = callback.validate()
    # The same episodes by hand: same seed, deterministic actions.
    vec = eval_env(1)
    obs = vec.reset()
    steps, finals, rewards = [], [], []
    while len(finals) < 4:
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, done, info = vec.step(action)
        steps.append(info[0]["is_success"])
        rewards.append(reward[0])
        if done[0]:
            finals.append(info[0]["is_success"])
    assert metrics["success_rate"] == pytest.approx(np.mean(steps))
    assert metrics["final_success_rate"] == pytest.approx(np.mean(finals))
    assert metrics["mean_reward"] == pytest.approx(np.mean(rewards))
    assert 0 < metrics["success_rate"] < 1  # a 0.5 m threshold makes some steps succeed, not all


@pytest.mark.parametrize("launcher", [["-m", "sb3_conther"], ["-m", "sb3_conther.zoo"]])
def test_the_zoo_command_trains_from_any_folder(tmp_path: Path, launcher: list[str]) -> None:
    """`python -m sb3_conther train ...` (and the `sb3-conther-zoo` script, the same main) outside the checkout."""
    callback = "callback:[{'sb3_conther.EpochEvalCallback': dict(episodes_per_epoch=2, n_eval_episodes=1)}]"
    command = [sys.executable, *launcher, "train", "--algo", "conther", "--env", "UR3Reach-v0"]
    command += ["-conf", str(HYPERPARAMS / "conther_v1.yml"), "-n", "100", "-f", "logs", "--eval-freq", "-1", "--seed", "0"]
    command += ["--hyperparams", "learning_starts:50", "gradient_steps:2", "batch_size:32", callback]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, env=ENV, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    (model,) = (tmp_path / "logs").glob("conther/UR3Reach-v0_*/UR3Reach-v0.zip")
    assert len(list(csv_rows(model.parent / "epochs.csv"))) == 1


def csv_rows(path: Path) -> list[dict[str, str]]:
    import csv

    with open(path) as file:
        return list(csv.DictReader(file))


def test_conf_names_a_shipped_file_unless_one_is_here(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import rl_zoo3

    from sb3_conther.data import HYPERPARAMS
    from sb3_conther.zoo import packaged_config

    monkeypatch.chdir(tmp_path)
    assert packaged_config("conther_v1", "conther") == str(HYPERPARAMS / "conther_v1.yml")
    assert packaged_config("td3_her.yml", "td3") == str(HYPERPARAMS / "td3_her.yml")
    default = str(Path(rl_zoo3.__file__).parent / "hyperparams" / "conther.yml")  # rl_zoo3's, with no -conf
    assert packaged_config(default, "conther") == str(HYPERPARAMS / "conther_v1.yml")
    (tmp_path / "conther_v1.yml").write_text("UR3Reach-v0: {}\n")
    assert packaged_config("conther_v1", "conther") == "conther_v1.yml"  # a file here comes first
    assert packaged_config("conther_v1.yml", "conther") == "conther_v1.yml"
    (tmp_path / "my_module.py").write_text("hyperparams = {}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert packaged_config("my_module", "td3") == "my_module"  # a Python module name, as rl_zoo3 takes it
    with pytest.raises(SystemExit, match=r"-conf conther_v9.yml: no such file here.*'conther_v1'"):
        packaged_config("conther_v9.yml", "conther")
    with pytest.raises(SystemExit, match=r"-conf conther_v9: no such file here.*'conther_v1'"):
        packaged_config("conther_v9", "conther")  # neither a file nor a module: no ModuleNotFoundError from rl_zoo3


def test_a_conf_typo_on_the_command_line_is_one_line_with_the_shipped_names(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "sb3_conther", "train", "--algo", "conther", "--env", "UR3Reach-v0"]
    result = subprocess.run([*command, "-conf", "does_not_exist"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr[-2000:]
    (line,) = [line for line in result.stderr.splitlines() if "does_not_exist" in line]
    assert line.startswith("-conf does_not_exist: no such file here") and "'conther_v1'" in line and "'td3_her'" in line


def test_compare_hands_env_kwargs_to_rl_zoo3_as_written_and_refuses_bad_items(tmp_path: Path, capsys) -> None:
    import argparse

    from sb3_conther.data import HYPERPARAMS as SHIPPED
    from sb3_conther.experiments import compare

    with pytest.raises(SystemExit):
        compare.main(["--env-kwargs", "oops", "--out", str(tmp_path), "--no-train"])
    assert "--env-kwargs takes KEY:VALUE items" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        compare.main(["--variants", "conther_v1", "--hyperparams", str(tmp_path), "--out", str(tmp_path), "--no-train"])
    assert "no hyperparams/conther_v1.yml" in capsys.readouterr().err
    given = ["max_joint_acceleration:None", "distance_threshold:0.05", "goal_range:dict(x=1)"]
    args = argparse.Namespace(
        env="UR3Reach-v0", variants=["conther_v1"], seeds=[0], epochs=2, env_kwargs=given, algo="conther", buffer_size=500,
        out=tmp_path / "cmp", episodes_per_epoch=2, eval_episodes=1, hyperparams=SHIPPED, stop_when_solved=None,
        solved_success=1.0,
    )  # fmt: skip
    study = compare.comparison(args, tmp_path / "results")
    (cell,) = study.cells()
    assert study.name == "cmp" and cell.key == "UR3Reach-v0/conther_v1/seed_0" and cell.epochs == 2
    command = study.run(cell).zoo_command(tmp_path / "run")
    kwargs = command[command.index("--env-kwargs") + 1 :]
    assert sorted(kwargs) == sorted(given)  # literals and expressions alike, as rl_zoo3 evaluates them
    assert "buffer_size:500" in command
