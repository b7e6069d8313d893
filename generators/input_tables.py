"""Reading input tables (CSV, whitespace-separated text, Parquet) with errors that name the file and line, and
checks of their columns, numbers, ranges and units.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from generators.errors import BadInput

#: Maps a row position of a read table to its place in the file ("line 17").
LineOf = Callable[[int], str]
MAX_SPEED_MPS = 100.0  # faster input speeds mean wrong units


def check_path(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise BadInput(f"input path {path} does not exist")
    return path


def first_line(path: Path) -> str | None:
    """First non-blank line of a (possibly gzipped) text file, or None if there is none."""
    import gzip

    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", errors="replace") as fh:
            for line in fh:
                if line.strip():
                    return line
    except OSError as exc:
        raise BadInput(f"{path}: cannot read ({exc})") from exc
    return None


def _find_bad_field_count(path: Path, sep: str, expected: int, first_line: int) -> int | None:
    """Line number of the first line (from ``first_line``) whose field count is not ``expected``; slow, error path."""
    import gzip

    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", errors="replace") as fh:
        for i, line in enumerate(fh, start=1):
            if i < first_line or not line.strip():
                continue
            n = len(line.split()) if sep != "," else len(line.rstrip("\r\n").split(","))
            if n != expected:
                return i
    return None


def canonical_columns(
    df: pd.DataFrame, path: Path, required: Iterable[str], optional: Iterable[str] = ()
) -> pd.DataFrame:
    """Rename columns case-insensitively to the given spellings; raise listing the missing required ones."""
    lower = {str(c).strip().lower(): c for c in df.columns}
    missing = [c for c in required if c.lower() not in lower]
    if missing:
        found = ", ".join(map(str, df.columns))
        raise BadInput(f"{path}: missing required column(s) {', '.join(missing)} (found: {found})")
    rename = {lower[c.lower()]: c for c in (*required, *optional) if c.lower() in lower}
    return df.rename(columns=rename)


def check_numeric(df: pd.DataFrame, path: Path, columns: Iterable[str], line_of: LineOf) -> pd.DataFrame:
    """Make ``columns`` numeric; raise naming the line of the first non-numeric or missing value."""
    for col in columns:
        s = df[col]
        if isinstance(s.dtype, pd.CategoricalDtype):
            s = s.astype(object)
        conv = s if pd.api.types.is_numeric_dtype(s) else pd.to_numeric(s, errors="coerce")
        bad = conv.isna().to_numpy()
        if bad.any():
            i = int(np.argmax(bad))
            value = s.iloc[i]
            what = "a missing value (wrong number of fields?)" if pd.isna(value) else f"non-numeric value {value!r}"
            raise BadInput(f"{path}: malformed row at {line_of(i)}: column {col} has {what}")
        df[col] = conv.astype(np.float64)
    return df


def read_csv_table(
    path: Path,
    required: Iterable[str],
    numeric: Iterable[str],
    *,
    optional: Iterable[str] = (),
    names: Iterable[str] | None = None,
    sep: str = ",",
) -> tuple[pd.DataFrame, LineOf]:
    """Read a CSV (optionally gzipped) and check it. Returns the frame and ``line_of(row position) -> str``."""
    path = check_path(path)
    if path.is_file() and path.stat().st_size == 0:
        raise BadInput(f"{path}: file is empty")
    header_lines = 0 if names is not None else 1
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)
            df = pd.read_csv(
                path,
                sep=sep,
                header=None if names is not None else 0,
                names=list(names) if names else None,
                index_col=False,
                skip_blank_lines=False,
                low_memory=False,
            )
    except pd.errors.EmptyDataError:
        raise BadInput(f"{path}: file is empty") from None
    except pd.errors.ParserError as exc:
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(exc))
        if m:
            raise BadInput(
                f"{path}: malformed row at line {m.group(2)}: expected {m.group(1)} fields, saw {m.group(3)}"
            ) from None
        raise BadInput(f"{path}: cannot parse CSV ({str(exc).strip()})") from None
    except pd.errors.ParserWarning:
        head = first_line(path) or ""
        n_expected = len(list(names)) if names is not None else len(head.split("," if sep == "," else None))
        line = _find_bad_field_count(path, sep, n_expected, header_lines + 1)
        raise BadInput(
            f"{path}: malformed row at line {line}: wrong number of fields (expected {n_expected})"
        ) from None
    except UnicodeDecodeError as exc:
        raise BadInput(f"{path}: not a text CSV file ({exc})") from None
    df = df.dropna(how="all")  # blank lines; the index still counts them
    if df.empty:
        raise BadInput(f"{path}: no data rows")
    index = df.index.to_numpy()

    def line_of(i: int) -> str:
        return f"line {int(index[i]) + 1 + header_lines}"

    df = canonical_columns(df, path, required, optional)
    df = check_numeric(df, path, numeric, line_of)
    return df.reset_index(drop=True), line_of


def read_parquet_table(path: Path) -> pd.DataFrame:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise BadInput(
            f"{path}: reading parquet needs pyarrow; install it (pip install pyarrow) or use the .csv.gz export"
        ) from None
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise BadInput(f"{path}: not a readable parquet file ({exc})") from None
    if df.empty:
        raise BadInput(f"{path}: no data rows")
    return df


def _check_range(path: Path, line_of: LineOf, values: np.ndarray, bad: np.ndarray, problem: str) -> None:
    if bad.any():
        i = int(np.argmax(bad))
        raise BadInput(f"{path}: {line_of(i)}: {problem} ({values[i]:.6g})")


def check_units(path: Path, line_of: LineOf, speed_mps: np.ndarray, lengths_m: Iterable[np.ndarray]) -> None:
    """Raise on speeds above ``MAX_SPEED_MPS`` and on non-positive lengths / widths (after conversion)."""
    _check_range(
        path,
        line_of,
        speed_mps,
        np.abs(speed_mps) > MAX_SPEED_MPS,
        f"speed exceeds {MAX_SPEED_MPS:.0f} m/s after unit conversion; check the input units (m/s)",
    )
    for arr in lengths_m:
        _check_range(path, line_of, arr, arr <= 0, "vehicle length/width must be positive (m)")


def list_files(path: Path, patterns: tuple[str, ...], what: str) -> list[Path]:
    path = check_path(path)
    if path.is_file():
        return [path]
    files = sorted({p for pat in patterns for p in path.rglob(pat) if p.is_file()})
    if not files:
        raise BadInput(f"{path}: no {what} files ({', '.join(patterns)}) found")
    return files
