"""Which network addresses only this machine reaches (plain http is accepted for those alone)."""

from __future__ import annotations

import ipaddress


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and loopback IP literals (127.0.0.0/8, ``::1``, with or without
    brackets). Names under ``.localhost`` are not: without a local resolver for them they go to DNS,
    whose answer a machine on the network can give."""
    h = host.strip().strip("[]").lower().rstrip(".")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        return False
