"""A reader of stdout that goes away (`teleopd check-config | head -1`) is not an error of teleopd."""

from __future__ import annotations

import os
import sys

import pytest

from teleopd.cli import main


def test_a_closed_stdout_ends_the_verb_quietly(
    monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    # Given stdout a pipe whose reading end is already closed (line-buffered: every line is written at once)
    r, w = os.pipe()
    os.close(r)
    broken = os.fdopen(w, "w", buffering=1)
    monkeypatch.setattr(sys, "stdout", broken)
    # When a verb prints its output (the resolved config: many lines)
    code = main(["check-config"])
    # Then it ends with 0 and says nothing about a bug
    assert code == 0
    assert "bug" not in capfd.readouterr().err
