"""The one error type a user can cause. The CLI prints its message on one line and exits 2."""


class VlmAgentError(Exception):
    """A mistake in the user's input (bad env name, missing checkpoint, offline hub, ...)."""
