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


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is an OSError of a disk (or a quota, or a file size limit) with no room."""
    import errno

    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def os_error_text(exc: OSError, where: str = "") -> str:
    """One line for an OSError of a file the user named: what could not be done to which file, and
    what is accepted. ``where`` names the file when the error does not (a write on an open file of a
    full disk)."""
    import errno

    path = exc.filename or where or "a file"
    reason = exc.strerror or str(exc) or type(exc).__name__
    if is_disk_full(exc):
        return (
            f"cannot write {path}: {reason}: the disk is full (accepted: an output on a disk "
            "with free space)"
        )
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


class NodeDied(PiezoScannerError):
    """A node process of the graph ended by a signal or with an error while the loop ran (`run
    --processes` without ``--respawn``). ``node``: its name; ``how``: 'signal SIGKILL' or 'code
    1' (:func:`exit_text`); ``sample``: the loop's samples collected by then."""

    def __init__(self, node: str, returncode: int, sample: int, total: int):
        self.node, self.returncode, self.how = node, returncode, exit_text(returncode)
        self.sample = sample
        super().__init__(
            f"node {node} ended by {self.how} at sample {sample} of {total} (see its output "
            "above; --respawn starts it again with the same command)"
            if returncode < 0
            else f"node {node} exited with {self.how} at sample {sample} of {total} (see its "
            "output above; --respawn starts it again with the same command)"
        )


def exit_text(returncode: int) -> str:
    """'code 2', or 'signal SIGKILL' for a process ended by a signal (a negative code)."""
    import signal

    if returncode < 0:
        try:
            return f"signal {signal.Signals(-returncode).name}"
        except ValueError:
            return f"signal {-returncode}"
    return f"code {returncode}"


def not_a_file_text(path: str, option: str, accepted: str, ext: str = "") -> str:
    """The line of an input ``path`` that is not a file: a directory (naming the ``ext`` files it
    holds, at most 5), or not there."""
    import os

    if os.path.isdir(path):
        held = sorted(e.name for e in os.scandir(path) if e.is_file() and e.name.endswith(ext))
        if ext and held:
            names = ", ".join(os.path.join(path, n) for n in held[:5])
            more = f" and {len(held) - 5} more" if len(held) > 5 else ""
            return (
                f"parameter '{option}': {path} is a directory, holding {names}{more} "
                f"(accepted: {accepted})"
            )
        return f"parameter '{option}': {path} is a directory (accepted: {accepted})"
    return f"parameter '{option}': {path} not found (accepted: {accepted})"
