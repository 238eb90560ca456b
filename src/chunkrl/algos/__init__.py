"""Training algorithms: behaviour cloning (later: chunk/action-level PPO with self-BC)."""

from chunkrl.algos.bc import BCConfig, bc_loss, train_bc

__all__ = ["BCConfig", "bc_loss", "train_bc"]
