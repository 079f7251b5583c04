# The comparison, part 3: an external task nobody here wrote, gymnasium-robotics' FetchReach-v4
# (whose models need mujoco < 3.12: `make setup-fetch`, then run the study with that venv's python):
#
#   .venv-fetch/bin/python -m sb3_conther.study run studies/fetch.yml
#
# CONTHER-v1 against the same agent with a window of one (TD3+HER) and SB3's own TD3 + HerReplayBuffer
# (MultiInputPolicy [256]*3), under the paper's protocol (hyperparams/<variant>.yml, FetchReach-v4):
# 10 epochs of 50 episodes of 50 steps, 40 gradient steps after each episode, 50 validation episodes.
study: fetch
results: docs/results/fetch
# 50 validation episodes per epoch, not the paper's 10: the metric's noise shrinks about 2.2x, for about
# 3 % more wall time (benchmarks/run_overhead.py: 10 episodes are 0.7 % of an epoch).
eval_episodes: 50
groups:
  - task: FetchReach-v4
    epochs: 10
    variants: [conther_v1, td3_her, sb3_td3_her]
    seeds: [0, 1, 2]
