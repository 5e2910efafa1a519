"""The agent's numba kernels are compiled (or loaded from numba's cache) once, before any test:
on a fresh clone the first compile takes about 15 s and announces itself on stderr, which a test
of a command's one-line error must not see."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    from onboard import kernels

    kernels.warm_up()
