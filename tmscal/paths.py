"""Where things live: the repo root (shipped recipes and datasets) and the dataset store."""

from __future__ import annotations

import os
from pathlib import Path

STORE_ENV = "TMSCAL_STORE"


def repo_root() -> Path:
    """The directory holding the shipped ``recipes/``, ``datasets/`` and ``data/real/``.

    For a source checkout or an editable install that is the package's parent directory; for
    a wheel, the package's ``_shipped/`` folder (``setup.py`` copies them there).
    """
    package = Path(__file__).resolve().parent
    installed = package / "_shipped"
    return installed if installed.is_dir() and not (package.parent / "recipes").is_dir() else package.parent


def shipped_datasets() -> Path:
    """The store of the datasets shipped with tmscal."""
    return repo_root() / "datasets"


def shipped_recipes() -> Path:
    """The directory of the shipped recipes."""
    return repo_root() / "recipes"


def store_root(store: str | os.PathLike | None = None) -> Path:
    """The dataset store: ``store`` if given, else ``$TMSCAL_STORE``, else ``./datasets``."""
    if store is not None:
        return Path(store)
    env = os.environ.get(STORE_ENV)
    if env:
        return Path(env)
    return Path.cwd() / "datasets"


NAME_MAX = 100
_NAME_CHARS = frozenset("_-.+")


def check_name(name, what: str = "name") -> str:
    """``name`` if it may become one directory name, else :class:`~tmscal.errors.ConfigError`.

    The one rule for every name that becomes a path (dataset names, run names, recipe stems):
    1 to :data:`NAME_MAX` characters, a letter or digit first (any script), then letters,
    digits, ``_``, ``-``, ``.`` or ``+``. So no ``/``, no ``..``, nothing hidden, no spaces or
    control characters.
    """
    from tmscal.errors import ConfigError

    text = name if isinstance(name, str) else ""
    ok = (
        0 < len(text) <= NAME_MAX
        and text[0].isalnum()
        and all(c.isalnum() or c in _NAME_CHARS for c in text)
        and text.isprintable()
    )
    if not ok:
        shown = repr(name) if len(repr(name)) <= 80 else repr(name)[:77] + "..."
        raise ConfigError(
            f"{what} {shown} is not allowed: use 1 to {NAME_MAX} letters, digits, '_', '-', '.' or '+', "
            f"starting with a letter or digit"
        )
    return text
