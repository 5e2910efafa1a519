"""What every run log starts with, and where it goes (SPEC §6).

The header holds the complete configuration, the BF set digest, the seed, the package
versions and the host, so a run can be reproduced from its log alone.
"""
from __future__ import annotations

import platform
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from onboard.agent import Agent
from onboard.formats import LogWriter

_PACKAGES = ("dcob-bundle", "numpy", "numba", "msgpack", "pyserial", "dynamixel-sdk")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def open_run_log(log_dir: Path, name: str, agent: Agent, *, checkpoint: bool = False, **extra: Any) -> LogWriter:
    """A new log ``<log_dir>/<name>-<UTC time>.msgpack`` whose header describes ``agent``;
    with ``checkpoint``, the fresh agent's checkpoint is its first record, so the log can be
    resumed from the moment it exists."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path = Path(log_dir) / f"{name}-{stamp}.msgpack"
    serial = 1
    while path.exists():  # two runs started within the same second
        path = Path(log_dir) / f"{name}-{stamp}-{serial}.msgpack"
        serial += 1
    header = {
        "agent_config": agent.config.to_dict(),
        "bfset_digest": agent.bfset.digest,
        "bfset": agent.bfset.to_payload(),
        "seed": agent.config.seed,
        "packages": package_versions(),
        "host": platform.node(),
        "started_utc": stamp,
        **extra,
    }
    first = [("checkpoint", {"episode": agent.episode, "agent": agent.state_dict()})] if checkpoint else []
    return LogWriter(path, header, first_records=first)
