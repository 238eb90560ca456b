"""chunkrl: action-chunked robot policies — behaviour cloning, chunked PPO, inference-time steering."""

__version__ = "0.1.0"
