"""The paper's epoch protocol: the validating, checkpointing callback and the checkpoints it writes."""
