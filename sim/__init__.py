"""The simulated experiments: the PyBullet humanoid and the virtual Bioloid."""
from __future__ import annotations

import os
import sys


def _import_pybullet_quietly() -> None:
    """PyBullet writes "pybullet build time: ..." to the C-level stderr when it is first
    imported; every command that imports ``sim`` would show it. Import it once here with
    file descriptor 2 pointed at /dev/null (later imports print nothing)."""
    sys.stderr.flush()
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet  # noqa: F401
    except ImportError:  # an onboard-only install: the modules that need it say so when used
        pass
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


_import_pybullet_quietly()
