"""A Ctrl-C in the middle of a run, for the tests of resuming."""

from contextlib import contextmanager

import pytest


@contextmanager
def interrupted_at_call(monkeypatch, module, name: str, call: int = 3):
    """Inside the block the ``call``-th call of ``module.name`` raises KeyboardInterrupt, and the
    block must end by it; ``module.name`` is the real function again afterwards."""
    real, calls = getattr(module, name), {"n": 0}

    def interrupting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, interrupting)
    try:
        with pytest.raises(KeyboardInterrupt):
            yield
    finally:
        monkeypatch.setattr(module, name, real)
