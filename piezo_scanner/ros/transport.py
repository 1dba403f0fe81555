"""Which Fast DDS profile the nodes start with: the transport between processes (docs/protocol.md,
*Transports*).

Fast DDS reads its default profile file when a process makes its first participant, so the choice
is made by environment variables before ``rclpy.init`` (children inherit them):

* ``default``: ``config/fastdds_profile.xml``. Between processes on one host the messages go
  through Fast DDS's shared-memory transport, each copied into and out of a shared segment.
* ``data_sharing``: ``config/fastdds_data_sharing.xml`` with ``RMW_FASTRTPS_USE_QOS_FROM_XML=1``.
  A writer hands its readers on the same host each sample in a shared pool of its own (Fast DDS's
  data-sharing delivery); readers that do not allow it still get the transport.

``PIEZO_SCANNER_TRANSPORT`` names the choice (``default`` when unset); ``run --transport`` sets it
for the run and its node processes. A profile file the user set (``FASTRTPS_DEFAULT_PROFILES_FILE``
naming a file that is not one of the package's) wins over both.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

from piezo_scanner.core.config import PACKAGE_CONFIG_DIR
from piezo_scanner.core.errors import ConfigError

TRANSPORT_ENV = "PIEZO_SCANNER_TRANSPORT"
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
QOS_FROM_XML_ENV = "RMW_FASTRTPS_USE_QOS_FROM_XML"
PROFILES = {"default": "fastdds_profile.xml", "data_sharing": "fastdds_data_sharing.xml"}


def profile_path(name: str) -> str:
    """The package's profile file of transport ``name``."""
    return os.path.join(PACKAGE_CONFIG_DIR, PROFILES[name])


def check_transport(name: str, where: str = TRANSPORT_ENV) -> str:
    """``name`` if it is a transport, else a ConfigError naming ``where`` and the accepted ones."""
    if name not in PROFILES:
        raise ConfigError(where, f"{name!r} is not a transport", ", ".join(PROFILES))
    return name


def transport_variables(name: str, env: MutableMapping[str, str]) -> dict[str, str | None]:
    """The environment variables (None: unset) that give a process with environment ``env`` the
    profile of transport ``name``: nothing when ``env`` names a profile file of the user's own."""
    check_transport(name)
    current = env.get(PROFILE_ENV)
    if current and current not in {profile_path(n) for n in PROFILES}:
        return {}
    out: dict[str, str | None] = {PROFILE_ENV: profile_path(name)}
    if name == "data_sharing":
        out[QOS_FROM_XML_ENV] = "1"
    elif current == profile_path("data_sharing"):
        out[QOS_FROM_XML_ENV] = None  # set with the data-sharing profile: gone with it
    return out


def select_transport(name: str | None = None, env: MutableMapping[str, str] | None = None) -> str:
    """Set ``env`` (this process's environment) for transport ``name`` (default: what
    PIEZO_SCANNER_TRANSPORT names, else ``default``), and name it in PIEZO_SCANNER_TRANSPORT for
    the processes this one starts. A ConfigError for a name that is not a transport."""
    env = os.environ if env is None else env
    name = check_transport((env.get(TRANSPORT_ENV) or "default") if name is None else name)
    for key, value in transport_variables(name, env).items():
        if value is None:
            env.pop(key, None)
        elif os.path.exists(value) or key != PROFILE_ENV:
            env[key] = value
    env[TRANSPORT_ENV] = name
    return name


def transport_in_use(env: MutableMapping[str, str] | None = None) -> str:
    """The transport the environment selects; ``user profile`` when a profile file of the
    user's own wins."""
    env = os.environ if env is None else env
    current = env.get(PROFILE_ENV)
    for name in PROFILES:
        if current == profile_path(name):
            return name
    return "user profile" if current else "default"
