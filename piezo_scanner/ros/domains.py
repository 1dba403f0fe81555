"""A ROS domain of this process's own on this host, for test suites and benchmarks that run
beside other graphs (another checkout's CI, a developer's graph, a second suite).

A domain is claimed by an exclusive ``flock`` on a file named after it in the temporary
directory, held until the process ends: two claimants never get the same domain, and a claim
dies with its process (a killed suite leaves nothing to clean up). Graphs started by hand are
not claimants; they keep to domains outside the claimed range, e.g. 150 and above.
"""

import fcntl
import os
import tempfile

# Domain IDs 1-100 and 101-140: Fast DDS maps domain d to UDP ports 7400 + 250 d + ..., which
# stay valid up to d = 232.
FIRST_DOMAIN = 1
LAST_DOMAIN = 140

_held: dict[int, int] = {}  # domain -> the open, locked file descriptor


def claim_domain(first: int = FIRST_DOMAIN, last: int = LAST_DOMAIN) -> int:
    """The lowest domain in [first, last] that no other live process has claimed, claimed for
    the life of this process. Raises RuntimeError naming the range if every one is taken."""
    for domain in range(first, last + 1):
        if domain in _held:
            continue
        path = os.path.join(tempfile.gettempdir(), f"piezo_scanner-ros-domain-{domain}.lock")
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held[domain] = fd
        return domain
    raise RuntimeError(f"every ROS domain in {first}-{last} is claimed by another process")


def own_domain() -> int:
    """Set ROS_DOMAIN_ID to a claimed domain unless the caller chose one, and keep discovery on
    this host unless the caller chose otherwise. Returns the domain in use."""
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(claim_domain())
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return int(os.environ["ROS_DOMAIN_ID"])


# Fast DDS's highest domain with the default port base: its ports 7400 + 250 d + 11 stay below 65536
MAX_DOMAIN = 232


def check_domain_id(value: str | None) -> int:
    """The ROS domain that ``ROS_DOMAIN_ID`` (``value``; unset or empty: 0) names, or a
    ConfigError naming the variable and the accepted range (where Fast DDS would refuse with a
    port error of its own)."""
    from piezo_scanner.core.errors import ConfigError

    text = (value or "").strip()
    if not text:
        return 0
    try:
        domain = int(text)
    except ValueError:
        domain = None
    if domain is None or not 0 <= domain <= MAX_DOMAIN:
        raise ConfigError(
            "ROS_DOMAIN_ID", repr(value), f"an integer in [0, {MAX_DOMAIN}] (Fast DDS's ports)"
        )
    return domain
