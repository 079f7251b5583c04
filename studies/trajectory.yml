# The comparison, part 2: the moving target whose path the history reveals (UR3Circle-v0 first,
# then UR3Sinusoid-v0 and UR3Spiral-v0), CONTHER-v1 against the same agent on a window of one
# (TD3+HER), at the paper's budget of 20 epochs, seeds 0-2.
study: trajectory
results: docs/results/trajectory
# 50 validation episodes per epoch, not the paper's 10: the metric's noise shrinks about 2.2x, for about
# 3 % more wall time (benchmarks/run_overhead.py: 10 episodes are 0.7 % of an epoch).
eval_episodes: 50
groups:
  - task: UR3Circle-v0
    variants: [conther_v1, td3_her]
    seeds: [0, 1, 2]
  - task: UR3Sinusoid-v0
    variants: [conther_v1, td3_her]
    seeds: [0, 1, 2]
  - task: UR3Spiral-v0
    variants: [conther_v1, td3_her]
    seeds: [0, 1, 2]
