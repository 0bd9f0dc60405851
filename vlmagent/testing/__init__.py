"""Helpers for tests, benchmarks and the GPU check: not part of the runtime API.

:mod:`vlmagent.testing.tiny` builds tiny random-weight models of every supported family
in-process (there is no model hub in tests), saved so they load through the same
``--model DIR`` path as a downloaded checkpoint.
"""
