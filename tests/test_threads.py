"""base/threads.py: the core's pools follow FACELIGHT_THREADS (a batch step's pin), else the
cores this process may run on, at most 4."""

from __future__ import annotations

import os

import pytest

from facelight_addon.base import threads


def test_default_is_the_affinity_capped_at_four(monkeypatch):
    monkeypatch.delenv(threads.THREADS_ENV, raising=False)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert threads.available_cores() == cores
    assert threads.default_threads() == min(cores, 4)


@pytest.mark.parametrize("value,expected", [("1", 1), ("3", 3), ("16", 16), (" 2 ", 2)])
def test_a_batch_pin_is_followed(monkeypatch, value, expected):
    monkeypatch.setenv(threads.THREADS_ENV, value)
    assert threads.default_threads() == expected


@pytest.mark.parametrize("value", ["0", "-2", "two", ""])
def test_a_bad_pin_falls_back_to_the_default(monkeypatch, value):
    monkeypatch.setenv(threads.THREADS_ENV, value)
    assert threads.default_threads() == min(threads.available_cores(), 4)


def test_the_batch_pins_the_core_pools_too():
    from facelight_addon.batch.steps import THREAD_VARIABLES

    assert threads.THREADS_ENV in THREAD_VARIABLES
