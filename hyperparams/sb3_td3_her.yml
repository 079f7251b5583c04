# What a user of SB3 alone would pick for a goal task: SB3's TD3 with MultiInputPolicy ([256]*3, one
# step, no context), SB3's own HerReplayBuffer (future, ratio 4) and TD3's own actor loss and delayed
# target updates. Run with --algo td3 (sb3_conther.study does). The protocol and the settings the paper
# leaves open are those of the other variants (hyperparams/td3_her.yml): epochs of 50 episodes, each
# followed by 40 gradient steps, then 10 validation episodes; batch 256, Adam 1e-3, gamma 1 - 1/T, tau 0.05,
# noise 0.2.
UR3Reach-v0: &reach
  n_timesteps: 62500  # 25 epochs
  policy: MultiInputPolicy
  policy_kwargs: "dict(net_arch=[256, 256, 256])"
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(n_sampled_goal=4, goal_selection_strategy='future')"
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  buffer_size: 1000000
  batch_size: 256
  learning_rate: !!float 1e-3
  gamma: 0.98
  tau: 0.05
  learning_starts: 100
  train_freq: [1, "episode"]
  gradient_steps: 40
  noise_type: normal
  noise_std: 0.2
  callback:
    - sb3_conther.EpochEvalCallback:
        episodes_per_epoch: 50
        n_eval_episodes: 10

UR3Sinusoid-v0: &trajectory
  <<: *reach
  n_timesteps: 50000  # 20 epochs
  env_kwargs:
    update_every: 3

UR3Circle-v0:
  <<: *trajectory
  n_timesteps: 100000  # 20 epochs of 100-step episodes
  gamma: 0.99

UR3Spiral-v0:
  <<: *trajectory
  n_timesteps: 100000  # 20 epochs of 100-step episodes
  gamma: 0.99

# gymnasium-robotics' FetchReach (an external task; its models need mujoco < 3.12: make setup-fetch),
# under the same protocol: 10 epochs of 50 episodes of 50 steps, gamma 1 - 1/T for T = 50.
FetchReach-v4:
  <<: *reach
  n_timesteps: 25000  # 10 epochs

# gymnasium-robotics' FetchPush (mujoco < 3.12: make setup-fetch), the same protocol to 400 epochs (1M env
# steps, RL Zoo's budget for FetchPush). A study adds its own protocol change (studies/fetch_push.yml).
FetchPush-v4:
  <<: *reach
  n_timesteps: 1000000  # 400 epochs
