"""Result tables as tab-separated files that Slicer's table storage node reads with units.

Every table BrainMesh writes (biometrics, branches, flow, dye, mesh quality) is a .tsv:
one header row, tab-separated, one row per record, numbers formatted the same way every
time (integers as integers, reals rounded to 6 decimals and printed shortest). Beside it,
``<name>.schema.tsv`` follows Slicer's table schema: one row per column giving its value
type, unit label and description, so that Slicer shows "length_mm" as a double in mm.
Units not given explicitly come from the column name suffix (``_mm`` -> mm, ``_mmhg`` ->
mmHg, ``_ml_min`` -> ml/min, ...).

References
----------
3D Slicer documentation, "Tables" module and table file format,
https://slicer.readthedocs.io/en/latest/developer_guide/modules/tables.html
"""

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Union

from BrainMeshLib.core.atomic import write_text
from BrainMeshLib.core.errors import InputError

PathLike = Union[str, os.PathLike]
Rows = Sequence[Mapping[str, object]]
Columns = Mapping[str, Sequence[object]]

#: column-name suffix -> unit label (UCUM-like, as Slicer displays it)
UNIT_SUFFIXES = (
    ("_ml_min", "ml/min"), ("_mmhg", "mmHg"), ("_mm3", "mm3"), ("_mm2", "mm2"),
    ("_cm3", "cm3"), ("_cm2", "cm2"), ("_mm", "mm"), ("_cm", "cm"), ("_ml", "ml"),
    ("_deg", "deg"), ("_s", "s"),
)
_DECIMALS = 6


@dataclass
class Table:
    """A table read back: columns in file order, with their units and descriptions."""
    columns: Dict[str, List[object]]
    units: Dict[str, str] = field(default_factory=dict)
    descriptions: Dict[str, str] = field(default_factory=dict)
    types: Dict[str, str] = field(default_factory=dict)

    def rows(self) -> List[Dict[str, object]]:
        names = list(self.columns)
        n = len(self.columns[names[0]]) if names else 0
        return [{name: self.columns[name][i] for name in names} for i in range(n)]


def unit_from_name(column: str) -> str:
    """The unit a column name implies by its suffix (``length_mm`` -> ``mm``), or ''."""
    lower = column.lower()
    for suffix, unit in UNIT_SUFFIXES:
        if lower.endswith(suffix):
            return unit
    return ""


def format_value(value) -> str:
    """Deterministic text of one cell: ints as ints, reals rounded to 6 decimals."""
    if value is None:
        return ""
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()  # numpy scalar -> Python number
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        rounded = round(value, _DECIMALS)
        if rounded == 0:
            rounded = 0.0  # no "-0.0"
        return repr(float(rounded))
    text = str(value)
    return text.replace("\t", " ").replace("\r", " ").replace("\n", " ")


def _value_type(values: Sequence[object]) -> str:
    present = [v.item() if hasattr(v, "item") and not isinstance(v, (str, bytes)) else v
               for v in values if v is not None]
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return "int"
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return "double"
    return "string"


def _as_columns(table: Union[Rows, Columns]) -> Dict[str, List[object]]:
    if isinstance(table, Mapping):
        columns = {str(k): list(v) for k, v in table.items()}
        lengths = {len(v) for v in columns.values()}
        if len(lengths) > 1:
            raise ValueError(f"table columns differ in length: {sorted(lengths)}")
        return columns
    names: List[str] = []
    for row in table:
        for key in row:
            if key not in names:
                names.append(str(key))
    return {name: [row.get(name) for row in table] for name in names}


def schema_path(path: PathLike) -> Path:
    """``branches.tsv`` -> ``branches.schema.tsv`` (where Slicer looks for the schema)."""
    p = Path(path)
    stem = p.name[:-len(p.suffix)] if p.suffix else p.name
    return p.with_name(f"{stem}.schema{p.suffix or '.tsv'}")


def write_table_tsv(table: Union[Rows, Columns], path: PathLike,
                    units: Optional[Mapping[str, str]] = None,
                    descriptions: Optional[Mapping[str, str]] = None,
                    schema: bool = True) -> Path:
    """Write a table as .tsv (header row, tab separated) and its Slicer schema file.

    Parameters
    ----------
    table : rows (a sequence of dicts; columns in first-seen key order) or columns
        (a dict of equal-length sequences, in dict order).
    path : output .tsv; ``<name>.schema.tsv`` is written next to it. Both atomically.
    units : column -> unit label (``{"flow_ml_min": "ml/min"}``); columns not listed take
        the unit their name suffix implies (``_mm`` -> mm), or none.
    descriptions : column -> one-line description shown in Slicer.
    schema : write the schema file (Slicer reads it for column types and units).

    Returns
    -------
    Path of the .tsv file. Same input, same bytes.
    """
    columns = _as_columns(table)
    if not columns:
        raise ValueError("table has no columns")
    names = list(columns)
    n_rows = len(columns[names[0]])
    lines = ["\t".join(names)]
    for i in range(n_rows):
        lines.append("\t".join(format_value(columns[name][i]) for name in names))
    units = dict(units or {})
    descriptions = dict(descriptions or {})
    unknown = [k for k in list(units) + list(descriptions) if k not in columns]
    if unknown:
        raise ValueError(f"units/descriptions for columns not in the table: {unknown}")
    if schema:
        schema_lines = ["\t".join(("columnName", "type", "unitLabel", "description"))]
        for name in names:
            unit = units.get(name, unit_from_name(name))
            schema_lines.append("\t".join((name, _value_type(columns[name]), format_value(unit),
                                           format_value(descriptions.get(name, "")))))
        write_text(schema_path(path), "\n".join(schema_lines) + "\n")
    return write_text(path, "\n".join(lines) + "\n")


def _parse(text: str, value_type: str):
    if value_type == "string":
        return text
    if text == "":
        return None
    try:
        if value_type == "int":
            return int(text)
        return float(text)
    except ValueError:
        return text


def _guess_type(values: Sequence[str]) -> str:
    present = [v for v in values if v != ""]
    try:
        [int(v) for v in present]
        return "int" if present else "string"
    except ValueError:
        pass
    try:
        [float(v) for v in present]
        return "double" if present else "string"
    except ValueError:
        return "string"


def read_table_tsv(path: PathLike, what: str = "table") -> Table:
    """Read a .tsv written by :func:`write_table_tsv` (or by Slicer) with its schema.

    Column types come from ``<name>.schema.tsv`` when present, else from the values.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: {p}: no such file")
    lines = p.read_text(encoding="utf-8").splitlines()
    if not lines:
        raise InputError(f"{what}: {p}: empty file, no header row")
    names = lines[0].split("\t")
    raw: Dict[str, List[str]] = {name: [] for name in names}
    for number, line in enumerate(lines[1:], start=2):
        if line == "":
            continue
        cells = line.split("\t")
        if len(cells) != len(names):
            raise InputError(f"{what}: {p}: line {number} has {len(cells)} cells, "
                             f"the header has {len(names)}")
        for name, cell in zip(names, cells):
            raw[name].append(cell)
    units: Dict[str, str] = {}
    descriptions: Dict[str, str] = {}
    types: Dict[str, str] = {}
    sp = schema_path(p)
    if sp.is_file():
        schema_lines = sp.read_text(encoding="utf-8").splitlines()
        header = schema_lines[0].split("\t") if schema_lines else []
        for line in schema_lines[1:]:
            entry = dict(zip(header, line.split("\t")))
            name = entry.get("columnName")
            if name in raw:
                if entry.get("type"):
                    types[name] = entry["type"]
                if entry.get("unitLabel"):
                    units[name] = entry["unitLabel"]
                if entry.get("description"):
                    descriptions[name] = entry["description"]
    for name in names:
        types.setdefault(name, _guess_type(raw[name]))
    columns = {name: [_parse(v, types[name]) for v in raw[name]] for name in names}
    return Table(columns=columns, units=units, descriptions=descriptions, types=types)
