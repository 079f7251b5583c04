# A check: the five variants after the relabelling fixes, on 0.1.0's ideal servo
# (max_joint_acceleration: null), so that only the fixes differ from the 0.1.0 table
# (docs/compare_reach_seed0.md); seed 0, the paper's budget of 25 epochs.
study: relabel_fix
results: docs/results/relabel_fix
groups:
  - task: UR3Reach-v0
    variants: [conther_v1, conther_v0, td3_context, td3_her, td3]
    seeds: [0]
    env_kwargs:
      max_joint_acceleration: null
