# UR3Circle-v0 past the paper's 20 epochs: both CONTHER-v1 and TD3+HER were still climbing at epoch 20
# (studies/trajectory.yml). 60 epochs of 50 episodes of 100 steps (300,000 env steps), 50 validation
# episodes per epoch, seeds 0-1.
#   python -m sb3_conther.study run studies/circle_long.yml --workers 2
study: circle_long
results: docs/results/circle_long
eval_episodes: 50
groups:
  - task: UR3Circle-v0
    epochs: 60
    variants: [conther_v1, td3_her]
    seeds: [0, 1]
