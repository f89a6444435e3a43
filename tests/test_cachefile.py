"""Cache writes: atomic for readers, safe when two processes write one entry at once, and an
entry computed once when two processes want it at once."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amarl_sim.util.cachefile import cached_json, write_text_atomic

WRITER = """
import sys
from amarl_sim.util.cachefile import cached_json, write_text_atomic
path, mark, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
text = mark * 200_000
for _ in range(n):
    write_text_atomic(path, text)
"""


def test_two_writers_at_once_never_fail_nor_leave_a_torn_file(tmp_path: Path) -> None:
    target = tmp_path / "cache" / "entry.json"
    writers = [
        subprocess.Popen(
            [sys.executable, "-c", WRITER, str(target), mark, "150"],
            stderr=subprocess.PIPE,
            text=True,
        )
        for mark in ("a", "b")
    ]
    seen = set()
    while any(w.poll() is None for w in writers):
        try:
            text = target.read_text()
        except FileNotFoundError:
            continue  # not written yet
        seen.add((text[0], len(text), len(set(text))))
        time.sleep(0.001)
    for w in writers:
        assert w.wait() == 0, w.stderr.read()
    # Every read saw one writer's whole text, never a mix or a part.
    assert seen and seen <= {("a", 200_000, 1), ("b", 200_000, 1)}, seen
    assert target.read_text() in ("a" * 200_000, "b" * 200_000)
    assert os.listdir(target.parent) == ["entry.json"]  # no temporary file left behind


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "entry.json"
    write_text_atomic(target, "old")
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(target, "\ud800")  # a lone surrogate cannot be encoded as UTF-8
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["entry.json"]


COMPUTER = """
import json, sys, time
from amarl_sim.util.cachefile import cached_json
def compute():
    print("computing", flush=True)
    time.sleep(1.0)
    return {"by": "first"}
cached_json(sys.argv[1], compute, "the test entry")
"""


def test_an_entry_is_computed_once_when_two_processes_want_it(tmp_path: Path, capsys) -> None:
    target = tmp_path / "cache" / "entry.json"
    first = subprocess.Popen([sys.executable, "-c", COMPUTER, str(target)],
                             stdout=subprocess.PIPE, text=True)
    assert first.stdout.readline() == "computing\n"  # it holds the entry's lock

    def again() -> dict:
        raise AssertionError("computed a second time")

    assert cached_json(target, again, "the test entry") == {"by": "first"}  # waited, then read
    assert "waiting for another process to finish the test entry" in capsys.readouterr().err
    assert first.wait() == 0
    assert cached_json(target, again) == {"by": "first"}  # a plain cache hit
