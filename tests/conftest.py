"""Shared fixtures: the development keys every zenoh session of the tests uses.

The rig's sessions are secured by default (TLS with mutual authentication and access
control, docs/security.md), so the whole test session gets one keys folder, created
once in a temporary directory and named by ``ROLLER_RIG_KEYS`` for this process and
every child process the tests start (``rig run``, ``rig plant``).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from roller_rig.drivers.zenoh_session import KEYS_ENV
from roller_rig.rig.tools.keys import init_keys


@pytest.fixture(scope="session", autouse=True)
def rig_keys(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The keys folder of the test session (a CA and every role's certificate)."""
    folder = tmp_path_factory.mktemp("keys") / "rig"
    init_keys(folder)
    old = os.environ.get(KEYS_ENV)
    os.environ[KEYS_ENV] = str(folder)
    try:
        yield folder
    finally:
        if old is None:
            os.environ.pop(KEYS_ENV, None)
        else:
            os.environ[KEYS_ENV] = old


@pytest.fixture(scope="session")
def foreign_keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A second, unrelated CA with every role: certificates the rig must not trust."""
    folder = tmp_path_factory.mktemp("keys") / "foreign"
    init_keys(folder)
    return folder
