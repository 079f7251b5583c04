# The comparison, part 1: does the context help on point reaching with the real arm's joint
# dynamics (UR3Reach-v0 defaults: speedj-like ramps at 5 rad/s^2)? The paper's five variants plus what
# an SB3 user would otherwise pick (SB3's TD3 + HerReplayBuffer, MultiInputPolicy [256]*3, TD3's loss),
# at the paper's budget (25 epochs of 50 episodes, 40 gradient steps after each; 50 validation
# episodes per epoch), seeds 0-2, queued seed by seed in this order. Resume or continue: python -m sb3_conther.study run studies/reach.yml
study: reach
results: docs/results/reach
# 50 validation episodes per epoch, not the paper's 10: the metric's noise shrinks about 2.2x, for about
# 3 % more wall time (benchmarks/run_overhead.py: 10 episodes are 0.7 % of an epoch).
eval_episodes: 50
groups:
  - task: UR3Reach-v0
    variants: [conther_v1, td3_her, sb3_td3_her, conther_v0, td3_context, td3]
    seeds: [0, 1, 2]
