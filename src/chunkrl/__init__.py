"""chunkrl: action-chunked robot policies — behaviour cloning, chunked PPO, inference-time steering."""

__version__ = "0.1.0"

# registers the suites and their gymnasium ids: gymnasium.make("chunkrl/metaworld-push-v3")
from chunkrl import envs as _envs  # noqa: E402, F401
