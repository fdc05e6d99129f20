"""Benchmark protocols (``benchmarks.yaml``) and the paper's published numbers (``published.yaml``).

Both are plain data files shipped with the package; this module only parses and validates
them into small dataclasses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import yaml

from wildpose.errors import InputError

__all__ = ["Protocol", "PublishedRow", "PublishedTable", "list_protocols", "load_protocol",
           "protocol_for", "published_table", "published_tables"]

_DIR = Path(__file__).resolve().parent


@dataclass(frozen=True)
class PublishedRow:
    """One method's row: ``values`` aligned with the table's columns (None = not reported)."""

    method: str
    group: str
    values: tuple[float | None, ...]
    flags: dict = field(default_factory=dict)

    def value(self, table: PublishedTable, column: str) -> float | None:
        return self.values[table.column_index(column)]


@dataclass(frozen=True)
class PublishedTable:
    key: str
    label: str
    title: str
    metric: str
    unit: str
    columns: tuple[str, ...]
    rows: tuple[PublishedRow, ...]
    notes: str = ""

    def column_index(self, column: str) -> int:
        try:
            return self.columns.index(column)
        except ValueError:
            raise InputError(f"published table {self.key!r} has no column {column!r} "
                             f"(columns: {list(self.columns)})") from None

    def row(self, method: str) -> PublishedRow:
        for r in self.rows:
            if r.method == method:
                return r
        raise InputError(f"published table {self.key!r} has no row {method!r}")


@dataclass(frozen=True)
class Protocol:
    """How one benchmark is run and scored (see the header of ``benchmarks.yaml``)."""

    name: str
    command: str
    dataset: str
    sequences: tuple[str, ...]
    columns: tuple[str, ...]
    metric: str
    unit: str
    table: str | None
    alignment: str = "sim3"
    stride: int = 1
    frames: tuple[int, int] | None = None
    max_gap: float = 0.02
    resolution: tuple[int, int] | None = None
    summary: tuple[str, str] | None = None
    table_column: str | None = None
    runtime_table: str | None = None
    min_depth: float = 0.1
    max_depth: float = 100.0
    cap: float | None = None
    source: str = ""
    assumed: str = ""

    @property
    def unit_scale(self) -> float:
        """Multiplier from metres (or normalised units) to the reported unit."""
        return 100.0 if self.unit == "cm" else 1.0

    def column_of(self, sequence: str) -> str:
        """Table column of a sequence id (the id itself when the protocol does not list it)."""
        return dict(zip(self.sequences, self.columns)).get(sequence, sequence)


def _load_yaml(name: str) -> dict:
    path = _DIR / name
    with open(path) as f:
        data = yaml.safe_load(f)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping at top level")
    return data


@lru_cache(maxsize=None)
def published_tables() -> dict[str, PublishedTable]:
    """Every published table of the paper, by key (``bonn``, ``tum_static``, ``runtime``, ...)."""
    out = {}
    for key, t in _load_yaml("published.yaml").items():
        cols = tuple(str(c) for c in t["columns"])
        rows = []
        for r in t["rows"]:
            if len(r["values"]) != len(cols):
                raise InputError(f"published.yaml: {key}/{r['method']} has {len(r['values'])} values "
                                 f"for {len(cols)} columns")
            rows.append(PublishedRow(r["method"], r["group"],
                                     tuple(None if v is None else float(v) for v in r["values"]),
                                     dict(r.get("flags", {}))))
        out[key] = PublishedTable(key, t["label"], t["title"], t["metric"], str(t["unit"]), cols,
                                  tuple(rows), t.get("notes", ""))
    return out


def published_table(key: str) -> PublishedTable:
    tables = published_tables()
    if key not in tables:
        raise InputError(f"no published table {key!r}; known: {sorted(tables)}")
    return tables[key]


@lru_cache(maxsize=None)
def _protocols() -> dict[str, Protocol]:
    out = {}
    for name, p in _load_yaml("benchmarks.yaml").items():
        seqs = p["sequences"]
        out[name] = Protocol(
            name=name, command=p["command"], dataset=p["dataset"],
            sequences=tuple(str(s["id"]) for s in seqs), columns=tuple(str(s["column"]) for s in seqs),
            metric=p["metric"], unit=str(p["unit"]), table=p.get("table"),
            alignment=p.get("alignment", "sim3"), stride=int(p.get("stride", 1)),
            frames=tuple(p["frames"]) if p.get("frames") else None,
            max_gap=float(p.get("max_gap", 0.02)),
            resolution=tuple(p["resolution"]) if p.get("resolution") else None,
            summary=tuple(p["summary"]) if p.get("summary") else None,
            table_column=p.get("table_column"), runtime_table=p.get("runtime_table"),
            min_depth=float(p.get("min_depth", 0.1)), max_depth=float(p.get("max_depth", 100.0)),
            cap=None if p.get("cap") is None else float(p["cap"]),
            source=p.get("source", ""), assumed=p.get("assumed", ""),
        )
    return out


def list_protocols() -> list[str]:
    return sorted(_protocols())


def load_protocol(name: str) -> Protocol:
    protocols = _protocols()
    if name not in protocols:
        raise InputError(f"no protocol {name!r}; known: {sorted(protocols)}")
    return protocols[name]


def protocol_for(dataset_or_protocol: str, command: str) -> Protocol:
    """The protocol named so, else the first protocol of that dataset for ``command``
    (``tum`` -> ``tum_dynamic`` for pose; use ``tum_static`` explicitly for the static table)."""
    from eval.datasets import canonical_dataset

    protocols = _protocols()
    p = protocols.get(dataset_or_protocol)
    if p is not None and p.command == command:
        return p
    try:
        ds = canonical_dataset(dataset_or_protocol)
    except InputError:
        if p is not None:
            raise InputError(f"protocol {p.name!r} is a {p.command!r} benchmark, not {command!r}") from None
        raise
    for q in protocols.values():
        if q.dataset == ds and q.command == command:
            return q
    raise InputError(f"no {command} protocol for dataset {dataset_or_protocol!r}; "
                     f"known protocols: {sorted(protocols)}")
