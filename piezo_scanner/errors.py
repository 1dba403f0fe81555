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
    """Raise the ConfigError of ``value`` refused for parameter ``name``: "parameter 'name': value (accepted: ...)"."""
    raise ConfigError(name, repr(value), accepted)


class InfeasibleDesign(PiezoScannerError):
    """A pole request that violates the PVPF constraints (39)-(42), or that PPF cannot reach."""

    def __init__(self, constraint: str, request: str, detail: str):
        self.constraint = constraint
        self.request = request
        super().__init__(f"constraint {constraint} violated by the pole request {request}: {detail}")
