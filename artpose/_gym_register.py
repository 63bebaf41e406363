"""Registration of artpose's gymnasium environment, ``artpose/Registration-v0``, without importing
gymnasium: :func:`install` (called by ``import artpose``) registers it at once when gymnasium is
already imported, else the moment gymnasium is (a finder on ``sys.meta_path`` wraps gymnasium's
loader). ``gymnasium.make`` then imports artpose.mdp through the entry point string.
``import artpose`` stays free of gymnasium and numpy, so ``artpose --help`` stays fast.
"""
from __future__ import annotations

import importlib.util
import sys

ENV_ID = "artpose/Registration-v0"  # artpose.mdp.ENV_ID
ENTRY_POINT = "artpose.mdp:RegistrationEnv"


def register_env() -> None:
    """Register ``ENV_ID`` with gymnasium (once; an existing registration is left as it is)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT)


# plain classes with the protocol's methods (importlib.abc would slow ``import artpose`` down)
class _RegisteringLoader:
    """gymnasium's own loader, followed by :func:`register_env` once the package has run."""

    def __init__(self, loader) -> None:
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        self._loader.exec_module(module)
        register_env()

    def __getattr__(self, name: str):  # resources, get_code, ...: the wrapped loader's
        return getattr(self._loader, name)


class _GymnasiumFinder:
    """Finds gymnasium through the other finders and hands it a registering loader. It stays on
    ``sys.meta_path``: a probe (``importlib.util.find_spec``) that loads nothing registers nothing,
    and the import after it is seen too."""

    def __init__(self) -> None:
        self._finding = False

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium" or self._finding:
            return None
        self._finding = True  # the search below goes through sys.meta_path, this finder included
        try:
            spec = importlib.util.find_spec(name)
        finally:
            self._finding = False
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisteringLoader(spec.loader)
        return spec


def install() -> None:
    """Register now if gymnasium is imported, else when it is."""
    if "gymnasium" in sys.modules:
        register_env()
    elif not any(isinstance(finder, _GymnasiumFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, _GymnasiumFinder())
