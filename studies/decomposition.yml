# What makes the agent strong on UR3Reach-v0 (real-arm dynamics), with no window: the network, the actor
# loss and the target updates apart, then LayerNorm in SB3's MLP and frame stacking under it.
#
# The full 2x2x2 factorial on a window of one:
#   network:    SB3's MultiInputPolicy MLP [256]*3 (reads observation, achieved and desired goal), or the
#               transformer on one token (input projection, one TrXL-I block, the raw token concatenated
#               before the [256]*3 head; reads observation and desired goal);
#   actor_loss: TD3's -mean(Q_1), or the paper's mean(alpha mu^2 - min_j Q_j) with alpha 1;
#   targets:    TD3's polyak step after every delayed actor step (20 per episode), or one per episode
#               after its 40 gradient steps (Algorithm 1); tau 0.05 in both.
# Every other setting is the reach study's (hyperparams/td3_her.yml and sb3_td3_her.yml differ in these
# three only). Two corners are the reach study's runs, reused: sb3_td3_her (mlp, td3, delayed) and
# td3_her (transformer, paper, episode); CONTHER-v1 is reused for the frame-stacking contrast.
# Paper budget: 25 epochs of 50 episodes, 50 validation episodes per epoch, seeds 0-2.
#   python -m sb3_conther.study run studies/decomposition.yml --workers 2
#   python -m sb3_conther.study report studies/decomposition.yml --docs docs/results.md
study: decomposition
results: docs/results/decomposition
eval_episodes: 50
factors:
  network: [mlp, transformer]
  actor_loss: [td3, paper]
  targets: [delayed, episode]
groups:
  # The two corners the reach study ran (SB3's TD3+HER, and CONTHER's agent on a window of one).
  - name: mlp-td3-delayed
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    levels: {network: mlp, actor_loss: td3, targets: delayed}
    reuse: docs/results/reach/UR3Reach-v0
  - name: transformer-paper-episode
    task: UR3Reach-v0
    variants: [td3_her]
    levels: {network: transformer, actor_loss: paper, targets: episode}
    reuse: docs/results/reach/UR3Reach-v0
  # The six new corners. CONTHER with action_l2 0, actor_q q1 and delayed targets is SB3's TD3 exactly.
  - name: mlp-td3-episode
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {network: mlp, actor_loss: td3, targets: episode}
    overrides: ["action_l2:0.0", "actor_q:'q1'", "target_update:'episode'"]
  - name: mlp-paper-delayed
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {network: mlp, actor_loss: paper, targets: delayed}
    overrides: ["action_l2:1.0", "actor_q:'min'", "target_update:'delayed'"]
  - name: mlp-paper-episode
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {network: mlp, actor_loss: paper, targets: episode}
    overrides: ["action_l2:1.0", "actor_q:'min'", "target_update:'episode'"]
  - name: transformer-td3-delayed
    task: UR3Reach-v0
    variants: [td3_her]
    levels: {network: transformer, actor_loss: td3, targets: delayed}
    overrides: ["action_l2:0.0", "actor_q:'q1'", "target_update:'delayed'"]
  - name: transformer-td3-episode
    task: UR3Reach-v0
    variants: [td3_her]
    levels: {network: transformer, actor_loss: td3, targets: episode}
    overrides: ["action_l2:0.0", "actor_q:'q1'", "target_update:'episode'"]
  - name: transformer-paper-delayed
    task: UR3Reach-v0
    variants: [td3_her]
    levels: {network: transformer, actor_loss: paper, targets: delayed}
    overrides: ["action_l2:1.0", "actor_q:'min'", "target_update:'delayed'"]
  # SB3's MLP with a LayerNorm after each hidden layer ("ContextMlpPolicy", layer_norm=True), with TD3's
  # loss and targets, and with the paper's loss and per-episode targets.
  - name: mlp_ln-td3-delayed
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: td3
    levels: {network: mlp_ln, actor_loss: td3, targets: delayed}
    overrides: ["policy:'ContextMlpPolicy'", "policy_kwargs:dict(net_arch=[256, 256, 256], layer_norm=True)"]
  - name: mlp_ln-paper-episode
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {network: mlp_ln, actor_loss: paper, targets: episode}
    overrides:
      - "policy:'ContextMlpPolicy'"
      - "policy_kwargs:dict(net_arch=[256, 256, 256], layer_norm=True)"
      - "action_l2:1.0"
      - "actor_q:'min'"
      - "target_update:'episode'"
  # Seed 0 put the paper's loss with delayed targets first among the eight corners: LayerNorm there too.
  - name: mlp_ln-paper-delayed
    task: UR3Reach-v0
    variants: [sb3_td3_her]
    algo: conther
    levels: {network: mlp_ln, actor_loss: paper, targets: delayed}
    overrides:
      - "policy:'ContextMlpPolicy'"
      - "policy_kwargs:dict(net_arch=[256, 256, 256], layer_norm=True)"
      - "action_l2:1.0"
      - "actor_q:'min'"
      - "target_update:'delayed'"
  # Frame stacking: the same MLP over the flattened K=6 window (CONTHER-v1's env wrapper and
  # ContextHerReplayBuffer, which relabels every goal of the window), the paper's loss, per-episode targets.
  - name: mlp_stack6-paper-episode
    task: UR3Reach-v0
    variants: [conther_v1]
    levels: {network: mlp_stack6, actor_loss: paper, targets: episode}
    overrides: ["policy:'ContextMlpPolicy'", "policy_kwargs:dict(net_arch=[256, 256, 256])"]
  # CONTHER-v1 (K=6), reused from the reach study.
  - name: conther_v1
    task: UR3Reach-v0
    variants: [conther_v1]
    levels: {network: transformer_k6, actor_loss: paper, targets: episode}
    reuse: docs/results/reach/UR3Reach-v0
contrasts:
  - [mlp_ln-td3-delayed, mlp-td3-delayed]
  - [mlp_ln-paper-episode, mlp-paper-episode]
  - [mlp_ln-paper-delayed, mlp-paper-delayed]
  - [transformer-paper-episode, mlp_ln-paper-episode]
  - [mlp_stack6-paper-episode, mlp-paper-episode]
  - [conther_v1, transformer-paper-episode]
  - [conther_v1, mlp_stack6-paper-episode]
  # SB3's MLP under the paper's loss with delayed targets, against CONTHER-v1 on its K=6 window.
  - [mlp-paper-delayed, conther_v1]
  # The network's effect under the paper's loss alone, over its two target schedules.
  - name: transformer minus MLP under the paper's loss
    weights:
      transformer-paper-delayed: 0.5
      transformer-paper-episode: 0.5
      mlp-paper-delayed: -0.5
      mlp-paper-episode: -0.5
