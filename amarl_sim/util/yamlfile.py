"""Reading a YAML input file strictly: every way it can fail is a ConfigError naming the file.

PyYAML's ``safe_load`` keeps the last of two equal keys without a word and expands aliases
without limit; this reader rejects duplicate keys (naming the dotted field and both lines),
self-referring aliases, documents that expand to more than :data:`MAX_VALUES` values, files
over :data:`MAX_FILE_BYTES`, and anything that is not a regular UTF-8 text file. Pure module.
"""

from __future__ import annotations

import io
import stat
from pathlib import Path
from typing import Any

import yaml

from amarl_sim.util.errors import ConfigError

#: Largest input file accepted, in bytes (the bundled worlds are about 3 kB).
MAX_FILE_BYTES = 1_000_000
#: Most values (scalars, lists and mappings, aliases expanded) one document may hold.
MAX_VALUES = 100_000

_MERGE_TAG = "tag:yaml.org,2002:merge"


def read_yaml(path: str | Path, kind: str) -> Any:
    """The parsed content of a YAML file, or ``None`` for an empty one.

    Args:
        path: the file.
        kind: what the file is, for messages (``world``, ``fleet``).

    Raises:
        ConfigError: the file is missing, unreadable, too large, not UTF-8, not valid YAML,
            holds a key twice or expands beyond :data:`MAX_VALUES` values.
    """
    path = Path(path)
    src = str(path)
    try:
        st = path.stat()
    except (FileNotFoundError, NotADirectoryError, ValueError):
        raise ConfigError(src, "(file)", f"no such {kind} file",
                          f"check the path (a relative one is read from {Path.cwd()})") from None
    except OSError as exc:
        raise ConfigError(src, "(file)", f"cannot read it: {exc.strerror or exc}",
                          "check the file's permissions") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(src, "(file)", "not a regular file", f"give the path of a {kind} file")
    if st.st_size > MAX_FILE_BYTES:
        raise ConfigError(
            src, "(file)", f"{st.st_size:,} bytes is too large for a {kind} file",
            f"{kind} files are small: at most {MAX_FILE_BYTES:,} bytes",
        )
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(src, "(file)", f"cannot read it: {exc.strerror or exc}",
                          "check the file's permissions") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            src, "(file)", f"not UTF-8 text (byte {exc.start})", "save it as UTF-8 text"
        ) from None
    return parse_yaml(text, src)


#: What usually fixes a YAML syntax error.
_YAML_FIX = ("correct the YAML there: indent with spaces (not tabs), put ': ' after each key, "
             "quote text that holds ': ' or ' #'")


def parse_yaml(text: str, source: str) -> Any:
    """Parse YAML text strictly (see the module docstring); ``source`` names it in errors."""
    stream = io.StringIO(text)
    stream.name = source  # PyYAML names the stream in its marks
    loader = None
    try:
        loader = yaml.SafeLoader(stream)
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, source)
        return loader.construct_document(node)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        problem = exc.problem or exc.context or "cannot be parsed"
        raise ConfigError(source, where, f"not valid YAML: {problem}", _YAML_FIX) from None
    except yaml.reader.ReaderError as exc:
        problem = f"character #x{exc.character:04x} at position {exc.position}: {exc.reason}"
        raise ConfigError(source, "(file)", f"not valid YAML: {problem}",
                          "remove the character or save the file as plain UTF-8 text") from None
    except yaml.YAMLError as exc:
        raise ConfigError(source, "(file)", f"not valid YAML: {exc}", _YAML_FIX) from None
    except RecursionError:
        raise ConfigError(source, "(file)", "nested too deeply to be a valid file") from None
    finally:
        if loader is not None:
            loader.dispose()


def _key_text(node: yaml.Node) -> str:
    return str(node.value) if isinstance(node, yaml.ScalarNode) else f"<{node.id}>"


def _check_nodes(root: yaml.Node, source: str) -> None:
    """Reject duplicate keys, alias cycles and documents that expand beyond MAX_VALUES."""
    size: dict[int, int] = {}  # expanded value count of each node, by id
    open_nodes: set[int] = set()
    # Iterative depth-first walk: (node, dotted path, children done?)
    stack: list[tuple[yaml.Node, str, bool]] = [(root, "", False)]
    while stack:
        node, path, done = stack.pop()
        nid = id(node)
        if done:
            open_nodes.discard(nid)
            total = 1 + sum(size[id(c)] for c in _children(node))
            if total > MAX_VALUES:
                raise ConfigError(
                    source, path or "(top level)",
                    f"expands to more than {MAX_VALUES:,} values (through aliases or long lists)",
                    "write the file out plainly; worlds and fleets hold a few hundred values",
                )
            size[nid] = total
            continue
        if nid in size:
            continue  # an alias of a node already counted
        if nid in open_nodes:
            raise ConfigError(source, path or "(top level)", "a YAML alias refers to itself")
        open_nodes.add(nid)
        stack.append((node, path, True))
        if isinstance(node, yaml.MappingNode):
            seen: dict[str, int] = {}
            for key_node, value_node in node.value:
                stack.append((key_node, path, False))
                if key_node.tag == _MERGE_TAG:
                    stack.append((value_node, path, False))
                    continue
                key = _key_text(key_node)
                sub = f"{path}.{key}" if path else key
                line = key_node.start_mark.line + 1
                if key in seen:
                    raise ConfigError(
                        source, sub, f"defined twice (lines {seen[key]} and {line})",
                        "give each one its own name, or delete one",
                    )
                seen[key] = line
                stack.append((value_node, sub, False))
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                stack.append((item, f"{path}[{i}]", False))


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []
