# Does the action penalty make SB3's TD3+HER learn FetchPush? gymnasium-robotics' FetchPush-v4 (its models need
# mujoco < 3.12: `make setup-fetch`, then run the study with that venv's python):
#
#   .venv-fetch/bin/python -m sb3_conther.study run studies/fetch_push.yml --only 'pilot/*'
#
# Every arm: the paper's epoch protocol (epochs of 50 episodes of 50 steps, 40 gradient steps of batch 256
# after each episode), 20 validation episodes per epoch, up to 400 epochs (1M env steps). Probes at this
# protocol without normalisation stayed at the base rate for 30 epochs; the one change towards OpenAI
# Baselines' HER protocol (Andrychowicz et al. 2017, her/experiment/config.py), which learns FetchPush, is
# its normalisation of observations and goals by running mean and variance, clipped to +-5 (rl_zoo3's
# `normalize`, VecNormalize; rewards stay raw).
#
# 1. The pilot, 1 seed: SB3's MultiInputPolicy MLP [256]*3 under CONTHER's whole actor loss (action_l2 1,
#    min over the critics), TD3's delayed target updates. Its curve sets the budget of the arms after it.
study: fetch_push
results: docs/results/fetch_push
eval_episodes: 20
epochs: 400
# Every run stops early once its final-step success has held >= 0.9 for 5 epochs in a row.
stop_when_solved: 5
solved_success: 0.9
groups:
  - name: pilot
    task: FetchPush-v4
    variants: [sb3_td3_her]
    algo: conther
    seeds: [0]
    overrides:
      - "action_l2:1.0"
      - "actor_q:'min'"
      - "target_update:'delayed'"
      - "normalize:\"dict(norm_obs=True, norm_reward=False, clip_obs=5.0)\""
