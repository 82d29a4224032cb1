"""Strict byte-column parser for Tycho-2 records (CDS I/259), built on pandas.

Every field of every record is checked against the ReadMe's format (width, decimals, blank
allowed or not) and range before a value is accepted, so a damaged record is an error naming
the file, the line, the byte columns, the field and the text, never a silently wrong star.
"""

from __future__ import annotations

import gzip
import os
import warnings
import zlib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # pandas loads on first use: a pattern-database solve never needs it
    import pandas as pd

from ._astrometry import propagate_radec
from ._spec import SUPPL1_LAYOUT, TYC2_LAYOUT, Field, RecordLayout

__all__ = [
    "CatalogError",
    "CatalogFormatError",
    "CatalogWarning",
    "read_records",
    "parse_main",
    "parse_suppl1",
    "parse_file",
    "layout_for",
    "COLUMNS",
]

# Epoch of the Supplement-1 positions (ReadMe: "Right Asc, ICRS, at epoch=J1991.25").
SUPPL1_EPOCH_YR = 1991.25
# Epoch of the Tycho-2 mean positions (ReadMe: "Mean Right Asc, ICRS, epoch=J2000").
MAIN_EPOCH_YR = 2000.0

COLUMNS = [
    "tyc_id",
    "hip",
    "ra_deg",
    "dec_deg",
    "pmra_mas_yr",
    "pmdec_mas_yr",
    "bt_mag",
    "vt_mag",
    "v_mag",
    "bv_mag",
    "source",
    "pos_flag",
    "pos_epoch_yr",
    "mag_flag",
]
"""The columns of a parsed catalogue table, in order: Tycho identifier, Hipparcos number,
ICRS position (deg) and proper motion (mas/yr), BT/VT/Johnson V/B-V magnitudes, the source
file kind, position and magnitude flags and the position's epoch (Julian year).
"""


class CatalogError(ValueError):
    """A catalogue file cannot be read (unknown, truncated, missing)."""


class CatalogFormatError(CatalogError):
    """A record breaks the CDS byte-by-byte format.

    The message names everything needed to find the byte: ``FILE: line N, bytes a-b, field F:
    RULE, got 'TEXT'``.

    Attributes
    ----------
    file : str
        The file name.
    line : int
        1-based line number.
    columns : str
        The byte columns, e.g. ``"bytes 124-129"``.
    field : str
        The ReadMe's field label.
    text : str
        The offending text.
    rule : str
        The rule it breaks.
    """

    def __init__(self, file: str, line: int, columns: str, field: str, text: str, rule: str):
        self.file, self.line, self.columns = file, line, columns
        self.field, self.text, self.rule = field, text, rule
        msg = f"{file}: line {line}, {columns}, field {field}: {rule}, got {text!r}"
        super().__init__(msg)


class CatalogWarning(UserWarning):
    """Records were skipped (``errors="skip"``)."""


def _read_bytes(path: Path) -> bytes:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        msg = f"catalogue file not found: {path}"
        raise CatalogError(msg) from None
    if raw[:2] == b"\x1f\x8b":
        try:
            return gzip.decompress(raw)
        except (EOFError, OSError, zlib.error) as exc:
            msg = f"{path}: gzip stream is damaged or truncated ({exc})"
            raise CatalogError(msg) from None
    return raw


def layout_for(path: Path, data: bytes) -> RecordLayout:
    """Pick the record layout from the file name, or else from the first record's length.

    Parameters
    ----------
    path : pathlib.Path
        The file (``tyc2*`` and ``suppl_1*`` names decide by themselves).
    data : bytes
        Its uncompressed content.

    Returns
    -------
    RecordLayout
        :data:`TYC2_LAYOUT` or :data:`SUPPL1_LAYOUT`.

    Raises
    ------
    CatalogError
        If neither name nor first-record length (206 or 122 bytes) matches.
    """
    name = path.name.lower()
    if name.startswith("suppl_1"):
        return SUPPL1_LAYOUT
    if name.startswith("tyc2"):
        return TYC2_LAYOUT
    first = data.split(b"\n", 1)[0]
    for layout in (TYC2_LAYOUT, SUPPL1_LAYOUT):
        if len(first) == layout.record_length:
            return layout
    msg = (
        f"{path}: not a Tycho-2 main (206-byte) or Supplement-1 (122-byte) record file "
        f"(first line has {len(first)} bytes)"
    )
    raise CatalogError(msg)


def _record_matrix(
    data: bytes, layout: RecordLayout, fname: str, errors: str
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, str]]]:
    """Records as an (n, L) uint8 matrix, their 1-based line numbers, and bad lines found."""
    L = layout.record_length
    if data and not data.endswith(b"\n"):
        data += b"\n"
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size % (L + 1) == 0 and np.all(buf[L :: L + 1] == 10):
        mat = buf.reshape(-1, L + 1)[:, :L]
        return mat, np.arange(1, mat.shape[0] + 1), []
    lines = data.split(b"\n")[:-1]
    good, numbers, bad = [], [], []
    for i, line in enumerate(lines, start=1):
        if len(line) == L:
            good.append(line)
            numbers.append(i)
        else:
            rule = f"record must be {L} bytes long (CDS I/259 ReadMe, {layout.name})"
            if errors == "raise":
                raise CatalogFormatError(
                    fname, i, f"bytes 1-{len(line)}", "record length", line[:60].decode(
                        "latin-1"), f"{rule}, but has {len(line)}"
                )
            bad.append((i, "length"))
    mat = np.frombuffer(b"".join(good), dtype=np.uint8).reshape(-1, L)
    return mat, np.asarray(numbers, dtype=np.int64), bad


def _column_text(mat: np.ndarray, first: int, last: int) -> pd.Series:
    import pandas as pd
    width = last - first + 1
    col = np.ascontiguousarray(mat[:, first - 1 : last]).view(f"S{width}").ravel()
    return pd.Series(col).str.decode("latin-1")


def read_records(
    data: bytes, layout: RecordLayout, fname: str, *, errors: str = "raise"
) -> pd.DataFrame:
    """Parse raw record bytes into a DataFrame of the ReadMe's labels, every value validated.

    Numeric fields become float64 (NaN where blank and allowed), flags stay strings.

    Parameters
    ----------
    data : bytes
        The uncompressed file content.
    layout : RecordLayout
        :data:`TYC2_LAYOUT` or :data:`SUPPL1_LAYOUT`.
    fname : str
        File name used in error messages.
    errors : {"raise", "skip"}
        ``"raise"``: the first bad record raises; ``"skip"``: bad records are dropped with one
        :class:`CatalogWarning` giving the count.

    Returns
    -------
    pandas.DataFrame
        One column per field label, one row per kept record.

    Raises
    ------
    CatalogFormatError
        A record breaks the format (``errors="raise"``).
    ValueError
        ``errors`` is neither ``"raise"`` nor ``"skip"``.
    """
    import pandas as pd
    if errors not in ("raise", "skip"):
        msg = f"errors must be one of ['raise', 'skip'], got {errors!r}"
        raise ValueError(msg)
    mat, line_no, bad_lines = _record_matrix(data, layout, fname, errors)
    n = mat.shape[0]
    bad = np.zeros(n, dtype=bool)
    first_bad: tuple[int, str, str, str, str] | None = None  # line, columns, field, text, rule

    def flag(mask: np.ndarray, columns: str, field: str, text: pd.Series, rule: str) -> None:
        nonlocal first_bad
        if not mask.any():
            return
        bad[mask] = True
        i = int(np.argmax(mask))
        cand = (int(line_no[i]), columns, field, str(text.iloc[i]), rule)
        if first_bad is None or cand[0] < first_bad[0]:
            first_bad = cand

    # Separators between fields.
    for byte, ch in layout.separators().items():
        col = mat[:, byte - 1]
        wrong = col != ord(ch)
        if wrong.any():
            flag(wrong, f"byte {byte}", "separator", _column_text(mat, byte, byte),
                 f"must be {ch!r}")

    out: dict[str, pd.Series] = {}
    for f in layout.fields:
        text = _column_text(mat, f.first, f.last)
        out[f.label] = _parse_field(f, text, flag)

    frame = pd.DataFrame(out)
    frame["_line"] = line_no
    if first_bad is not None and errors == "raise":
        raise CatalogFormatError(fname, *first_bad)
    nbad = int(bad.sum()) + len(bad_lines)
    if nbad:
        warnings.warn(
            f"{fname}: skipped {nbad} malformed record(s) of {n + len(bad_lines)}",
            CatalogWarning,
            stacklevel=3,
        )
        frame = frame.loc[~bad].reset_index(drop=True)
    return frame


def _parse_field(f: Field, text: pd.Series, flag) -> pd.Series:
    import pandas as pd
    if f.kind == "A":
        printable = text.str.fullmatch(r"[\x20-\x7e]*")
        flag(~printable.to_numpy(), f.columns, f.label, text, "must be printable ASCII")
        if f.choices is not None:
            ok = text.isin(list(f.choices)).to_numpy()
            flag(~ok, f.columns, f.label, text, f"must be one of {sorted(f.choices)}")
        return text
    blank = (text.str.strip() == "").to_numpy()
    if not f.nullable:
        flag(blank, f.columns, f.label, text, f"must not be blank ({f.fmt})")
    ok = text.str.fullmatch(f.regex).to_numpy() | blank
    flag(~ok, f.columns, f.label, text, f"must be a right-justified {f.fmt} number")
    clean = text.where(ok & ~blank)
    values = pd.to_numeric(clean, errors="coerce").astype("float64").to_numpy()
    has = ~np.isnan(values)
    out_of_range = np.zeros(len(values), dtype=bool)
    if f.lo is not None:
        out_of_range |= has & (values < f.lo)
    if f.hi is not None:
        out_of_range |= has & ((values >= f.hi) if f.hi_open else (values > f.hi))
    if out_of_range.any():
        hi_rule = f"< {f.hi}" if f.hi_open else f"<= {f.hi}"
        rng = (
            f"{f.lo} <= value {hi_rule}" if f.lo is not None and f.hi is not None
            else (f"value >= {f.lo}" if f.lo is not None else f"value {hi_rule}")
        )
        flag(out_of_range, f.columns, f.label, text, f"must satisfy {rng}")
    return pd.Series(values)


def _tyc_id(rec: pd.DataFrame) -> pd.Series:
    return (
        rec["TYC1"].astype("int64").astype(str)
        + "-"
        + rec["TYC2"].astype("int64").astype(str)
        + "-"
        + rec["TYC3"].astype("int64").astype(str)
    )


def _johnson(bt: np.ndarray, vt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Johnson V and B-V from Tycho BT, VT.

    V = VT - 0.090 (BT - VT), B-V = 0.850 (BT - VT): ESA 1997, The Hipparcos and Tycho
    Catalogues, ESA SP-1200, Vol. 1, Sect. 1.3 (quoted in the I/259 ReadMe, Note 7).
    Where BT is missing V = VT and B-V is NaN; where VT is missing V is NaN.
    """
    diff = bt - vt
    v = np.where(np.isnan(bt), vt, vt - 0.090 * diff)
    bv = 0.850 * diff
    return v, bv


def _consistency(rec: pd.DataFrame, cond: np.ndarray, fname: str, field: Field, rule: str,
                 errors: str) -> np.ndarray:
    """Rows breaking a cross-field rule: raise on the first or return the mask to drop."""
    if cond.any() and errors == "raise":
        i = int(np.argmax(cond))
        raise CatalogFormatError(fname, int(rec["_line"].iloc[i]), field.columns, field.label,
                                 "", rule)
    return cond


def parse_main(data: bytes, fname: str, *, errors: str = "raise") -> pd.DataFrame:
    """Tycho-2 main-catalogue records (tyc2.dat) -> starbench columns, positions at J2000.

    Records without a mean position (pflag 'X') keep their observed position
    (``pos_flag='observed'``, its epoch in ``pos_epoch_yr``); Johnson V and B-V come from
    BT and VT (ESA 1997, SP-1200, Vol. 1, Sect. 1.3).

    Parameters
    ----------
    data : bytes
        The uncompressed file content.
    fname : str
        File name used in messages.
    errors : {"raise", "skip"}
        ``"raise"``: the first bad or inconsistent record raises; ``"skip"``: such records
        are dropped with a :class:`CatalogWarning` giving the count.

    Returns
    -------
    pandas.DataFrame
        One row per kept record, the :data:`COLUMNS` of starbench (degrees, mas/yr, mag).

    Raises
    ------
    CatalogFormatError
        A record breaks the format or is inconsistent (``errors="raise"``).
    ValueError
        ``errors`` is neither ``"raise"`` nor ``"skip"``.
    """
    import pandas as pd
    rec = read_records(data, TYC2_LAYOUT, fname, errors=errors)
    x = (rec["pflag"] == "X").to_numpy()
    no_mean = rec["RAmdeg"].isna().to_numpy() | rec["DEmdeg"].isna().to_numpy()
    drop = _consistency(rec, x != no_mean, fname, TYC2_LAYOUT.field("RAmdeg"),
                        "mean position must be blank exactly when pflag is 'X'", errors)
    no_mag = rec["BTmag"].isna().to_numpy() & rec["VTmag"].isna().to_numpy()
    drop |= _consistency(rec, no_mag, fname, TYC2_LAYOUT.field("VTmag"),
                         "either BTmag or VTmag must be given (ReadMe Note 7)", errors)
    if drop.any():
        warnings.warn(f"{fname}: skipped {int(drop.sum())} inconsistent record(s)",
                      CatalogWarning, stacklevel=2)
        rec = rec.loc[~drop].reset_index(drop=True)
        x = x[~drop]
    bt = rec["BTmag"].to_numpy()
    vt = rec["VTmag"].to_numpy()
    v, bv = _johnson(bt, vt)
    epoch_obs = 1990.0 + rec["EpRA-1990"].to_numpy()
    out = pd.DataFrame(
        {
            "tyc_id": _tyc_id(rec),
            "hip": rec["HIP"].astype("Int32"),
            # pflag 'X': no mean position; use the observed Tycho-2 position (flagged).
            "ra_deg": np.where(x, rec["RAdeg"], rec["RAmdeg"]),
            "dec_deg": np.where(x, rec["DEdeg"], rec["DEmdeg"]),
            "pmra_mas_yr": rec["pmRA"].to_numpy(),
            "pmdec_mas_yr": rec["pmDE"].to_numpy(),
            "bt_mag": bt,
            "vt_mag": vt,
            "v_mag": v,
            "bv_mag": bv,
            "source": "main",
            "pos_flag": np.where(x, "observed", "mean"),
            "pos_epoch_yr": np.where(x, epoch_obs, MAIN_EPOCH_YR),
            "mag_flag": np.where(np.isnan(bt), "vt_only", np.where(np.isnan(vt), "bt_only",
                                                                   "bt_vt")),
        }
    )
    return out


def parse_suppl1(data: bytes, fname: str, *, errors: str = "raise") -> pd.DataFrame:
    """Supplement-1 records -> starbench columns, propagated from J1991.25 to J2000.0.

    Hipparcos records (flag 'H') carry proper motions and are brought to J2000.0; Tycho-1
    records (flag 'T') have none and keep their J1991.25 position (``pos_flag='observed'``).
    For mflag 'H' the VT column holds Hp, used as VT (``mag_flag='hp'``).

    Parameters
    ----------
    data : bytes
        The uncompressed file content.
    fname : str
        File name used in messages.
    errors : {"raise", "skip"}
        ``"raise"``: the first bad or inconsistent record raises; ``"skip"``: such records
        are dropped with a :class:`CatalogWarning` giving the count.

    Returns
    -------
    pandas.DataFrame
        One row per kept record, the :data:`COLUMNS` of starbench (degrees, mas/yr, mag).

    Raises
    ------
    CatalogFormatError
        A record breaks the format or is inconsistent (``errors="raise"``).
    ValueError
        ``errors`` is neither ``"raise"`` nor ``"skip"``.
    """
    import pandas as pd
    rec = read_records(data, SUPPL1_LAYOUT, fname, errors=errors)
    no_mag = rec["BTmag"].isna().to_numpy() & rec["VTmag"].isna().to_numpy()
    drop = _consistency(rec, no_mag, fname, SUPPL1_LAYOUT.field("VTmag"),
                        "either BTmag or VTmag must be given", errors)
    if drop.any():
        warnings.warn(f"{fname}: skipped {int(drop.sum())} inconsistent record(s)",
                      CatalogWarning, stacklevel=2)
        rec = rec.loc[~drop].reset_index(drop=True)
    pmra = rec["pmRA"].to_numpy()
    pmde = rec["pmDE"].to_numpy()
    has_pm = ~np.isnan(pmra) & ~np.isnan(pmde)
    ra, dec = propagate_radec(
        rec["RAdeg"].to_numpy(), rec["DEdeg"].to_numpy(),
        np.where(has_pm, pmra, 0.0), np.where(has_pm, pmde, 0.0),
        SUPPL1_EPOCH_YR, MAIN_EPOCH_YR,
    )
    bt = rec["BTmag"].to_numpy()
    vt = rec["VTmag"].to_numpy()
    v, bv = _johnson(bt, vt)
    mflag = rec["mflag"].to_numpy()
    out = pd.DataFrame(
        {
            "tyc_id": _tyc_id(rec),
            "hip": rec["HIP"].astype("Int32"),
            "ra_deg": np.where(has_pm, ra, rec["RAdeg"]),
            "dec_deg": np.where(has_pm, dec, rec["DEdeg"]),
            "pmra_mas_yr": pmra,
            "pmdec_mas_yr": pmde,
            "bt_mag": bt,
            "vt_mag": vt,
            "v_mag": v,
            "bv_mag": bv,
            "source": "suppl_1",
            "pos_flag": np.where(has_pm, "mean", "observed"),
            "pos_epoch_yr": np.where(has_pm, MAIN_EPOCH_YR, SUPPL1_EPOCH_YR),
            "mag_flag": np.where(mflag == "H", "hp", np.where(np.isnan(bt), "vt_only",
                                 np.where(np.isnan(vt), "bt_only", "bt_vt"))),
        }
    )
    return out


def parse_file(path: str | os.PathLike[str], *, errors: str = "raise") -> pd.DataFrame:
    """Parse one Tycho-2 file (main or Supplement-1, gzipped or not) into :data:`COLUMNS`.

    Parameters
    ----------
    path : str or os.PathLike
        The file; its layout is told from its record length.
    errors : {"raise", "skip"}
        What to do with a malformed record (see :func:`read_records`).

    Returns
    -------
    pandas.DataFrame
        Positions ICRS; main records at J2000.0, Supplement-1 records propagated from J1991.25.

    Raises
    ------
    CatalogError
        The file is unreadable or of an unknown layout.
    CatalogFormatError
        A record breaks the format (``errors="raise"``).
    """
    path = Path(path)
    data = _read_bytes(path)
    layout = layout_for(path, data)
    if layout is SUPPL1_LAYOUT:
        return parse_suppl1(data, str(path), errors=errors)
    return parse_main(data, str(path), errors=errors)
