"""User-facing errors: each carries one clear line; the CLI prints it and exits non-zero."""


class VismpcError(Exception):
    """Base class of every error a user can cause (bad path, bad option, bad file)."""


class ConfigError(VismpcError):
    """A bad option value, unknown name or inconsistent configuration."""


class DatasetError(VismpcError):
    """A dataset that is missing, corrupt, truncated, foreign or of the wrong schema."""


class CheckpointError(VismpcError):
    """A checkpoint that is missing, corrupt or of the wrong schema."""


class PlanningError(VismpcError):
    """A planner could not produce a plan (e.g. every sample had a NaN or infinite cost)."""


class TrainingError(VismpcError):
    """Training cannot go on (e.g. the loss became NaN or infinite)."""


class VismpcWarning(UserWarning):
    """Something a user should know that does not stop the work (e.g. images far larger than the
    models use); the CLI prints it as one line, `vismpc: warning: ...`."""


class WriteError(VismpcError):
    """A file could not be written (a full disk, no permission, a read-only folder): names the file;
    nothing half-written is left there and files written before are untouched."""
