"""Which extra of pyproject.toml brings each optional library, and the one line that names it.

The robot's install (``pip install .``, no extras) has python-can, cantools, numpy, pyserial,
tomli and tomlkit; every other library is imported where it is used, and a command that reaches one that is
missing says which extra to install (``twip gains: error: needs python-control: pip install
'twip[tools]'``, exit 2) instead of a traceback. :mod:`tools.cli` turns a ``ModuleNotFoundError``
for a module of :data:`OPTIONAL` into that line; :func:`require` does it where a command wants to
check first. ``tests/test_cli_plain.py`` holds the table to pyproject.toml.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import UsageError

#: top-level module -> (its name as its users know it, the distribution pyproject.toml lists, the
#: extra that lists it). scipy comes with python-control (its dependency, not listed itself).
OPTIONAL: dict[str, tuple[str, str, str]] = {
    "control": ("python-control", "control", "tools"),
    "scipy": ("scipy (python-control's)", "control", "tools"),
    "matplotlib": ("matplotlib", "matplotlib", "tools"),
    "tqdm": ("tqdm", "tqdm", "tools"),
    "mcap": ("mcap", "mcap", "tools"),
    "foxglove": ("foxglove-sdk", "foxglove-sdk", "tools"),
    "numba": ("numba", "numba", "sim"),
    "llvmlite": ("numba", "numba", "sim"),
    "mujoco": ("mujoco", "mujoco", "sim"),
    "ray": ("ray", "ray", "ray"),
    "websockets": ("websockets", "websockets", "test"),
    "evdev": ("evdev", "evdev", "host"),
}


class MissingExtra(UsageError, ImportError):
    """An optional library this command needs is not installed: one line naming its extra (exit 2).

    Also an ``ImportError`` (``name``: the module), so code that already catches the import's failure
    (``firmware_py.config`` for ``design = "lqr"``) catches this too."""

    def __init__(self, module: str) -> None:
        label, _dist, extra = OPTIONAL[module]
        self.extra = extra
        super().__init__(f"needs {label}: pip install 'twip[{extra}]'")
        self.name = module


def missing_extra(exc: BaseException) -> MissingExtra | None:
    """The :class:`MissingExtra` for ``exc`` when it is a ``ModuleNotFoundError`` of an optional
    library (:data:`OPTIONAL`), else None (a missing module of the project or of the plain install
    is a bug, not a missing extra)."""
    if not isinstance(exc, ModuleNotFoundError) or not exc.name:
        return None
    top = exc.name.split(".")[0]
    return MissingExtra(top) if top in OPTIONAL else None


def require(module: str) -> ModuleType:
    """``importlib.import_module(module)``, or :class:`MissingExtra` naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        err = missing_extra(exc)
        if err is None:
            raise
        raise err from None
