"""Byte-by-byte record layouts of Tycho-2 (CDS I/259), transcribed from its ReadMe.

Each field is ``Field(label, first_byte, last_byte, fmt, nullable, lo, hi, choices)`` with
1-based inclusive byte columns as the ReadMe prints them. ``lo``/``hi`` are the ranges the
ReadMe states (``[a,b]``) or, where it states none, the physically possible range. Every
byte that belongs to no field is a separator, ``|`` except inside the TYC identifier where
it is a space (ReadMe, "Field separator in the data files").
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["Field", "RecordLayout", "TYC2_LAYOUT", "SUPPL1_LAYOUT"]


@dataclass(frozen=True)
class Field:
    """One field of a record layout, as the CDS ReadMe's byte-by-byte description gives it.

    Attributes
    ----------
    label : str
        The ReadMe's label (``"VTmag"``).
    first, last : int
        1-based inclusive byte columns.
    fmt : str
        Fortran format (``I4``, ``F12.8``, ``A1``).
    nullable : bool
        Blank allowed.
    lo, hi : float or None
        Allowed range (the ReadMe's ``[a,b]``, or the physically possible one).
    choices : str or None
        Allowed characters of an ``A1`` flag.
    hi_open : bool
        The value must be below ``hi`` (RA < 360).
    """
    label: str
    first: int  # 1-based first byte
    last: int  # 1-based last byte (inclusive)
    fmt: str  # Fortran format: I4, F12.8, A1, ...
    nullable: bool = False
    lo: float | None = None
    hi: float | None = None
    choices: str | None = None  # for A1 flags: the allowed characters
    hi_open: bool = False  # True: value must be < hi (RA < 360)

    @property
    def width(self) -> int:
        """Width of the field in bytes."""
        return self.last - self.first + 1

    @property
    def kind(self) -> str:
        """The format's type letter: ``I``, ``F`` or ``A``."""
        return self.fmt[0]

    @property
    def regex(self) -> str:
        """Regular expression a non-blank field must match in full (right-justified)."""
        if self.kind == "I":
            return r" *[-+]?\d+"
        if self.kind == "F":
            decimals = int(self.fmt.split(".")[1])
            return r" *[-+]?\d*\." + r"\d" * decimals
        return r"[\x20-\x7e]*"

    @property
    def columns(self) -> str:
        """The byte columns as an error message names them (``bytes 124-129``)."""
        return f"bytes {self.first}-{self.last}" if self.last > self.first else f"byte {self.first}"


@dataclass(frozen=True)
class RecordLayout:
    """The byte layout of one kind of Tycho-2 record.

    Attributes
    ----------
    name : str
        The file it describes (``"tyc2.dat"``).
    record_length : int
        Bytes per record, without the newline.
    fields : tuple of Field
        The fields, in byte order.
    space_separators : tuple of int
        1-based bytes whose separator is a space (inside the TYC identifier); all other bytes
        outside a field must be ``|``.
    """
    name: str
    record_length: int
    fields: tuple[Field, ...]
    space_separators: tuple[int, ...] = (5, 11)

    def field(self, label: str) -> Field:
        """The field labelled ``label``.

        Parameters
        ----------
        label : str
            The ReadMe's label.

        Returns
        -------
        Field

        Raises
        ------
        KeyError
            The layout has no such field.
        """
        for f in self.fields:
            if f.label == label:
                return f
        msg = f"{self.name} has no field {label!r}"
        raise KeyError(msg)

    def separators(self) -> dict[int, str]:
        """1-based byte position -> expected separator character."""
        covered = set()
        for f in self.fields:
            covered.update(range(f.first, f.last + 1))
        return {
            b: (" " if b in self.space_separators else "|")
            for b in range(1, self.record_length + 1)
            if b not in covered
        }

    def compiled(self) -> dict[str, re.Pattern[str]]:
        """Field label -> compiled :attr:`Field.regex`."""
        return {f.label: re.compile(f.regex) for f in self.fields}


# tyc2.dat (ReadMe: "Byte-by-byte Description of file: tyc2.dat")
TYC2_LAYOUT = RecordLayout(
    name="tyc2.dat",
    record_length=206,
    fields=(
        Field("TYC1", 1, 4, "I4", lo=1, hi=9537),
        Field("TYC2", 6, 10, "I5", lo=1, hi=12121),
        Field("TYC3", 12, 12, "I1", lo=1, hi=3),
        Field("pflag", 14, 14, "A1", choices=" PX"),
        Field("RAmdeg", 16, 27, "F12.8", nullable=True, lo=0.0, hi=360.0, hi_open=True),
        Field("DEmdeg", 29, 40, "F12.8", nullable=True, lo=-90.0, hi=90.0),
        Field("pmRA", 42, 48, "F7.1", nullable=True),
        Field("pmDE", 50, 56, "F7.1", nullable=True),
        Field("e_RAmdeg", 58, 60, "I3", nullable=True, lo=3, hi=183),
        Field("e_DEmdeg", 62, 64, "I3", nullable=True, lo=1, hi=184),
        Field("e_pmRA", 66, 69, "F4.1", nullable=True, lo=0.2, hi=11.5),
        Field("e_pmDE", 71, 74, "F4.1", nullable=True, lo=0.2, hi=10.3),
        Field("EpRAm", 76, 82, "F7.2", nullable=True, lo=1915.95, hi=1992.53),
        Field("EpDEm", 84, 90, "F7.2", nullable=True, lo=1911.94, hi=1992.01),
        Field("Num", 92, 93, "I2", nullable=True, lo=2, hi=36),
        Field("q_RAmdeg", 95, 97, "F3.1", nullable=True, lo=0.0, hi=9.9),
        Field("q_DEmdeg", 99, 101, "F3.1", nullable=True, lo=0.0, hi=9.9),
        Field("q_pmRA", 103, 105, "F3.1", nullable=True, lo=0.0, hi=9.9),
        Field("q_pmDE", 107, 109, "F3.1", nullable=True, lo=0.0, hi=9.9),
        Field("BTmag", 111, 116, "F6.3", nullable=True, lo=2.183, hi=16.581),
        Field("e_BTmag", 118, 122, "F5.3", nullable=True, lo=0.014, hi=1.977),
        Field("VTmag", 124, 129, "F6.3", nullable=True, lo=1.905, hi=15.193),
        Field("e_VTmag", 131, 135, "F5.3", nullable=True, lo=0.009, hi=1.468),
        Field("prox", 137, 139, "I3", lo=3, hi=999),
        Field("TYC", 141, 141, "A1", choices=" T"),
        Field("HIP", 143, 148, "I6", nullable=True, lo=1, hi=120404),
        Field("CCDM", 149, 151, "A3"),
        Field("RAdeg", 153, 164, "F12.8", lo=0.0, hi=360.0, hi_open=True),
        Field("DEdeg", 166, 177, "F12.8", lo=-90.0, hi=90.0),
        Field("EpRA-1990", 179, 182, "F4.2", lo=0.81, hi=2.13),
        Field("EpDE-1990", 184, 187, "F4.2", lo=0.72, hi=2.36),
        Field("e_RAdeg", 189, 193, "F5.1", lo=0.0),
        Field("e_DEdeg", 195, 199, "F5.1", lo=0.0),
        Field("posflg", 201, 201, "A1", choices=" DP"),
        Field("corr", 203, 206, "F4.1", lo=-1.0, hi=1.0),
    ),
)
"""The main catalogue's records (ReadMe: "Byte-by-byte Description of file: tyc2.dat")."""

# suppl_1.dat (ReadMe: "Byte-by-byte Description of file: suppl_1.dat, suppl_2.dat")
SUPPL1_LAYOUT = RecordLayout(
    name="suppl_1.dat",
    record_length=122,
    fields=(
        Field("TYC1", 1, 4, "I4", lo=2, hi=9529),
        Field("TYC2", 6, 10, "I5", lo=1, hi=12112),
        Field("TYC3", 12, 12, "I1", lo=1, hi=4),
        Field("flag", 14, 14, "A1", choices="HT"),
        Field("RAdeg", 16, 27, "F12.8", lo=0.0, hi=360.0, hi_open=True),
        Field("DEdeg", 29, 40, "F12.8", lo=-90.0, hi=90.0),
        Field("pmRA", 42, 48, "F7.1", nullable=True),
        Field("pmDE", 50, 56, "F7.1", nullable=True),
        Field("e_RAdeg", 58, 62, "F5.1", lo=0.0),
        Field("e_DEdeg", 64, 68, "F5.1", lo=0.0),
        Field("e_pmRA", 70, 74, "F5.1", nullable=True, lo=0.0),
        Field("e_pmDE", 76, 80, "F5.1", nullable=True, lo=0.0),
        Field("mflag", 82, 82, "A1", choices=" BVH"),
        # No range is printed for Supplement-1 magnitudes: these are physical bounds.
        Field("BTmag", 84, 89, "F6.3", nullable=True, lo=-2.0, hi=17.0),
        Field("e_BTmag", 91, 95, "F5.3", nullable=True, lo=0.0),
        Field("VTmag", 97, 102, "F6.3", nullable=True, lo=-2.0, hi=17.0),
        Field("e_VTmag", 104, 108, "F5.3", nullable=True, lo=0.0),
        Field("prox", 110, 112, "I3", lo=1, hi=999),
        Field("TYC", 114, 114, "A1", choices=" T"),
        Field("HIP", 116, 121, "I6", nullable=True, lo=1, hi=120404),
        Field("CCDM", 122, 122, "A1"),
    ),
)
"""Supplement-1's records (ReadMe: "Byte-by-byte Description of file: suppl_1.dat")."""
