"""Property-based fuzzing of world and fleet files: random mutations of the bundled files.

Each example takes a bundled world (or the bundled fleet), applies one to three mutations
(a field deleted, renamed or retyped; a number out of range, NaN or infinite; a duplicate
name; broken YAML text) and loads the result. It must load as a valid world, or stop with a
ConfigError that names a field; any other exception, or a load that takes longer than
``TIMEOUT_S``, fails. ``benchmarks/fuzz_inputs.py`` runs the long version
(``AMARL_FUZZ_EXAMPLES``, random seeds).
"""

from __future__ import annotations

import copy
import json
import math
import os
import signal
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amarl_sim import assets
from amarl_sim.fleet import load_robot_types
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import World, load_world

EXAMPLES = int(os.environ.get("AMARL_FUZZ_EXAMPLES", "40"))
#: The long run draws fresh examples; the suite's run is the same every time.
RANDOM = os.environ.get("AMARL_FUZZ_RANDOM", "") == "1"
TIMEOUT_S = 10.0
FUZZ = settings(
    max_examples=EXAMPLES, deadline=None, derandomize=not RANDOM, database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

WORLD_TEXTS = {n: assets.world_path(n).read_text() for n in assets.WORLDS}
FLEET_TEXT = assets.fleet_file_path().read_text()

# Values a field may be retyped to: every YAML type, odd numbers, odd text.
ODD_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-(10**6), 10**6), st.sampled_from([10**400, -(10**400)]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([math.nan, math.inf, -math.inf]),
    st.text(max_size=12), st.sampled_from(["", "p1", "depot", "../x", "a/b", "runner,scutum"]),
    st.lists(st.integers(-50, 50) | st.floats(-50, 50), max_size=5),
    st.dictionaries(st.text(max_size=6), st.integers(-5, 5), max_size=3),
)


def _paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path to a value in a parsed document (keys and list indices)."""
    out = []
    if isinstance(node, dict):
        items = list(node.items())
    elif isinstance(node, list):
        items = list(enumerate(node))
    else:
        return out
    for k, v in items:
        out.append((*prefix, k))
        out.extend(_paths(v, (*prefix, k)))
    return out


def _parent(doc: Any, path: tuple) -> Any:
    for k in path[:-1]:
        doc = doc[k]
    return doc


def _mutate(data: st.DataObject, doc: Any) -> tuple[Any, str | None]:
    """One mutation of the document; a duplicate-key mutation returns the text to load."""
    paths = _paths(doc)
    if not paths:
        return data.draw(ODD_VALUES), None
    kind = data.draw(st.sampled_from(["delete", "rename", "retype", "number", "duplicate"]))
    # Uniform over the document (sampled_from leans to its first items: the top-level fields).
    path = data.draw(st.randoms(use_true_random=False)).choice(paths)
    parent, key = _parent(doc, path), path[-1]
    value = parent[key]
    if kind == "delete":
        del parent[key]
    elif kind == "rename" and isinstance(parent, dict):
        new = data.draw(st.sampled_from([str(key) + "s", str(key)[:-1], str(key).upper(), "x"]))
        parent[new] = parent.pop(key)
    elif kind == "number" and isinstance(value, int | float) and not isinstance(value, bool):
        factor = data.draw(st.sampled_from([-1, 0, 1e-9, 1e3, 1e9, 1e300, math.nan, math.inf]))
        try:
            parent[key] = value * factor if not math.isnan(factor) else factor
        except OverflowError:  # an integer already retyped to 10**400, times 1e300
            parent[key] = math.inf
    elif kind == "duplicate":
        maps = [p for p in paths if isinstance(_parent(doc, p), dict)]
        if isinstance(parent, list) and isinstance(value, dict) and "name" in value:
            # Two sources with one name.
            others = [v for v in parent if isinstance(v, dict) and "name" in v]
            value["name"] = data.draw(st.sampled_from(others))["name"]
        elif maps:
            return doc, _with_duplicate_key(
                doc, data.draw(st.randoms(use_true_random=False)).choice(maps)
            )
    else:
        parent[key] = data.draw(ODD_VALUES)
    return doc, None


def _with_duplicate_key(doc: Any, path: tuple) -> str:
    """YAML text of ``doc`` in which the mapping holding ``path`` repeats that key."""
    parent, key = _parent(doc, path), path[-1]
    pairs = [(k, v) for k, v in parent.items()] + [(key, parent[key])]
    flow = "{" + ", ".join(f"{json.dumps(str(k))}: {json.dumps(v)}" for k, v in pairs) + "}"
    marker = "__duplicate_mapping__"
    if len(path) == 1:
        return flow
    _parent(doc, path[:-1])[path[-2]] = marker
    return yaml.safe_dump(doc, sort_keys=False).replace(marker, flow)


def _break_text(data: st.DataObject, text: str) -> str:
    """Broken YAML: a slice cut out, stray characters put in, or the file cut short."""
    i = data.draw(st.randoms(use_true_random=False)).randint(0, len(text))  # uniform, as above
    how = data.draw(st.sampled_from(["cut", "insert", "truncate"]))
    if how == "cut":
        return text[:i] + text[i + data.draw(st.integers(1, 40)) :]
    if how == "insert":
        junk = data.draw(st.sampled_from(["{", "]", ":", "\t", "- ", "&a ", "*a", "'", "\x00"]))
        return text[:i] + junk + text[i:]
    return text[:i]


@contextmanager
def _time_limit(seconds: float):
    def fire(signum, frame):
        raise TimeoutError(f"a load took longer than {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def fuzzed_text(data: st.DataObject, original: str) -> str:
    """The original file's text with one to three random mutations."""
    doc = yaml.safe_load(original)
    text = None
    for _ in range(data.draw(st.integers(1, 3))):
        doc, text = _mutate(data, doc)
        if text is not None:
            break
    text = text if text is not None else yaml.safe_dump(doc, sort_keys=False)
    if data.draw(st.integers(0, 4)) == 0:  # one example in five also breaks the YAML
        text = _break_text(data, text)
    return text


def _check_error(err: ConfigError, path: Path) -> None:
    assert err.field and err.field.strip(), err
    assert str(path) in str(err), err
    for jargon in ("NoneType", "<class", "Traceback", "dict object", "list object"):
        assert jargon not in str(err), err


@FUZZ
@given(data=st.data(), name=st.sampled_from(sorted(assets.WORLDS)))
def test_fuzzed_world_files_load_or_name_a_field(tmp_path: Path, data, name: str) -> None:
    path = tmp_path / f"fuzzed_{name}.yaml"
    path.write_text(fuzzed_text(data, WORLD_TEXTS[name]))
    # Reachability builds the clearance map (0.1-0.5 s): on a third of the examples.
    reach = data.draw(st.integers(0, 2)) == 0
    try:
        with _time_limit(TIMEOUT_S):
            world = load_world(path, check_reachability=reach)
    except ConfigError as err:
        _check_error(err, path)
    else:
        assert isinstance(world, World) and world.patrol_points


@FUZZ
@given(data=st.data())
def test_fuzzed_fleet_files_load_or_name_a_field(tmp_path: Path, data) -> None:
    path = tmp_path / "fuzzed_fleet.yaml"
    path.write_text(fuzzed_text(data, FLEET_TEXT))
    try:
        with _time_limit(TIMEOUT_S):
            types = load_robot_types(path)
    except ConfigError as err:
        _check_error(err, path)
    else:
        assert types and all(t.mass_kg > 0 for t in types.values())


@pytest.mark.parametrize(
    "text,field",
    [
        ("", "(top level)"),
        ("name: C\nname: D\n", "name"),
        ("[1, 2", "line 1, column 6"),
    ],
)
def test_empty_duplicate_and_broken_files_name_a_field(
    tmp_path: Path, text: str, field: str
) -> None:
    path = tmp_path / "w.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_world(path)
    assert info.value.field == field
    _check_error(info.value, path)


def test_duplicate_key_text_holds_the_duplicate() -> None:
    doc = yaml.safe_load(WORLD_TEXTS["C"])
    text = _with_duplicate_key(copy.deepcopy(doc), ("patrol_points", "p2"))
    assert text.count('"p2"') == 2
    with pytest.raises(ConfigError, match="defined twice"):
        from amarl_sim.util.yamlfile import parse_yaml

        parse_yaml(text, "w.yaml")
