# TD3+HER (paper section IV-B): the same policy and heads on a window of one (no ContextWindowWrapper:
# the policy reads a plain goal Dict as one step), HER future relabelling with ratio 4.
# ContextHerReplayBuffer on a space with no window is HerReplayBuffer exactly.
# The paper's protocol: an epoch is 50 episodes, each followed by 40 gradient steps
# (train_freq [1, episode], gradient_steps 40), then 10 validation episodes (EpochEvalCallback).
# n_timesteps = epochs x 50 episodes x episode length (50 steps; 100 for circle and spiral).
# Settings the paper leaves open follow the HER baselines' Fetch protocol (Andrychowicz et al. 2017; OpenAI baselines, her/experiment/config.py):
# batch 256, Adam 1e-3, buffer 1e6, gamma 1 - 1/T per task (0.98 for 50 steps, 0.99 for 100),
# polyak 0.95 (tau 0.05), noise 0.2. The targets move once per episode, after its 40 gradient steps,
# as in the paper's Algorithm 1 (target_update: episode); --algo td3 drops that key and moves them
# after every delayed actor step, as TD3 does.
# The UR3 envs default to the real arm's joint dynamics (max_joint_acceleration 5.0 rad/s^2, as
# UR's speedj ramps; action_delay 0); env_kwargs (or --env-kwargs) change them, e.g.
# max_joint_acceleration: null for 0.1.0's ideal servo.
UR3Reach-v0: &reach
  n_timesteps: 62500  # 25 epochs
  policy: ContextTransformerPolicy
  policy_kwargs: "dict(concat_last_step=True, net_arch=[256, 256, 256])"
  replay_buffer_class: sb3_conther.ContextHerReplayBuffer
  replay_buffer_kwargs: "dict(n_sampled_goal=4, goal_selection_strategy='future')"
  monitor_kwargs: "dict(info_keywords=('is_success',))"
  buffer_size: 1000000
  batch_size: 256
  learning_rate: !!float 1e-3
  gamma: 0.98
  tau: 0.05
  target_update: episode
  learning_starts: 100
  train_freq: [1, "episode"]
  gradient_steps: 40
  noise_type: normal
  noise_std: 0.2
  callback:
    - sb3_conther.EpochEvalCallback:
        episodes_per_epoch: 50
        n_eval_episodes: 10

# Trajectory following with moving obstacles (section IV-C): 20 epochs; the envs halve the action
# amplitude themselves, and relabelling translates the obstacles with the target (env.relabel_goal).
# Targets and obstacles hold for K/2 = 3 steps (update_every; the paper ties it to K = 6). Every
# variant gets the same period, so that all five solve the same task.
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
