# Where the window pays, on UR3Reach-v0 with the reach study's protocol (25 epochs of 50 episodes, 50
# validation episodes per epoch), seeds 0-2: in each regime CONTHER-v1 (K=6) against the same agent on
# a window of one (td3_her, K=0).
#   python -m sb3_conther.study run studies/regimes.yml --workers 2
#   python -m sb3_conther.study report studies/regimes.yml --docs docs/results.md
study: regimes
results: docs/results/regimes
eval_episodes: 50
groups:
  # The default dynamics (5 rad/s^2 joint ramps, no delay, 0.1 m radius): the reach study's runs.
  - name: default
    task: UR3Reach-v0
    variants: [conther_v1, td3_her]
    reuse: docs/results/reach/UR3Reach-v0
  # Two steps pass between choosing an action and applying it: a window without the past actions
  # cannot see the two still pending.
  - name: delay2
    task: UR3Reach-v0
    env_kwargs: {action_delay: 2}
    variants: [conther_v1, td3_her]
  - name: delay2_actions
    task: UR3Reach-v0
    env_kwargs: {action_delay: 2}
    variants: [conther_v1]
    overrides: ["env_wrapper:[{'sb3_conther.ContextWindowWrapper': {'context_len': 6, 'past_actions': True}}]"]
  # The control: TD3+HER (K=0) with the last action in its one token, so that what the window adds
  # is told apart from what the actions add.
  - name: delay2_actions_K0
    task: UR3Reach-v0
    env_kwargs: {action_delay: 2}
    variants: [td3_her]
    overrides: ["env_wrapper:[{'sb3_conther.ContextWindowWrapper': {'context_len': 0, 'past_actions': True}}]"]
  # The Markov control: the joint speeds in the observation. If the window only recovers them, K=0
  # here should match K=6 without them.
  - name: velocities
    task: UR3Reach-v0
    env_kwargs: {include_velocities: true}
    variants: [conther_v1, td3_her]
  # Tighter success radii (FetchReach's 0.05 m, and 0.02 m) than the task's 0.1 m: stopping on a small
  # target may need the speed the arm still carries (a hypothesis these runs do not test).
  - name: radius_0.05
    task: UR3Reach-v0
    env_kwargs: {distance_threshold: 0.05}
    variants: [conther_v1, td3_her]
  - name: radius_0.02
    task: UR3Reach-v0
    env_kwargs: {distance_threshold: 0.02}
    variants: [conther_v1, td3_her]
contrasts:
  - [delay2_actions/conther_v1, delay2/conther_v1]
  - [delay2_actions/conther_v1, delay2/td3_her]
  - [delay2_actions/conther_v1, delay2_actions_K0/td3_her]
  - [delay2_actions_K0/td3_her, delay2/td3_her]
  - [velocities/td3_her, default/conther_v1]
  - [default/conther_v1, velocities/conther_v1]
  # How much more the window pays when its tokens hold the past actions: its gain with them minus without them.
  - name: window x past actions under the delay
    weights:
      delay2_actions/conther_v1: 1
      delay2_actions_K0/td3_her: -1
      delay2/conther_v1: -1
      delay2/td3_her: 1
