"""Settings read from the environment and the command line that name places and limits: a
bad one stops the command with a one-line ``amarl: error:`` naming it (exit 2), at once, never
with a traceback (exit 4) nor a wait: ``--address`` where no Ray runs, ``$AMARL_MAX_GRID_MB``
that is not a positive number, ``$AMARL_CACHE_DIR`` that is a file or cannot be written.
"""

from __future__ import annotations

import errno
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amarl_sim.util.errors import ConfigError

NO_CLUSTER_FIX = ("(fix: start one (ray start --head), give the head's address, or leave out "
                  "--address for a local Ray)")


def amarl(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "amarl_sim.cli", *args], capture_output=True,
                          text=True, check=False, env={**os.environ, **env}, timeout=120)


def _last_line(r: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    return r.stderr.strip().splitlines()[-1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


# --- --address where no Ray runs ---------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["", "auto"])
def test_an_address_where_no_ray_runs_fails_at_once(scheme: str, tmp_path: Path, plant_c) -> None:
    port = _free_port()
    # auto: Ray's lookup reads $RAY_ADDRESS first, here a port where nothing listens.
    address, env = ("auto", {"RAY_ADDRESS": f"127.0.0.1:{port}"}) if scheme == "auto" else (
        f"{scheme}127.0.0.1:{port}", {})
    t0 = time.monotonic()
    r = amarl("reproduce", "C", "--seeds", "1", "--episodes", "2", "--learners", "iql",
              "--methods", "rl", "--backend", "ray", "--address", address,
              "--out", str(tmp_path / "grid"), **env)
    took = time.monotonic() - t0
    assert r.returncode == 2, r.stderr[-3000:]
    last = _last_line(r)
    assert last.startswith(f"amarl: error: --address: {address}: no Ray cluster there: nothing "
                           "answers at "), last
    assert f":{port} within 3 s (Connection refused)" in last and last.endswith(NO_CLUSTER_FIX)
    assert took < 10, f"{took:.1f} s"
    assert not (tmp_path / "grid").exists()  # refused before the grid took its folder


def test_a_ray_client_address_where_none_runs_fails_at_once() -> None:
    from amarl_sim.experiments.backends import check_ray_address

    port = _free_port()
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as err:
        check_ray_address(f"ray://127.0.0.1:{port}")
    assert time.monotonic() - t0 < 10
    assert str(err.value) == (f"--address: ray://127.0.0.1:{port}: no Ray cluster there: nothing "
                              f"answers at 127.0.0.1:{port} within 3 s (Connection refused) "
                              f"{NO_CLUSTER_FIX}")


def test_a_ray_client_address_without_ray_client_installed_is_named(monkeypatch) -> None:
    import importlib.util

    from amarl_sim.experiments.backends import check_backend

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "grpc" else real(name, *a))
    check_backend("ray", "auto")  # only Ray Client needs it
    with pytest.raises(ConfigError, match=r"^--address: ray://head:10001: Ray Client is not "
                                          r"installed .*\(fix: pip install 'ray\[client\]'"):
        check_backend("ray", "ray://head:10001")


def test_auto_without_a_cluster_on_this_node_is_named(monkeypatch) -> None:
    import ray._private.services as services

    from amarl_sim.experiments.backends import check_ray_address

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    # As on a node where no GCS runs and no `ray start` recorded an address.
    monkeypatch.setattr(services, "find_gcs_addresses", lambda: frozenset())
    monkeypatch.setattr(services, "find_bootstrap_address", lambda temp_dir: None)
    with pytest.raises(ConfigError, match=r"^--address: auto: no Ray cluster there: Could not "
                                          "find any running Ray instance"):
        check_ray_address("auto")


def _listener(answer: bytes | None):
    """A port that accepts connections and answers each with ``answer`` (None: stays silent)."""
    import threading

    head = socket.socket()
    head.bind(("", 0))  # every interface: Ray connects to this node's IP, not 127.0.0.1
    head.listen()

    def serve() -> None:
        while True:
            try:
                conn, _ = head.accept()
            except OSError:
                return
            conn.recv(64)
            if answer is not None:
                conn.sendall(answer)
            time.sleep(5 if answer is None else 0.1)
            conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return head


#: What a gRPC server answers an HTTP/2 preface with: a SETTINGS frame (type 4).
SETTINGS = bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def test_an_address_where_a_grpc_server_listens_is_let_through() -> None:
    from amarl_sim.experiments.backends import _ray_endpoint, check_ray_address

    with _listener(SETTINGS) as head:
        port = head.getsockname()[1]
        check_ray_address(f"127.0.0.1:{port}")
        check_ray_address(f"ray://127.0.0.1:{port}")
    assert _ray_endpoint("ray://head.example") == ("head.example", 10001)
    assert _ray_endpoint("ray://head.example:10002") == ("head.example", 10002)


@pytest.mark.parametrize("answer,why", [(None, "no answer within 3 s"),
                                        (b"HTTP/1.1 400 Bad Request\r\n\r\n", "it answered")])
def test_an_address_where_something_else_listens_fails_at_once(answer, why) -> None:
    # A web server, or a port that accepts and stays silent: ray.init would wait for minutes.
    from amarl_sim.experiments.backends import check_ray_address

    with _listener(answer) as head:
        port = head.getsockname()[1]
        t0 = time.monotonic()
        with pytest.raises(ConfigError) as err:
            check_ray_address(f"127.0.0.1:{port}")
    assert time.monotonic() - t0 < 10
    assert "something listens at " in err.value.problem and why in err.value.problem
    assert "does not speak gRPC" in err.value.problem and "6379" in err.value.fix


# --- $AMARL_MAX_GRID_MB ------------------------------------------------------------------------


def test_a_negative_grid_limit_is_named_not_a_traceback(plant_c) -> None:
    r = amarl("show", "C", "--out", os.devnull, AMARL_MAX_GRID_MB="-5")
    assert r.returncode == 2, r.stderr[-3000:]
    assert _last_line(r) == (
        "amarl: error: $AMARL_MAX_GRID_MB: '-5': the limit must be a positive, finite number of "
        "MiB (fix: set it to a positive number of MiB (e.g. 2048), or unset it)"
    )


@pytest.mark.parametrize(("text", "problem"), [
    ("abc", "not a number of MiB"),
    ("0", "the limit must be a positive, finite number of MiB"),
    ("-0.5", "the limit must be a positive, finite number of MiB"),
    ("nan", "the limit must be a positive, finite number of MiB"),
    ("inf", "the limit must be a positive, finite number of MiB"),
])
def test_a_grid_limit_that_is_no_size_is_named_once(text: str, problem: str, monkeypatch) -> None:
    from amarl_sim.world import max_grid_bytes

    monkeypatch.setenv("AMARL_MAX_GRID_MB", text)
    with pytest.raises(ConfigError) as err:
        max_grid_bytes()
    assert (err.value.source, err.value.field, err.value.problem) == (
        "$AMARL_MAX_GRID_MB", repr(text), problem)
    assert str(err.value).count("AMARL_MAX_GRID_MB") == 1, str(err.value)


def test_an_empty_grid_limit_is_the_default(monkeypatch) -> None:
    from amarl_sim.world import DEFAULT_MAX_GRID_MB, max_grid_bytes

    for text in ("", "  "):
        monkeypatch.setenv("AMARL_MAX_GRID_MB", text)
        assert max_grid_bytes() == DEFAULT_MAX_GRID_MB * 2**20
    monkeypatch.setenv("AMARL_MAX_GRID_MB", "0.5")
    assert max_grid_bytes() == 2**19


# --- $AMARL_CACHE_DIR --------------------------------------------------------------------------


def test_a_cache_that_is_a_file_is_named(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.touch()
    r = amarl("rollout", "C", "--route", "robot_0=p1", AMARL_CACHE_DIR=str(afile))
    assert r.returncode == 2, r.stderr[-3000:]
    assert _last_line(r) == (
        f"amarl: error: $AMARL_CACHE_DIR: {afile}: a file, not a folder (fix: point "
        "$AMARL_CACHE_DIR at another folder (one that does not exist yet is made), or unset it "
        f"for {Path.home() / '.cache' / 'amarl_sim'})"
    )


def test_a_file_in_the_way_inside_the_cache_is_named(tmp_path: Path, monkeypatch) -> None:
    from amarl_sim.util.cachefile import cache_dir, cached_json, entry_lock

    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "abstraction").touch()  # where the cache keeps a folder
    with pytest.raises(ConfigError) as err:
        cached_json(cache_dir() / "abstraction" / "C_0.json", lambda: 1)
    assert str(err.value) == (f"$AMARL_CACHE_DIR: {tmp_path / 'cache' / 'abstraction'}: a file, "
                              "not a folder (fix: remove it; the cache makes its folders again)")
    # Outside the cache, below a file: the folder and the file are named.
    (tmp_path / "other").touch()
    with pytest.raises(ConfigError) as err:
        with entry_lock(tmp_path / "other" / "deeper" / "x.json"):
            pass
    assert str(err.value) == (f"{tmp_path / 'other' / 'deeper'}: {tmp_path / 'other'}: a file, "
                              "not a folder (fix: remove it, or write somewhere else)")
    # Empty is unset: not the current folder.
    monkeypatch.setenv("AMARL_CACHE_DIR", "")
    assert cache_dir() == Path.home() / ".cache" / "amarl_sim"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a folder of mode 0o500")
def test_a_cache_without_write_permission_is_named(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o500)
    try:
        r = amarl("rollout", "C", "--route", "robot_0=p1", AMARL_CACHE_DIR=str(cache))
    finally:
        cache.chmod(0o700)
    assert r.returncode == 2, r.stderr[-3000:]
    assert _last_line(r).startswith(f"amarl: error: $AMARL_CACHE_DIR: {cache}: cannot write "
                                    "there: Permission denied (fix: make it writable")


@pytest.mark.parametrize("code", [errno.EACCES, errno.EROFS])
def test_a_cache_that_refuses_writes_is_named(code: int, tmp_path: Path, monkeypatch) -> None:
    """As the test above, where it cannot run (root writes anywhere): the lock file refused, as
    by a folder without write permission or a read-only file system."""
    import filelock

    from amarl_sim.util.cachefile import cache_dir, cached_json

    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))

    def refuse(self, *args, **kwargs):
        raise OSError(code, os.strerror(code), self.lock_file)

    monkeypatch.setattr(filelock.FileLock, "acquire", refuse)
    with pytest.raises(ConfigError) as err:
        cached_json(cache_dir() / "paths" / "C_0.json", lambda: 1)
    assert str(err.value).startswith(
        f"$AMARL_CACHE_DIR: {tmp_path / 'cache' / 'paths'}: cannot write there: "
        f"{os.strerror(code)} (fix: make it writable for this user, or point $AMARL_CACHE_DIR at "
        "another folder")
