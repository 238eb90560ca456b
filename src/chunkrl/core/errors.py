"""Exceptions with one actionable line each. The CLI prints `str(err)` and exits non-zero."""


class ChunkRLError(Exception):
    """Base class: anything a user can fix by changing an input."""


class ConfigError(ChunkRLError, ValueError):
    """An invalid configuration value (the message names the field)."""


class EnvError(ChunkRLError, ValueError):
    """An unknown environment name or an observation/action mismatch."""


class DatasetError(ChunkRLError, OSError):
    """A dataset file that is missing, corrupt, or not in the expected layout."""


class CheckpointError(ChunkRLError, OSError):
    """A checkpoint that is missing, corrupt, or incompatible with the environment."""


class TrainingError(ChunkRLError, RuntimeError):
    """A run that cannot go on (e.g. a non-finite loss); its last good checkpoint is kept."""


class NonFiniteError(TrainingError):
    """A NaN/inf where it is found (a policy's output); a trainer's lifecycle turns it into
    the TrainingError that stops the run and names its last good checkpoint."""


class WorkerDiedError(EnvError):
    """A worker process (envs, or a collect's jobs) died (killed, crashed); a run stops with
    its checkpoint kept."""
