"""PyBullet, imported once for the whole project without the build-time banner it prints on stderr.

``from world.bullet import pb`` instead of ``import pybullet as pb``: the banner (``pybullet build time: ...``)
is written by the extension's C code when it loads, so file descriptor 2 is pointed at the null device for
the import alone and restored at once; anything PyBullet writes later reaches stderr as usual.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType


def _import_quietly() -> ModuleType:
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 to redirect: nothing to hide it from
        import pybullet

        return pybullet
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


pb = _import_quietly()

__all__ = ["pb"]
