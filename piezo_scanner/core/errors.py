"""Errors of piezo_scanner: each names the parameter or constraint at fault."""


class PiezoScannerError(ValueError):
    """Base class: a bad parameter, input or request (a user error, not a bug)."""


class ConfigError(PiezoScannerError):
    """A configuration value is missing, of the wrong type, or out of range."""

    def __init__(self, name: str, problem: str, accepted: str = ""):
        self.name = name
        self.problem = problem
        self.accepted = accepted
        msg = f"parameter '{name}': {problem}"
        if accepted:
            msg += f" (accepted: {accepted})"
        super().__init__(msg)


def refuse(name: str, value, accepted: str):
    """Raise the ConfigError of ``value`` refused for parameter ``name``: "parameter 'name':
    value (accepted: ...)"."""
    raise ConfigError(name, repr(value), accepted)


class InfeasibleDesign(PiezoScannerError):
    """A pole request that violates the PVPF constraints (39)-(42), or that PPF cannot reach."""

    def __init__(self, constraint: str, request: str, detail: str):
        self.constraint = constraint
        self.request = request
        super().__init__(
            f"constraint {constraint} violated by the pole request {request}: {detail}"
        )


def os_error_text(exc: OSError, where: str = "") -> str:
    """One line for an OSError of a file the user named: what could not be done to which file, and
    what is accepted. ``where`` names the file when the error does not (a write on an open file of a
    full disk)."""
    import errno

    path = exc.filename or where or "a file"
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return f"cannot write {path}: {reason} (accepted: an output on a disk with free space)"
    if exc.errno == errno.EROFS:
        return f"cannot write {path}: {reason} (accepted: an output on a writable file system)"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return (
            f"cannot access {path}: {reason} "
            "(accepted: an output in a writable directory, a readable input)"
        )
    if exc.errno == errno.ENOENT:
        return (
            f"{path}: {reason} (accepted: an existing file, or an output in an existing directory)"
        )
    return f"{path}: {reason}"
