# Ablations of CONTHER-v1 on UR3Reach-v0 with the default (real-arm) dynamics, paper
# budget, seeds 0-2. Each group changes one setting of hyperparams/conther_v1.yml through rl_zoo3's
# --hyperparams (a group's `overrides`); the unchanged CONTHER-v1 is studies/reach.yml's, whose
# settings and seeds these share, reused here as the `default` group, and every group is read against it.
#   python -m sb3_conther.study run studies/ablations.yml --workers 2
#   python -m sb3_conther.study report studies/ablations.yml --docs docs/results.md
study: ablations
results: docs/results/ablations
eval_episodes: 50
groups:
  # CONTHER-v1 unchanged (K=6, future, TrXL-I, per-episode targets): the reach study's runs.
  - name: default
    task: UR3Reach-v0
    variants: [conther_v1]
    reuse: docs/results/reach/UR3Reach-v0
  # HER's "next" goal (the paper's K+2 rule) instead of "future".
  - name: relabel_next
    task: UR3Reach-v0
    variants: [conther_v1]
    overrides: ["replay_buffer_kwargs:dict(n_sampled_goal=4, goal_selection_strategy='next')"]
  # The GTrXL gate (GRU-type, bias 2) instead of TrXL-I's identity connection.
  - name: gru_gate
    task: UR3Reach-v0
    variants: [conther_v1]
    overrides: ["policy_kwargs:dict(concat_last_step=True, net_arch=[256, 256, 256], gated=True)"]
  # TD3's delayed target update instead of Algorithm 1's once per episode.
  - name: target_delayed
    task: UR3Reach-v0
    variants: [conther_v1]
    overrides: ["target_update:'delayed'"]
  # The window's length K (the paper's is 6).
  # K=0 through the wrapper trains exactly as the plain goal Dict (tests/test_conther.py checks it parameter
  # for parameter), which is the reach study's td3_her: its runs are reused, not trained again.
  - name: K0
    task: UR3Reach-v0
    variants: [td3_her]
    reuse: docs/results/reach/UR3Reach-v0
  - name: K2
    task: UR3Reach-v0
    variants: [conther_v1]
    overrides: ["env_wrapper:[{'sb3_conther.ContextWindowWrapper': {'context_len': 2}}]"]
  - name: K4
    task: UR3Reach-v0
    variants: [conther_v1]
    overrides: ["env_wrapper:[{'sb3_conther.ContextWindowWrapper': {'context_len': 4}}]"]
  - name: K8
    task: UR3Reach-v0
    variants: [conther_v1]
    overrides: ["env_wrapper:[{'sb3_conther.ContextWindowWrapper': {'context_len': 8}}]"]
contrasts:
  - [relabel_next/conther_v1, default/conther_v1]
  - [gru_gate/conther_v1, default/conther_v1]
  - [target_delayed/conther_v1, default/conther_v1]
  - [K0/td3_her, default/conther_v1]
  - [K2/conther_v1, default/conther_v1]
  - [K4/conther_v1, default/conther_v1]
  - [K8/conther_v1, default/conther_v1]
