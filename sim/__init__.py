"""The simulated experiments: the PyBullet humanoid and the virtual Bioloid.

PyBullet writes "pybullet build time: ..." to the C-level stderr when its extension module
is loaded, so every command that simulates would show it. The first ``import pybullet``
after ``sim`` is imported loads the module with file descriptor 2 pointed at /dev/null.
The import itself stays where it is needed: ``sim``'s option parsing loads no PyBullet.
"""
from __future__ import annotations

import contextlib
import ctypes
import importlib.abc
import importlib.machinery
import os
import sys


@contextlib.contextmanager
def c_output_silenced(fd: int):
    """Keep what C code writes to file descriptor ``fd`` (1: stdout, 2: stderr) out of the
    caller's output, C stdio's buffers included (they are not flushed when fd is no terminal)."""
    (sys.stdout if fd == 1 else sys.stderr).flush()
    saved, devnull = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, loader: importlib.abc.Loader) -> None:
        self.loader = loader

    def create_module(self, spec):
        with c_output_silenced(2):  # an extension module runs its initialisation (the banner) here
            return self.loader.create_module(spec)

    def exec_module(self, module) -> None:
        with c_output_silenced(2):
            self.loader.exec_module(module)


class _QuietPyBulletFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name != "pybullet":
            return None
        sys.meta_path.remove(self)  # once: later imports find the loaded module
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


if "pybullet" not in sys.modules and not any(isinstance(f, _QuietPyBulletFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _QuietPyBulletFinder())
