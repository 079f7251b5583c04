# A learning check: TQC with the context policy (hyperparams/tqc_context.yml) against TQC + HER
# with MultiInputPolicy (hyperparams/sb3_tqc_her.yml), set alike in everything but the policy and the
# buffer. UR3Reach-v0 (default dynamics) at the paper's budget; FetchReach-v4 at rl_zoo3's (20,000
# steps of one gradient step each, read as 8 epochs of 50 episodes), which needs mujoco < 3.12:
#
#   .venv-fetch/bin/python -m sb3_conther.study run studies/tqc.yml
study: tqc
results: docs/results/tqc
# 50 validation episodes per epoch, not the paper's 10: the metric's noise shrinks about 2.2x, for about
# 3 % more wall time (benchmarks/run_overhead.py: 10 episodes are 0.7 % of an epoch).
eval_episodes: 50
groups:
  # FetchReach first: its runs are short (20,000 gradient steps on [64, 64] heads).
  - task: FetchReach-v4
    epochs: 8
    variants: [tqc_context, sb3_tqc_her]
    seeds: [0, 1, 2]
  - task: UR3Reach-v0
    variants: [tqc_context, sb3_tqc_her]
    seeds: [0, 1, 2]
