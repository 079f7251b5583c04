# A learning check: CONTHER-v1 (K=6) against the same agent with a window of one (TD3+HER) on
# UR3Reach-v0 with the default real-arm dynamics; seed 0, 8 epochs.
study: dynamics_check
results: docs/results/dynamics_check
epochs: 8
groups:
  - task: UR3Reach-v0
    variants: [conther_v1, td3_her]
    seeds: [0]
