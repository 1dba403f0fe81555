"""Tests run from the checkout's top, whatever the caller's working directory."""
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(autouse=True)
def _at_checkout_top(monkeypatch):
    monkeypatch.chdir(ROOT)
