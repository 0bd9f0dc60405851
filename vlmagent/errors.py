"""The one error type a user can cause. The CLI prints its message on one line and exits 2."""


class VlmAgentError(Exception):
    """A mistake in the user's input (bad env name, missing checkpoint, offline hub, ...)."""


class RunInUse(VlmAgentError):
    """A run folder whose lock another live process holds (it is training there)."""


def first_line(exc: BaseException) -> str:
    """An exception's message cut to its first line (its type's name when it has none), for
    a one-line :class:`VlmAgentError` about a file the user gave."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
