# What in CONTHER's actor loss, mean(alpha * mu(s)^2 - min_j Q_j(s, mu(s))), makes HER learn on UR3Reach-v0.
# Every arm is SB3's MultiInputPolicy MLP [256]*3 (one step, no window) under CONTHER with TD3's delayed
# target updates (tau 0.05) and the reach study's protocol (hyperparams/sb3_td3_her.yml: 25 epochs of 50
# episodes, 40 gradient steps after each, HER future 4, noise 0.2, gamma 0.98), 50 validation episodes per
# epoch, seeds 0-2. With action_l2 0 and actor_q q1 CONTHER is SB3's TD3 exactly.
#
#   1. The split, a 2x2: the action penalty alpha (action_l2, 0 or 1) and the Q the actor maximises
#      (actor_q: TD3's Q_1, or min over the two critics). Two corners are the decomposition's runs.
#   2. The weight: alpha 0.1, 0.3 and 3 with TD3's Q_1 (the penalty alone).
#   3. The mechanism: alpha 0 and 1 with Q_1 on the ideal servo (max_joint_acceleration: null, no 5 rad/s^2
#      ramp on the commanded joint speeds), against the same two arms on the real-arm dynamics.
#
#   python -m sb3_conther.study run studies/actor_loss.yml --workers 2
#   python -m sb3_conther.study report studies/actor_loss.yml --docs docs/results.md
study: actor_loss
results: docs/results/actor_loss
eval_episodes: 50
factors:
  action_l2: ["0", "1"]
  actor_q: [q1, min]
groups:
  # The two corners the decomposition ran: SB3's TD3+HER, and the paper's whole loss on the same MLP.
  - name: alpha0-q1
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    levels: {action_l2: "0", actor_q: q1}
    reuse: docs/results/reach/UR3Reach-v0
  - name: alpha1-min
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    levels: {action_l2: "1", actor_q: min}
    reuse: docs/results/decomposition/mlp-paper-delayed
  # The split's two new corners: each part of the loss alone.
  - name: alpha1-q1
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "1", actor_q: q1}
    overrides: ["action_l2:1.0", "actor_q:'q1'", "target_update:'delayed'"]
  - name: alpha0-min
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "0", actor_q: min}
    overrides: ["action_l2:0.0", "actor_q:'min'", "target_update:'delayed'"]
  # The ideal servo: the commanded joint speed is reached at once.
  - name: ideal-alpha0-q1
    task: UR3Reach-v0
    env_kwargs: {max_joint_acceleration: null}
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "0 (ideal servo)", actor_q: q1}
    overrides: ["action_l2:0.0", "actor_q:'q1'", "target_update:'delayed'"]
  - name: ideal-alpha1-q1
    task: UR3Reach-v0
    env_kwargs: {max_joint_acceleration: null}
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "1 (ideal servo)", actor_q: q1}
    overrides: ["action_l2:1.0", "actor_q:'q1'", "target_update:'delayed'"]
  # The weight of the penalty, with TD3's Q_1.
  - name: alpha0.1-q1
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "0.1", actor_q: q1}
    overrides: ["action_l2:0.1", "actor_q:'q1'", "target_update:'delayed'"]
  - name: alpha0.3-q1
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "0.3", actor_q: q1}
    overrides: ["action_l2:0.3", "actor_q:'q1'", "target_update:'delayed'"]
  - name: alpha3-q1
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {action_l2: "3", actor_q: q1}
    overrides: ["action_l2:3.0", "actor_q:'q1'", "target_update:'delayed'"]
contrasts:
  - [alpha1-q1, alpha0-q1]
  - [alpha0-min, alpha0-q1]
  - [alpha1-min, alpha1-q1]
  - [ideal-alpha1-q1, ideal-alpha0-q1]
  - [ideal-alpha0-q1, alpha0-q1]
  - [ideal-alpha1-q1, alpha1-q1]
