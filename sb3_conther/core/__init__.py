"""The core: goal spaces and context windows, the wrapper, the replay buffer, the transformer layers,
the critics and the policies. It imports no tooling (zoo, studies) and no simulator."""
