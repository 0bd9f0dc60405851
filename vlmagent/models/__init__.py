"""Model loading (hub id / local dir), families, LoRA, quantization.

(The tiny random models of tests and benchmarks are in :mod:`vlmagent.testing.tiny`.)

Kept import-light (the CLI imports it): everything is re-exported lazily. (The VLM
agent's ``--dry-run`` report, which builds on these, is
:func:`vlmagent.agents.dry_run.dry_run_report`: the agent imports the models, not the other
way round.)
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "LoadedModel": "vlmagent.models.loading",
    "load_model": "vlmagent.models.loading",
    "load_config": "vlmagent.models.loading",
    "resolve_model_path": "vlmagent.models.loading",
    "Family": "vlmagent.models.families",
    "FAMILIES": "vlmagent.models.families",
    "family_for_model_type": "vlmagent.models.families",
}

__all__ = [*_EXPORTS]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'vlmagent.models' has no attribute {name!r}")
