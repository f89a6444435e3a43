"""What several benchmarks write beside their figures: the commit and the CPU they ran on, and
the results themselves (a JSON file and a Markdown page of one stem)."""

from __future__ import annotations

import gzip
import json
import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def python_loop_only() -> None:
    """Run every mission of this process (and of the workers it starts) by the Python control
    loop: for a benchmark that times, counts or patches that loop's calls (``stepSimulation``,
    ``PlantSim.step``, the tick), which the compiled loop (amarl_sim/sim/compiled.py) makes
    from compiled code instead. The records are the same either way."""
    os.environ["AMARL_PLAIN_LOOP"] = "1"


def git_commit(root: Path = ROOT) -> str:
    """The short commit of ``root``'s checkout (``unknown`` outside git)."""
    try:
        proc = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root,
                              capture_output=True, text=True)
    except OSError:
        return "unknown"
    return proc.stdout.strip() if proc.returncode == 0 else "unknown"


def cpu_model() -> str:
    """The CPU's model name with its family and model numbers (``/proc/cpuinfo``: under a
    hypervisor the name alone can be as short as "AMD EPYC"), or the platform's processor."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    if "model name" not in fields:
        return platform.processor() or platform.machine() or "unknown"
    return (f"{fields['model name']} (family {fields.get('cpu family', '?')}, "
            f"model {fields.get('model', '?')})")


def run_capped_call(module: str, function: str, args: str, cap_s: float,
                    mem_gb: float | None = None, tail_chars: int = 160) -> dict:
    """``module.function(args)`` in a child Python (``args``: the call's arguments as source
    text), killed after ``cap_s`` seconds and, with ``mem_gb``, limited to that much address
    space. The function returns a JSON-able dict; here it comes back as ``{"status": "ok",
    **that}``, or ``{"status": "> cap s"}``, or ``{"status": "failed: <last stderr line>"}``."""
    import json
    import sys

    limit = (f"import resource; resource.setrlimit(resource.RLIMIT_AS, ({int(mem_gb * 2**30)}, "
             f"{int(mem_gb * 2**30)}));" if mem_gb else "")
    code = (f"import json, sys; sys.path.insert(0, {str(ROOT)!r}); {limit}"
            f"from {module} import {function};"
            f"print('RESULT', json.dumps({function}({args})))")
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=cap_s, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"status": f"> {cap_s:g} s"}
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return {"status": "ok", **json.loads(line[7:])}
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return {"status": "failed: " + tail[:tail_chars]}


def write_results(stem: str | Path, res: dict, text: str, indent: int = 1) -> None:
    """``res`` as ``<stem>.json`` and ``text`` as ``<stem>.md`` (folders made), then ``text``
    printed: how a benchmark leaves its figures."""
    out = Path(stem)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=indent) + "\n")
    out.with_suffix(".md").write_text(text)
    print(text)


def staged_path(path: Path) -> Path | None:
    """``path``, or its gzipped copy (``<path>.gz``, as a benchmark's ``--stage`` keeps it for
    the repository); None if neither exists."""
    if path.exists():
        return path
    gz = path.with_name(path.name + ".gz")
    return gz if gz.exists() else None


def staged_text(path: Path) -> str:
    """The text of ``path`` or of its gzipped copy (:func:`staged_path`)."""
    found = staged_path(path)
    if found is None:
        raise FileNotFoundError(f"{path}: not found (nor {path.name}.gz beside it)")
    if found.suffix == ".gz":
        return gzip.decompress(found.read_bytes()).decode()
    return found.read_text()


def stage_file(src: Path, dest: Path) -> Path:
    """Copy ``src`` to ``dest``, a ``.csv`` or a table (``abstraction.json``) gzipped beside
    its name (byte for byte on unpacking, no time in the gzip): the file written."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    if src.suffix == ".csv" or src.name.startswith("abstraction"):
        dest = dest.with_name(dest.name + ".gz")
        dest.write_bytes(gzip.compress(src.read_bytes(), mtime=0))
    else:
        dest.write_bytes(src.read_bytes())
    return dest
