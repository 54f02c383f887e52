"""One task of a sweep: a (case file, grid parameters, method, seed) plan, the case YAML it derives, and the stable
hash of its inputs that names its directory."""
from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import yaml

#: hex digits of the input hash used as the task's directory name (64 bits: no collision in any real sweep)
SHORT_HASH_CHARS = 16
#: the hash's own version: bump it when what goes into the hash changes
HASH_SCHEMA = "jointopt.sweep-task/1"


class FrozenMapping(tuple):
    """A YAML mapping inside a frozen grid value: sorted ``(key, value)`` pairs."""

    __slots__ = ()


def freeze(value: Any) -> Any:
    """A YAML value made hashable: lists -> tuples, mappings -> :class:`FrozenMapping`."""
    if isinstance(value, dict):
        return FrozenMapping(sorted((str(k), freeze(v)) for k, v in value.items()))
    if isinstance(value, (list, tuple)):
        return tuple(freeze(v) for v in value)
    return value


def thaw(value: Any) -> Any:
    """The plain YAML value of a frozen one (inverse of :func:`freeze`)."""
    if isinstance(value, FrozenMapping):
        return {k: thaw(v) for k, v in value}
    if isinstance(value, tuple):
        return [thaw(v) for v in value]
    return value


def set_dotted(doc: dict, key: str, value: Any) -> None:
    """Set ``a.b.0.c`` in a raw case mapping: missing blocks are created (``tandem.length_mm`` on a case without
    a tandem adds one), list items are addressed by index and must exist. ``KeyError`` (one line) otherwise."""
    parts = key.split(".")
    node: Any = doc
    for i, part in enumerate(parts[:-1]):
        where = ".".join(parts[:i + 1])
        if isinstance(node, list):
            idx = int(part)
            if idx >= len(node):
                raise KeyError(f"{where}: the case has only {len(node)} item(s) there")
            node = node[idx]
        else:
            nxt = node.get(part)
            if nxt is None:
                nxt = node[part] = {}
            node = nxt
        if not isinstance(node, (dict, list)):
            raise KeyError(f"{where}: is a value in this case, not a block")
    last = parts[-1]
    if isinstance(node, list):
        idx = int(last)
        if idx >= len(node):
            raise KeyError(f"{key}: the case has only {len(node)} item(s) there")
        node[idx] = copy.deepcopy(value)
    else:
        node[last] = copy.deepcopy(value)


def mesh_fields(doc: dict) -> list[tuple[str, str]]:
    """``(field, path as written)`` of every mesh a raw case mapping names (the files load_case reads)."""
    out: list[tuple[str, str]] = []
    implant = doc.get("implant") if isinstance(doc.get("implant"), dict) else {}
    if isinstance(implant.get("mesh"), str):
        out.append(("implant.mesh", implant["mesh"]))
    for i, v in enumerate(implant.get("voids") or []):
        if isinstance(v, str):
            out.append((f"implant.voids.{i}", v))
    for block in ("targets", "oars"):
        for i, s in enumerate(doc.get(block) or []):
            if isinstance(s, dict) and isinstance(s.get("mesh"), str):
                out.append((f"{block}.{i}.mesh", s["mesh"]))
    return out


@lru_cache(maxsize=4096)
def _file_digest(path: str, mtime_ns: int, size: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (cached while its size and mtime stay), or ``missing`` when it cannot be read
    (the task then fails at load time with the case loader's own one-line message)."""
    try:
        st = path.stat()
        return _file_digest(str(path), st.st_mtime_ns, st.st_size)
    except OSError:
        return "missing"


def read_case_yaml(path: Path) -> dict:
    """The raw mapping of a case file (``ValueError`` when it is not one; load_study reports it first)."""
    raw = yaml.safe_load(path.read_text())
    if not isinstance(raw, dict):
        raise ValueError(f"{path.name}: expected a mapping of keys at the top level")
    return raw


@dataclass(frozen=True, slots=True)
class Task:
    """One plan of a sweep. ``case_path`` is absolute; ``params`` the grid's ``(dotted key, value)`` pairs in the
    study's key order (values frozen: lists as tuples). ``report``: write report.html into the task's directory
    (an output option, not an input: it is not in :meth:`inputs` or the hash, so a finished task is not planned
    again for it)."""

    case_path: Path
    params: tuple[tuple[str, Any], ...]
    method: str
    seed: int
    report: bool = True

    def case_dict(self) -> dict:
        """The derived case: the case file's mapping with the grid values set, ``planner.seed`` = the task's seed
        and every mesh path made absolute (relative to the original case file), so it loads from anywhere."""
        doc = read_case_yaml(self.case_path)
        for key, value in self.params:
            set_dotted(doc, key, thaw(value))
        set_dotted(doc, "planner.seed", self.seed)
        base = self.case_path.parent
        for field, rel in mesh_fields(doc):
            set_dotted(doc, field, str((base / rel).resolve()) if not Path(rel).is_absolute() else rel)
        return doc

    def inputs(self) -> dict:
        """The task's inputs as JSON (what task.json records and the skip check compares)."""
        return {"case_file": str(self.case_path), "params": [[k, thaw(v)] for k, v in self.params],
                "method": self.method, "seed": self.seed}

    def input_hash(self) -> str:
        """SHA-256 (hex) over the case file's bytes, the bytes of every mesh the derived case reads, the grid
        values, the method, the seed and jointopt's version: the same inputs give the same hash on any machine
        (paths do not enter it)."""
        from .. import __version__

        doc = self.case_dict()
        meshes = [[field, file_digest(Path(p))] for field, p in mesh_fields(doc)]
        payload = {"schema": HASH_SCHEMA, "jointopt": __version__, "case": file_digest(self.case_path),
                   "meshes": meshes, "params": [[k, thaw(v)] for k, v in self.params], "method": self.method,
                   "seed": self.seed}
        return hashlib.sha256(json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()).hexdigest()

    def dirname(self, digest: str | None = None) -> str:
        """The task's directory name under the sweep's output: the short hex of :meth:`input_hash`."""
        return (digest or self.input_hash())[:SHORT_HASH_CHARS]
