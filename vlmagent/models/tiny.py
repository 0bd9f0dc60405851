"""Deprecated: the tiny-model builders live in :mod:`vlmagent.testing.tiny`; import them
from there. This module only re-exports them for older imports."""

from vlmagent.testing.tiny import *  # noqa: F403
from vlmagent.testing.tiny import __all__  # noqa: F401
