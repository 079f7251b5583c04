# TQC (sb3-contrib) with the context Transformer policy: the window K=6 and ContextHerReplayBuffer of
# CONTHER-v1, TQC's actor (a squashed Gaussian with its own encoder) and quantile critics (one encoder
# per critic network). Run with --algo tqc:
#
#   python zoo_plugin.py train --algo tqc --env UR3Reach-v0 --conf-file hyperparams/tqc_context.yml
#
# The UR3 entries keep the paper's protocol (an epoch is 50 episodes, each followed by 40 gradient
# steps, then 10 validation episodes; buffer 1e6, batch 256, Adam 1e-3, gamma 1 - 1/T, tau 0.05), so
# that they compare with conther_v1.yml epoch for epoch; TQC's own settings (ent_coef auto,
# n_quantiles 25, top_quantiles_to_drop_per_net 2) are sb3-contrib's defaults, as in rl_zoo3's
# tqc.yml. TQC explores through its Gaussian: no action noise. gSDE (use_sde) is not supported.
UR3Reach-v0: &reach
  n_timesteps: 62500  # 25 epochs
  policy: ContextTransformerPolicy
  policy_kwargs: "dict(concat_last_step=True, net_arch=[256, 256, 256])"
  env_wrapper:
    - sb3_conther.ContextWindowWrapper:
        context_len: 6
  replay_buffer_class: sb3_conther.ContextHerReplayBuffer
  replay_buffer_kwargs: "dict(n_sampled_goal=4, goal_selection_strategy='future')"
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  buffer_size: 1000000
  batch_size: 256
  learning_rate: !!float 1e-3
  gamma: 0.98
  tau: 0.05
  ent_coef: auto
  learning_starts: 100
  train_freq: [1, "episode"]
  gradient_steps: 40
  callback:
    - sb3_conther.EpochEvalCallback:
        episodes_per_epoch: 50
        n_eval_episodes: 10

# Trajectory following with moving obstacles (section IV-C), as in conther_v1.yml.
UR3Sinusoid-v0: &trajectory
  <<: *reach
  n_timesteps: 50000  # 20 epochs
  env_kwargs:
    update_every: 3

UR3Circle-v0:
  <<: *trajectory
  n_timesteps: 100000  # 20 epochs of 100-step episodes
  gamma: 0.99  # 1 - 1/T for T = 100

UR3Spiral-v0:
  <<: *trajectory
  n_timesteps: 100000  # 20 epochs of 100-step episodes
  gamma: 0.99  # 1 - 1/T for T = 100

# rl_zoo3's own FetchReach block (hyperparams/tqc.yml) with the window and the context policy added.
# gymnasium-robotics' Fetch models need mujoco < 3.12.
FetchReach-v4:
  n_timesteps: !!float 20000
  policy: ContextTransformerPolicy
  policy_kwargs: "dict(net_arch=[64, 64], n_critics=1)"
  env_wrapper:
    - sb3_conther.ContextWindowWrapper:
        context_len: 6
  replay_buffer_class: sb3_conther.ContextHerReplayBuffer
  replay_buffer_kwargs: "dict(n_sampled_goal=4, goal_selection_strategy='future')"
  buffer_size: 1000000
  ent_coef: auto
  batch_size: 256
  gamma: 0.95
  learning_rate: !!float 1e-3
  learning_starts: 1000
  normalize: true
