"""CONTHER: TD3 with the paper's actor loss (action L2 penalty, min over the twin critics)."""

from __future__ import annotations

import io
import pathlib
import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3 import TD3
from stable_baselines3.td3.policies import MlpPolicy, MultiInputPolicy, TD3Policy
from torch.nn import functional as F

from sb3_conther import legacy
from sb3_conther.core.buffers import check_replay_buffer, check_replay_buffer_class
from sb3_conther.core.mlp_policies import MLP_POLICY_ALIAS, MlpTD3Policy
from sb3_conther.core.policies import POLICY_ALIAS, TransformerTD3Policy
from sb3_conther.core.wrappers import window_len_of
from sb3_conther.version import __version__

SelfCONTHER = TypeVar("SelfCONTHER", bound="CONTHER")

ACTOR_Q_MODES = ("min", "q1")
#: When the target networks move: once per ``train`` call (Algorithm 1) or after every delayed actor step (TD3).
TARGET_UPDATE_MODES = ("episode", "delayed")


def context_len_of(observation_space: spaces.Space) -> int | None:
    """K of a goal-env space (a plain goal Dict: 0), or None when the space is not a goal-env Dict."""
    if not isinstance(observation_space, spaces.Dict) or "desired_goal" not in observation_space.spaces:
        return None
    window_len = window_len_of(observation_space)
    return 0 if window_len is None else window_len - 1


def check_context_len(expected: spaces.Space, given: spaces.Space) -> None:
    """Raise a ValueError naming ``context_len`` when the env's space (``given``) has another window than the model's."""
    expected_k, given_k = context_len_of(expected), context_len_of(given)
    if expected_k is not None and given_k is not None and expected_k != given_k:
        raise ValueError(
            f"The model reads windows of context_len={expected_k} ({expected_k + 1} steps) but the env gives "
            f"context_len={given_k} ({given_k + 1} steps); wrap the env as "
            f"ContextWindowWrapper(env, context_len={expected_k})."
        )


def check_saved_algorithm(data: dict[str, Any], loader: str) -> None:
    """Raise a ValueError that names the algorithm a zip's ``data`` was saved by when it is not a TD3 policy's."""
    policy = data.get("policy_class")
    if not isinstance(policy, type) or issubclass(policy, TD3Policy):
        return
    owners = {SACPolicy: "stable_baselines3.SAC", TQCPolicy: "sb3_contrib.TQC"}
    owner = next((name for base, name in owners.items() if issubclass(policy, base)), None)
    saved_by = f"{owner}'s" if owner else "another algorithm's"
    raise ValueError(
        f"This zip holds a {policy.__name__}, {saved_by} policy, not a TD3 policy: {loader}.load cannot read it. "
        + (f"Load it with {owner}.load(path, env=...)." if owner else "Load it with the algorithm that saved it.")
    )


def _warn_if_targets_move_per_step(target_update: str, train_freq: int | tuple[int, str], tau: float) -> None:
    """Warn once that "episode" targets move per ``train`` call, which a ``train_freq`` in steps makes per N steps."""
    if isinstance(train_freq, int):
        every, unit = train_freq, "step"
    else:  # (n, "step"), or SB3's TrainFrequencyUnit
        every, unit = int(train_freq[0]), str(getattr(train_freq[1], "value", train_freq[1]))
    if target_update != "episode" or not unit.startswith("step"):
        return
    # TD3's rate: tau 0.005 after every second gradient step (policy_delay 2), one gradient step per env step.
    rate = tau / every / (0.005 / 2)
    warnings.warn(
        f"CONTHER(target_update='episode') moves the targets once per train() call, and train_freq={train_freq!r} "
        f"calls it {'after every env step' if every == 1 else f'every {every} env steps'}: one polyak step of "
        f"tau={tau} each time, {rate:.2g}x TD3's rate (tau 0.005 every second step). The paper's protocol is "
        "train_freq=(1, 'episode') with gradient_steps=40 (CONTHER's defaults); for TD3's schedule give "
        "target_update='delayed'.",
        UserWarning,
        stacklevel=3,
    )


class CONTHER(TD3):
    """
    CONTHER: Context-Aware Reinforcement Learning for Robotic Manipulation with Sparse Rewards.

    TD3 whose actor minimises ``mean(action_l2 * mu(s)^2 - min_j Q_j(s, mu(s)))`` (Algorithm 1), with
    the context window read by ``"ContextTransformerPolicy"`` and goals relabelled by
    ``sb3_conther.ContextHerReplayBuffer``, and whose target networks move as in Algorithm 1: one
    soft update after each episode's gradient steps.

    The defaults are the paper's protocol (section IV-B, with the HER baselines' settings where the paper
    leaves them open): after every episode 40 gradient steps (``train_freq=(1, "episode")``,
    ``gradient_steps=40``) of batch 256, Adam 1e-3, gamma 0.98 (1 - 1/T for 50-step episodes), tau 0.05
    once per episode, Gaussian exploration noise 0.2: ``CONTHER("ContextTransformerPolicy", env,
    replay_buffer_class=ContextHerReplayBuffer)`` trains what ``hyperparams/conther_v1.yml`` trains.
    With several envs in parallel an "episode" of ``train_freq`` is one episode of any env (SB3 counts
    them together): each finished episode is followed by ``gradient_steps`` steps and one target update.

    ``CONTHER(action_l2=0, actor_q="q1", target_update="delayed", tau=0.005, gamma=0.99, train_freq=1,
    gradient_steps=1, exploration_noise=0)`` trains exactly as ``TD3()``, parameter for parameter. The
    arguments not listed are TD3's.

    Paper: https://arxiv.org/abs/2503.15895

    :param policy: The policy model to use ("ContextTransformerPolicy", "MultiInputPolicy", ...).
    :param gamma: The discount factor: 0.98 = 1 - 1/T for the reach task's 50 steps (0.99 for 100-step tasks).
    :param train_freq: Train after this many env steps, or ``(n, "episode")``; the paper trains after every episode.
    :param gradient_steps: Gradient steps after each ``train_freq``; the paper's 40.
    :param tau: The soft update coefficient. 0.05: the HER baselines' polyak 0.95, applied once per episode
        (``target_update="episode"``); TD3's 0.005 is meant for an update after every delayed actor step.
    :param exploration_noise: Standard deviation of the Gaussian noise added to every action component (in
        [-1, 1] units) while collecting, when ``action_noise`` is None (0: none, as TD3's default). An
        ``action_noise`` given (rl_zoo3's ``noise_type``/``noise_std`` give one) is used instead.
    :param replay_buffer_class: Replay buffer class; ``sb3_conther.ContextHerReplayBuffer`` for windowed observations.
    :param action_l2: alpha, the weight of the action penalty ``mean(mu(s)^2)`` (mean over batch and action
        dimensions). 1.0 as in the HER baselines (``action_l2`` in OpenAI baselines' ``her/experiment/config.py``,
        applied to actions scaled to [-1, 1], as SB3's actor outputs are); 0 with ``actor_q="q1"`` gives TD3's loss.
    :param actor_q: Which critic value the actor maximises: ``"min"`` (the paper: min over all critics) or
        ``"q1"`` (TD3: the first critic only).
    :param target_update: ``"episode"`` (Algorithm 1: one polyak step of the actor and critic targets after
        all gradient steps of a ``train`` call, which ``train_freq=(1, "episode")`` makes one per episode; a
        ``train_freq`` in steps makes it one per that many steps, and is warned about) or ``"delayed"`` (TD3:
        one after every delayed actor update, ``policy_delay``).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
        POLICY_ALIAS: TransformerTD3Policy,
        MLP_POLICY_ALIAS: MlpTD3Policy,
    }

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.05,
        gamma: float = 0.98,
        train_freq: int | tuple[int, str] = (1, "episode"),
        gradient_steps: int = 40,
        action_noise: ActionNoise | None = None,
        exploration_noise: float = 0.2,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        action_l2: float = 1.0,
        actor_q: str = "min",
        target_update: str = "episode",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if exploration_noise < 0:
            raise ValueError(f"exploration_noise is a standard deviation (0 for none), got {exploration_noise!r}.")
        self.exploration_noise = float(exploration_noise)
        # No env (CONTHER.load without one): no action space yet, and the saved model's own noise comes with its data.
        action_space = getattr(self, "action_space", None)
        if self.action_noise is None and self.exploration_noise > 0 and isinstance(action_space, spaces.Box):
            # What rl_zoo3 builds for `noise_type: normal` (hyperparams/*.yml), so that both train alike.
            n_actions = action_space.shape[-1]
            self.action_noise = NormalActionNoise(np.zeros(n_actions), self.exploration_noise * np.ones(n_actions))
        _warn_if_targets_move_per_step(target_update, train_freq, tau)
        if actor_q not in ACTOR_Q_MODES:
            raise ValueError(f"actor_q must be one of {ACTOR_Q_MODES}, got {actor_q!r}.")
        if target_update not in TARGET_UPDATE_MODES:
            raise ValueError(
                f"target_update must be one of {TARGET_UPDATE_MODES} ('episode': once per train() call, as in the "
                f"paper's Algorithm 1; 'delayed': after every delayed actor step, as in TD3), got {target_update!r}."
            )
        self.action_l2 = float(action_l2)
        self.actor_q = actor_q
        self.target_update = target_update
        #: Saved with the model: loading it with another version says which saved it.
        self.sb3_conther_version = __version__
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        # Before SB3 builds the buffer: a wrong class is refused with nothing allocated.
        check_replay_buffer_class(self.replay_buffer_class, self.observation_space)
        super()._setup_model()

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        check_context_len(self.observation_space, env.observation_space)
        super().set_env(env, force_reset=force_reset)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfCONTHER],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfCONTHER:
        data, _, _ = load_from_zip_file(path, device="cpu", custom_objects=custom_objects, load_data=True)
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
        if data is not None:
            check_saved_algorithm(data, cls.__name__)
            legacy.check_saved_version(data)
            buffer = data.get("replay_buffer_class")
            if env is None and isinstance(buffer, type) and issubclass(buffer, HerReplayBuffer):
                raise ValueError(
                    f"This model trains with {buffer.__name__}, which needs its env to compute rewards: pass env= "
                    f"(e.g. {cls.__name__}.load(path, env=ContextWindowWrapper(gym.make(env_id), context_len=K))). To only "
                    "predict, load without the buffer: custom_objects={'replay_buffer_class': None, "
                    "'replay_buffer_kwargs': {}}."
                )
        try:
            model = super().load(  # type: ignore[misc]
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
            model.sb3_conther_version = __version__
            if data is not None:
                legacy.settings_not_saved(model, data)
            return model
        except ValueError as error:
            if env is None or "Observation spaces do not match" not in str(error):
                raise
            # SB3's message prints both spaces in full; say which setting differs when it is the window.
            if data is not None:
                check_context_len(data["observation_space"], env.observation_space)
                legacy.check_goal_not_copied(data["observation_space"], env.observation_space)
            raise

    def learn(
        self: SelfCONTHER,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "CONTHER",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfCONTHER:
        check_replay_buffer(self)
        # The default name differs: TD3.learn names TensorBoard runs "TD3", and rl_zoo3 passes no name.
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _actor_q_values(self, observations: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """``min_j Q_j(s, a)`` or ``Q_1(s, a)``, (batch, 1), the critic frozen: the gradient reaches ``actions`` only."""
        if self.actor_q == "q1":
            return self.critic.q1_forward(observations, actions)  # type: ignore[arg-type]
        critic: Any = self.critic
        if hasattr(critic, "all_q_forward"):  # a ContextCritic, or any critic that reads its encoders frozen
            q_values = critic.all_q_forward(observations, actions)
        else:
            assert isinstance(critic, ContinuousCritic)
            with th.no_grad():
                features = critic.extract_features(observations, critic.features_extractor)
            q_values = tuple(q_net(th.cat([features, actions], dim=1)) for q_net in critic.q_networks)
        return th.min(th.cat(q_values, dim=1), dim=1, keepdim=True).values

    def actor_loss(self, observations: PyTorchObs) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The paper's actor loss ``mean(alpha * mu(s)^2 - min_j Q_j(s, mu(s)))`` (Algorithm 1), its penalty and its Q term."""
        actions = self.actor(observations)
        penalty = self.action_l2 * actions.pow(2).mean()
        q_term = self._actor_q_values(observations, actions).mean()
        return penalty - q_term, penalty, q_term

    def critic_loss(self, data: Any) -> th.Tensor:
        """
        TD3's critic loss on a replay buffer sample: the sum over critics of the mean squared error to the
        clipped double-Q target with target policy smoothing (Algorithm 1, ``y_i`` and ``L_j``).
        """
        discounts = data.discounts if data.discounts is not None else self.gamma
        with th.no_grad():
            # TD3's own draw, so that the TD3 settings reproduce TD3 number for number.
            noise = data.actions.clone().normal_(0, self.target_policy_noise)
            noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
            next_actions = (self.actor_target(data.next_observations) + noise).clamp(-1, 1)
            next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
            next_q = th.min(next_q, dim=1, keepdim=True).values
            target_q = data.rewards + (1 - data.dones) * discounts * next_q
        current_q = self.critic(data.observations, data.actions)
        loss = sum(F.mse_loss(q, target_q) for q in current_q)
        assert isinstance(loss, th.Tensor)
        return loss

    def _update_targets(self) -> None:
        """One soft update of the actor and critic targets (batch-norm statistics are copied, as in TD3)."""
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
        polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])

        actor_losses, actor_l2s, actor_qs, critic_losses = [], [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]

            critic_loss = self.critic_loss(data)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            critic_losses.append(critic_loss.item())

            # Delayed actor update with the paper's loss, then the soft target updates
            if self._n_updates % self.policy_delay == 0:
                actor_loss, actor_l2, actor_q = self.actor_loss(data.observations)
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()
                actor_losses.append(actor_loss.item())
                actor_l2s.append(actor_l2.item())
                actor_qs.append(actor_q.item())
                if self.target_update == "delayed":
                    self._update_targets()

        # Algorithm 1: the targets move once, after the episode's gradient steps.
        if self.target_update == "episode" and gradient_steps > 0:
            self._update_targets()

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
            self.logger.record("train/actor_l2", np.mean(actor_l2s))
            self.logger.record("train/actor_q", np.mean(actor_qs))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
