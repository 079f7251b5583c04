# The baseline of the TQC learning check: sb3-contrib's TQC with MultiInputPolicy (one step, no
# context) and SB3's own HerReplayBuffer, set as hyperparams/tqc_context.yml is in everything else, so
# that the pair differs only in the policy and the buffer. Run with --algo tqc (sb3_conther.study does).
UR3Reach-v0:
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
  ent_coef: auto
  learning_starts: 100
  train_freq: [1, "episode"]
  gradient_steps: 40
  callback:
    - sb3_conther.EpochEvalCallback:
        episodes_per_epoch: 50
        n_eval_episodes: 10

# rl_zoo3's own FetchReach block (hyperparams/tqc.yml), as in tqc_context.yml; mujoco < 3.12.
FetchReach-v4:
  n_timesteps: !!float 20000
  policy: MultiInputPolicy
  policy_kwargs: "dict(net_arch=[64, 64], n_critics=1)"
  replay_buffer_class: HerReplayBuffer
  replay_buffer_kwargs: "dict(n_sampled_goal=4, goal_selection_strategy='future')"
  buffer_size: 1000000
  ent_coef: auto
  batch_size: 256
  gamma: 0.95
  learning_rate: !!float 1e-3
  learning_starts: 1000
  normalize: true
